"""One process of tests/test_ddp.py (gloo) or tests/test_cuda.py (nccl), started by torchrun: train
briefly on the device named (cpu unless told), then save this rank's weights."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

from pepnet.model.train import TrainConfig, train

sequence, out = sys.argv[1], Path(sys.argv[2])
device = sys.argv[3] if len(sys.argv) > 3 else "cpu"  # "auto" would take one GPU per rank where there is one
cfg = TrainConfig(
    sequences=[sequence],
    out=str(out),
    model="pepnet-tiny",
    epochs=1,
    batch_size=4,
    max_windows=48,
    threads=1,
    device=device,
)
network = train(cfg)
torch.save(network.state_dict(), out / f"rank{os.environ['RANK']}.pt")
