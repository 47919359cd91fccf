"""Training throughput of both variants: the trainer as it was against the trainer as it is.

One training step (forward, backward, optimiser) at B = 32 on 2 threads, per
variant, in three set-ups measured in one run, interleaved step by step so
that the machine's noise falls on all alike:
- "sampling per step": FPS and KNN in every forward pass (`--sampling random`,
  the only mode before the indices were cached) and Adam's per-tensor kernels;
- "indices cached": the indices precomputed once per window
  (model/data/samples.py, `--sampling fixed`, the default) and fused Adam;
- "cached + bf16": the same under bf16 autocast (`--amp`).
Prints the median step time, windows per second and the ratio to the first
set-up. Also prints where a step's time goes (sampling, forward, backward,
optimiser). Asserts nothing about time: the machine is shared and noisy.

    python bench/bench_train.py [--steps 5] [--variant pepnet-tiny]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from pepnet.model.config import VARIANTS
from pepnet.model.loss import PoseLoss
from pepnet.model.pepnet import PEPNet

SETUPS = ("sampling per step", "indices cached", "cached + bf16")


def windows(batch: int, n: int) -> torch.Tensor:
    pts = np.random.default_rng(0).random((batch, n, 3), dtype=np.float32)
    pts[..., 2] = np.sort(pts[..., 2], axis=1)
    return torch.from_numpy(pts)


def step(net, opt, x, target, cached, bf16: bool, loss_fn) -> tuple[float, float, float, float]:
    """One training step; seconds spent sampling (none when cached), forward, backward, optimiser."""
    t0 = time.perf_counter()
    if cached is None:
        with torch.no_grad():
            samples = net.sample(x)
    else:
        samples = cached
    t1 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        pred = net(x, samples)
    loss = loss_fn(pred.float(), target)
    t2 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t3 = time.perf_counter()
    opt.step()
    t4 = time.perf_counter()
    return t1 - t0, t2 - t1, t3 - t2, t4 - t3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--variant", action="append", choices=list(VARIANTS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loss_fn = PoseLoss()

    speed = Table(title=f"Training step, B = {args.batch}, {args.threads} threads (median of {args.steps})")
    for col in ("variant", "set-up", "s / step", "windows / s", "ratio"):
        speed.add_column(col, justify="right")
    parts = Table(title="Where a step goes (seconds, median)")
    for col in ("variant", "set-up", "sampling", "forward", "backward", "optimiser"):
        parts.add_column(col, justify="right")

    for name in args.variant or list(VARIANTS):
        config = VARIANTS[name]
        x = windows(args.batch, config.num_points)
        target = torch.randn(args.batch, 6, generator=torch.Generator().manual_seed(0))
        nets, optimisers = {}, {}
        for setup in SETUPS:
            torch.manual_seed(0)
            nets[setup] = PEPNet(config)
            optimisers[setup] = torch.optim.Adam(
                nets[setup].parameters(), 1e-3, weight_decay=1e-4, fused=setup != SETUPS[0]
            )
        with torch.no_grad():
            cached = nets[SETUPS[1]].sample(x)  # what the dataset hands over when the indices are cached

        runs = {
            setup: (nets[setup], optimisers[setup], x, target, None if setup == SETUPS[0] else cached)
            for setup in SETUPS
        }
        for setup in SETUPS:
            step(*runs[setup], setup == SETUPS[2], loss_fn)  # warm-up
        times: dict[str, list[tuple[float, ...]]] = {s: [] for s in SETUPS}
        for _ in range(args.steps):
            for setup in SETUPS:
                times[setup].append(step(*runs[setup], setup == SETUPS[2], loss_fn))
        base = statistics.median(sum(t) for t in times[SETUPS[0]])
        for setup in SETUPS:
            total = statistics.median(sum(t) for t in times[setup])
            speed.add_row(name, setup, f"{total:.3f}", f"{args.batch / total:.1f}", f"{base / total:.2f}x")
            parts.add_row(
                name, setup, *(f"{statistics.median(t[i] for t in times[setup]):.3f}" for i in range(4))
            )
    console = Console()
    console.print(speed)
    console.print(parts)


if __name__ == "__main__":
    main()
