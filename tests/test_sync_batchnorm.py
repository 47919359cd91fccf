"""A data-parallel step with the whole batch's BatchNorm statistics is the one-process step: the
processes take the training forms (model/folded_bn.py's widening layers, SyncBatchNorm's), the
reference the plain ones."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from client_support import free_port
from sync_bn_worker import WINDOWS, batch, network, saved, spawned, step

from pepnet.model import sync_batchnorm


@pytest.mark.parametrize("exchange", ["gloo", "shared memory"])
def test_two_processes_step_as_one_process_on_the_whole_batch(tmp_path: Path, exchange: str) -> None:
    if exchange == "gloo":
        cmd = [
            sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
            "--master-addr=127.0.0.1", f"--master-port={free_port()}",
            str(Path(__file__).parent / "sync_bn_worker.py"), str(tmp_path),
        ]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
        assert run.returncode == 0, run.stderr[-3000:]
    else:
        local = sync_batchnorm.LocalExchange(2, mp.get_context("spawn"))
        mp.start_processes(spawned, args=(tmp_path, free_port(), local), nprocs=2, start_method="spawn")
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]

    x, samples, target = batch()
    whole = network()
    step(whole, x, samples, target, fast=False)  # the processes took the faster forms
    expected = saved(whole)
    # each process's own statistics (a plain BatchNorm per part): what the synchronised form replaces
    parts = []
    for part in (slice(0, WINDOWS // 2), slice(WINDOWS // 2, WINDOWS)):
        net = network()
        step(net, x[part], [(c[part], n[part]) for c, n in samples], target[part], fast=False)
        parts.append(saved(net))

    assert set(ranks[0]) == set(expected)
    for key, value in expected.items():
        for got in ranks:  # float64: the same step up to rounding, on either rank
            torch.testing.assert_close(got[key], value, rtol=1e-9, atol=1e-12, msg=key)
    apart = [k for k in expected if k.startswith("grad.") and "bn" in k]
    per_part = max(float((sum(p[k] for p in parts) / 2 - expected[k]).abs().max()) for k in apart)
    assert per_part > 1e-4, "the per-part statistics should have changed the gradients"


def test_evaluation_and_a_single_process_take_the_plain_form():
    torch.manual_seed(0)
    plain = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    synced = sync_batchnorm.convert(torch.nn.Sequential(*(m for m in plain)))
    assert isinstance(synced[1], sync_batchnorm.SyncBatchNorm)
    assert synced[1].weight is plain[1].weight and synced[1].running_mean is plain[1].running_mean
    x = torch.randn(16, 3)
    for mode in (True, False):  # no process group: the plain BatchNorm, training and evaluation
        reference = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
        reference.load_state_dict(plain.state_dict())
        torch.testing.assert_close(synced.train(mode)(x), reference.train(mode)(x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="at least 2 dimensions"):
        synced[1](torch.randn(4))


def test_a_process_that_stops_gathering_is_an_error_not_a_hang():
    local = sync_batchnorm.LocalExchange(2, mp.get_context("spawn"))
    local.TIMEOUT_S = 0.2
    with pytest.raises(RuntimeError, match="another training process stopped"):
        local.gather(torch.ones(3), rank=0)  # rank 1 never comes
    with pytest.raises(ValueError, match=f"at most {local.SLOT} numbers per exchange, got {local.SLOT + 1}"):
        local.gather(torch.ones(local.SLOT + 1), rank=0)


def test_processes_whose_exchanges_fall_out_of_step_are_an_error() -> None:
    local = sync_batchnorm.LocalExchange(2, mp.get_context("spawn"))
    local.done[1], local.sizes[0, 1] = 1, 5  # rank 1's first call gave 5 numbers
    with pytest.raises(RuntimeError, match=r"exchanged \[3, 5\] numbers at once"):
        local.gather(torch.ones(3), rank=0)
