"""Data-parallel training: two gloo processes on loopback keep identical weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from client_support import free_port
from train_support import tiny_sequence

from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.networks import create
from pepnet.model.train import seed_everything


def test_two_gloo_processes_keep_identical_weights(tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
        "--master-addr=127.0.0.1", f"--master-port={free_port()}",
        str(Path(__file__).parent / "ddp_worker.py"), str(tiny_sequence()), str(out),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "2 process(es)" in run.stdout

    w0 = torch.load(out / "rank0.pt", weights_only=True)
    w1 = torch.load(out / "rank1.pt", weights_only=True)
    for k in w0:  # BatchNorm's running statistics too: the whole batch's on both (model/sync_batchnorm.py)
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=f"{k} differs between the ranks")
    params = [k for k in w0 if "running" not in k and "num_batches" not in k]

    seed_everything(0)  # the initialisation train() started from
    start = create("pepnet-tiny", (240, 180), 1024).state_dict()
    moved = [k for k in params if not torch.equal(start[k], w0[k])]
    assert len(moved) > len(params) // 2, "training did not update the weights"

    # Rank 0 wrote the checkpoint, with the same weights; each rank saw half the windows per epoch.
    ckpt = load_checkpoint(out / "last.pt")
    for k in params:
        assert torch.equal(ckpt.state_dict[k], w0[k])
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 1 and history[0]["epoch"] == 1
