"""Training step of both variants: the trainer of commit 075a600 against the trainer as it is.

One training step (forward, backward, Adam) at B = 32 on 2 cores, per variant,
in three set-ups measured in one run, each in processes of its own (the C
allocator's settings are a process's), stepped in turns so that the
machine's noise falls on all alike:
- "075a600": the step as it was (the baseline): one process with 2 threads,
  the indices cached, fp32, the plain operations (`train_ops.plain()`: the
  forms evaluation and the export use, unchanged since), glibc's default
  allocator;
- "faster ops, 1 x 2 threads": one process with the training forms
  (model/train_ops.py, model/folded_bn.py, model/residual_block.py, the
  fused kernels of model/kernels.cpp) and the freed memory kept
  (model/memory.py);
- "faster ops, 2 x 1 thread": `pepnet train`'s default, two processes of one
  thread with 16 windows each in DistributedDataParallel, BatchNorm over the
  whole batch and the gradients' average both through shared memory
  (model/sync_batchnorm.py), the freed memory kept; a step ends when both
  have applied the averaged gradients.
All start from the same weights and take the same batch. Prints the median step
time, windows per second, the ratio to the baseline and where a step's time goes
(forward, backward with the gradients' all-reduce, optimiser), then the floor:
a step's arithmetic (3x the forward's MACs, model/info.py) at this machine's
matrix-product speed, and the bytes its operations write (each output once,
torch's profiler) written and read once at its copy bandwidth, both measured
in the same run. With `--json`, one JSON line instead:
{"variants": {"pepnet-tiny": {"ratio": R, ...}, ...}}. Asserts nothing about
time: the machine is shared and noisy.

    python bench/bench_train.py [--steps 7] [--variant pepnet-tiny] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import time

import numpy as np
import torch
import torch.multiprocessing as mp
from rich.console import Console
from rich.table import Table

from pepnet.model import memory, sync_batchnorm, train_ops
from pepnet.model.config import VARIANTS
from pepnet.model.loss import PoseLoss
from pepnet.model.pepnet import PEPNet
from pepnet.model.train import free_port

BASELINE, FAST, DEFAULT = "075a600", "faster ops, 1 x 2 threads", "faster ops, 2 x 1 thread"
PROCESSES = 2


def batch(variant: str, size: int) -> tuple[torch.Tensor, list, torch.Tensor]:
    """A batch of random time-ordered windows, its cached sampling indices and targets."""
    config = VARIANTS[variant]
    pts = np.random.default_rng(0).random((size, config.num_points, 3), dtype=np.float32)
    pts[..., 2] = np.sort(pts[..., 2], axis=1)
    x = torch.from_numpy(pts)
    with torch.no_grad():
        samples = PEPNet(config).sample(x)  # what the dataset hands over when the indices are cached
    return x, samples, torch.randn(size, 6, generator=torch.Generator().manual_seed(0))


def network(variant: str) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = PEPNet(VARIANTS[variant])
    return net, torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4, fused=True)


def step(model, optimiser, x, samples, target, loss_fn) -> tuple[float, float, float]:
    """One training step: seconds spent in the forward pass, the backward pass, the optimiser."""
    t0 = time.perf_counter()
    loss = loss_fn(model(x, samples), target)
    t1 = time.perf_counter()
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    t2 = time.perf_counter()
    optimiser.step()
    return t1 - t0, t2 - t1, time.perf_counter() - t2


def _worker(rank: int, setup: str, variant: str, size: int, port: int, pipes, exchange) -> None:
    """One process of a set-up: a step each time it is asked. The baseline runs as 075a600 ran (2
    threads, the plain forms, glibc's default allocator); the others as `pepnet train` runs now,
    keeping freed memory (model/memory.py), and the default in DDP with BatchNorm's statistics
    and the gradients' average through shared memory."""
    import torch.distributed as dist

    if setup != BASELINE:
        memory.keep_freed_memory()  # first, as `pepnet train` does
    x, samples, target = batch(variant, size)
    net, optimiser = network(variant)
    model: torch.nn.Module = net
    if setup == DEFAULT:
        torch.set_num_threads(1)
        os.environ |= {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        dist.init_process_group("gloo", rank=rank, world_size=PROCESSES)
        sync_batchnorm.use_local(exchange)
        part = slice(rank * size // PROCESSES, (rank + 1) * size // PROCESSES)
        model = sync_batchnorm.data_parallel(sync_batchnorm.convert(net))
        x, samples, target = x[part], [(c[part], n[part]) for c, n in samples], target[part]
    else:
        torch.set_num_threads(PROCESSES)
    conn = pipes[rank]
    with train_ops.plain() if setup == BASELINE else contextlib.nullcontext():
        while conn.recv():
            conn.send(step(model, optimiser, x, samples, target, PoseLoss()))
    if setup == DEFAULT:
        dist.destroy_process_group()


def machine() -> dict[str, float]:
    """This machine's speed on 2 threads now: an fp32 2048^2 product (GFLOP/s), a 256 MiB copy (GB/s
    of reads and writes together); the best of 5."""
    torch.set_num_threads(PROCESSES)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    src, dst = torch.randn(64 << 20), torch.empty(64 << 20)

    def best(f) -> float:
        f()
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        return min(times)

    return {
        "gflops": 2 * 2048**3 / best(lambda: a @ b) / 1e9,
        "copy_gbs": 2 * src.numel() * 4 / best(lambda: dst.copy_(src)) / 1e9,
    }


def floor(variant: str, size: int, speed: dict[str, float]) -> dict[str, float]:
    """The seconds a step's arithmetic takes at the product speed, and its memory traffic at the copy
    bandwidth (every operation's output written once and read once: fusion could move less)."""
    from torch.profiler import ProfilerActivity, profile

    from pepnet.model.info import count_macs

    torch.set_num_threads(PROCESSES)
    net, optimiser = network(variant)
    x, samples, target = batch(variant, size)
    flops = 2 * 3 * count_macs(net) * size  # forward, and a backward of twice its products
    step(net, optimiser, x, samples, target, PoseLoss())
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        step(net, optimiser, x, samples, target, PoseLoss())
    written = sum(e.cpu_memory_usage for e in prof.events() if e.cpu_memory_usage > 0 and not e.cpu_children)
    return {
        "gflop": flops / 1e9,
        "written_gb": written / 1e9,
        "arithmetic_s": flops / (speed["gflops"] * 1e9),
        "memory_s": 2 * written / (speed["copy_gbs"] * 1e9),
    }


def measure(variant: str, steps: int, size: int) -> dict[str, list[tuple[float, float, float]]]:
    """Each set-up in processes of its own (the allocator is a process's), stepped in turns."""
    context = mp.get_context("spawn")
    # held here while the ranks run: its semaphores go with the last reference in this process
    exchange = sync_batchnorm.LocalExchange(PROCESSES, context)
    conns, workers = {}, []
    for setup, nprocs in ((BASELINE, 1), (FAST, 1), (DEFAULT, PROCESSES)):
        pipes = [context.Pipe() for _ in range(nprocs)]
        args = (setup, variant, size, free_port(), [theirs for _, theirs in pipes], exchange)
        workers.append(
            mp.start_processes(_worker, args=args, nprocs=nprocs, join=False, start_method="spawn")
        )
        conns[setup] = [ours for ours, _ in pipes]

    def run(setup: str) -> tuple[float, float, float]:
        for conn in conns[setup]:
            conn.send(True)
        return max((conn.recv() for conn in conns[setup]), key=sum)  # a step ends with the slower rank

    times: dict[str, list[tuple[float, float, float]]] = {s: [] for s in conns}
    try:
        for setup in times:
            run(setup)  # warm-up
        for _ in range(steps):
            for setup in times:
                times[setup].append(run(setup))
    finally:
        for setup_conns in conns.values():
            for conn in setup_conns:
                conn.send(False)
        for w in workers:
            w.join()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=7)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--variant", action="append", choices=list(VARIANTS))
    parser.add_argument("--json", action="store_true", help="one JSON line instead of the tables")
    args = parser.parse_args()

    report: dict[str, dict] = {}
    speed = machine()
    for variant in args.variant or list(VARIANTS):
        times = measure(variant, args.steps, args.batch)
        median = {s: statistics.median(sum(t) for t in ts) for s, ts in times.items()}
        bound = floor(variant, args.batch, speed)
        report[variant] = {
            "ratio": round(median[BASELINE] / median[DEFAULT], 3),
            "floor": {k: round(v, 4) for k, v in bound.items()}
            | {"step_over_floor": round(median[DEFAULT] / max(bound["arithmetic_s"], bound["memory_s"]), 2)},
            "batch": args.batch,
            "steps": args.steps,
            "setups": {
                s: {
                    "s_per_step": round(median[s], 4),
                    "windows_per_s": round(args.batch / median[s], 2),
                    "ratio": round(median[BASELINE] / median[s], 3),
                    "parts_s": dict(
                        zip(
                            ("forward", "backward", "optimiser"),
                            (round(statistics.median(t[i] for t in ts), 4) for i in range(3)),
                            strict=True,
                        )
                    ),
                }
                for s, ts in times.items()
            },
        }
    if args.json:
        machine_now = {k: round(v, 1) for k, v in speed.items()}
        print(json.dumps({"variants": report, "machine": machine_now, "load": os.getloadavg()[0]}))
        return
    table = Table(title=f"Training step, B = {args.batch}, 2 cores (median of {args.steps}, interleaved)")
    for col in ("variant", "set-up", "s / step", "windows / s", "ratio"):
        table.add_column(col, justify="right")
    parts = Table(title="Where a step goes (seconds, median)")
    for col in ("variant", "set-up", "forward", "backward", "optimiser"):
        parts.add_column(col, justify="right")
    for variant, r in report.items():
        for s, v in r["setups"].items():
            cells = f"{v['s_per_step']:.3f}", f"{v['windows_per_s']:.1f}", f"{v['ratio']:.2f}x"
            table.add_row(variant, s, *cells)
            parts.add_row(variant, s, *(f"{p:.3f}" for p in v["parts_s"].values()))
    console = Console()
    console.print(table)
    console.print(parts)
    console.print(
        f"This machine now: {speed['gflops']:.0f} GFLOP/s (fp32 product), {speed['copy_gbs']:.1f} GB/s (copy)"
    )
    for variant, r in report.items():
        f = r["floor"]
        console.print(
            f"{variant} floor: {f['gflop']:.1f} GFLOP = {f['arithmetic_s']:.3f} s of arithmetic; "
            f"{f['written_gb']:.2f} GB written = {f['memory_s']:.3f} s of traffic; "
            f"the default step is {f['step_over_floor']:.1f}x the larger"
        )


if __name__ == "__main__":
    main()
