"""One process of tests/test_sync_batchnorm.py, started by torchrun (statistics gathered by gloo) or
by torch.multiprocessing (through shared memory): one float64 training step of PEPNet-tiny on this
rank's part of a batch in DDP, then save the averaged gradients and the BatchNorm running
statistics."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
from support import random_windows

from pepnet.model import sync_batchnorm, train_ops
from pepnet.model.config import VARIANTS
from pepnet.model.loss import PoseLoss
from pepnet.model.pepnet import PEPNet

WINDOWS = 8


def batch() -> tuple[torch.Tensor, list, torch.Tensor]:
    """Random time-ordered windows (float64), their sampling indices and targets."""
    config = VARIANTS["pepnet-tiny"]
    x = torch.from_numpy(random_windows(WINDOWS, config.num_points))
    with torch.no_grad():
        samples = PEPNet(config).sample(x)
    x = x.double()
    target = torch.randn(WINDOWS, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return x, samples, target


def network() -> PEPNet:
    """In training mode but for the dropout (its masks depend on how the batch is split)."""
    torch.manual_seed(0)
    net = PEPNet(VARIANTS["pepnet-tiny"]).double().train()
    for m in net.modules():
        if isinstance(m, torch.nn.Dropout):
            m.eval()
    return net


def step(
    model: torch.nn.Module, x: torch.Tensor, samples: list, target: torch.Tensor, fast: bool = True
) -> None:
    """Forward and backward, in the training forms (as `pepnet train` takes them; float64 runs their
    products through torch's own) or the plain ones."""
    with contextlib.nullcontext() if fast else train_ops.plain():
        PoseLoss()(model(x, samples), target).backward()


def saved(net: torch.nn.Module) -> dict[str, torch.Tensor]:
    state = {f"grad.{k}": p.grad for k, p in net.named_parameters()}
    return state | {k: v for k, v in net.state_dict().items() if "running" in k}


def main(out: Path, exchange: sync_batchnorm.LocalExchange | None = None) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    sync_batchnorm.use_local(exchange)
    rank, world = dist.get_rank(), dist.get_world_size()
    x, samples, target = batch()
    part = slice(rank * WINDOWS // world, (rank + 1) * WINDOWS // world)
    net = sync_batchnorm.convert(network())
    step(sync_batchnorm.data_parallel(net), x[part], [(c[part], n[part]) for c, n in samples], target[part])
    torch.save(saved(net), out / f"rank{rank}.pt")
    dist.destroy_process_group()


def spawned(rank: int, out: Path, port: int, exchange: sync_batchnorm.LocalExchange) -> None:
    """A process started by torch.multiprocessing (as `pepnet train` starts its own), gathering
    through shared memory."""
    os.environ |= {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": "2", "RANK": str(rank)}
    main(out, exchange)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
