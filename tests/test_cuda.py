"""The CUDA path of training: a step on the GPU equals the CPU's, the cached sampling indices travel to
the device, bf16 autocast engages, a checkpoint saved on the GPU loads and resumes on the CPU, the
export of a GPU-trained network matches onnxruntime, and DDP runs over NCCL (two GPUs).

Every test skips without CUDA, saying so; `bench/device_check.py` runs them on a GPU machine
(docs/GPU.md). NCCL wants one GPU per process, so the DDP test needs two.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from train_support import tiny_sequence

from pepnet.events import relative_points
from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.data.samples import batch_samples
from pepnet.model.evaluate import predict
from pepnet.model.train import (
    Processes,
    TrainConfig,
    _train_epoch,
    fit_epoch,
    resume_config,
    set_up,
    train,
    window_dataset,
)

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
CUDA = torch.device("cuda")
SMALL = {"max_windows": 48, "batch_size": 8, "epochs": 1}


@pytest.fixture(autouse=True)
def fp32_on_the_gpu() -> Iterator[None]:
    """TF32 rounds matrix-product and convolution inputs to 10 mantissa bits; the comparisons want fp32."""
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def free_port() -> int:
    with socket.socket() as s:  # not client_support's: that imports the server, which the GPU image lacks
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config(tmp_path: Path, model: str, device: str, **changes: object) -> TrainConfig:
    values: dict = {"sequences": [str(tiny_sequence())], "model": model, "device": device, **SMALL}
    return TrainConfig(out=str(tmp_path / f"{model}-{device}"), **{**values, **changes})


@pytest.mark.parametrize("model", ["pepnet-tiny", "pepnet", "baseline"])
def test_a_training_step_on_cuda_equals_the_cpu_step(tmp_path: Path, model: str) -> None:
    no_dropout = {"arch": {"dropout": 0.0}}  # the CPU's and CUDA's generators draw other masks
    runs = {
        "cpu": set_up(config(tmp_path, model, "cpu", **no_dropout), Processes()),
        "cuda": set_up(config(tmp_path, model, "cuda", **no_dropout), Processes(device=CUDA)),
    }
    item = next(iter(runs["cpu"].loader))  # one real batch (cached indices included) for both
    losses = {name: _train_epoch(run, [item], "step")["train_loss"] for name, run in runs.items()}
    assert losses["cuda"] == pytest.approx(losses["cpu"], rel=1e-5)

    cpu, cuda = (dict(runs[n].network.named_parameters()) for n in ("cpu", "cuda"))
    lr = runs["cpu"].cfg.lr
    for name, p in cpu.items():
        g, g_cuda = p.grad, cuda[name].grad
        if g is not None and g_cuda is not None and g.norm().item() > 0:
            error = (g_cuda.cpu() - g).norm().item()
            assert error <= 1e-4 * g.norm().item(), f"{name}: gradients differ by {error:.3g}"
        # Adam's first step moves each weight by about lr * sign(gradient): only where the gradient is
        # within rounding of zero may the two signs, and so the two steps, differ
        diff = (cuda[name].detach().cpu() - p.detach()).abs()
        assert diff.max().item() <= 2.01 * lr, f"{name}: a step larger than Adam's"
        assert (diff > 1e-6).float().mean().item() <= 1e-3, f"{name}: the steps differ"


def test_cached_sampling_indices_reach_the_device_and_equal_sampling_there(tmp_path: Path) -> None:
    run = set_up(config(tmp_path, "pepnet-tiny", "cuda"), Processes(device=CUDA))
    item = next(iter(run.loader))
    (cached,) = batch_samples(item, CUDA)  # computed once on the CPU (model/data/samples.py)
    points = item["points"].to(CUDA)
    with torch.no_grad():
        on_device = run.network.sample(points)
    for (c, k), (c_dev, k_dev) in zip(cached, on_device, strict=True):
        assert c.device.type == k.device.type == "cuda"
        assert torch.equal(c, c_dev) and torch.equal(k, k_dev)
    run.network.eval()
    with torch.no_grad():
        torch.testing.assert_close(run.network(points, cached), run.network(points), rtol=0, atol=0)


def test_bf16_autocast_trains_on_cuda(tmp_path: Path) -> None:
    run = set_up(config(tmp_path, "pepnet-tiny", "cuda", amp=True), Processes(device=CUDA))
    item = next(iter(run.loader))
    points, samples = item["points"].to(CUDA), batch_samples(item, CUDA)
    run.network.eval()
    with torch.no_grad():
        exact = run.network(points, *samples)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            half = run.network(points, *samples)
    assert half.dtype == torch.bfloat16  # autocast took the matrix products
    assert (half.float() - exact).abs().max().item() < 0.1  # standardised units: bf16's 8 bits
    run.network.train()
    record = fit_epoch(run, 1)
    assert np.isfinite(record["train_loss"]) and record["train_loss"] > 0
    assert all(p.dtype == torch.float32 and p.device.type == "cuda" for p in run.network.parameters())


def test_a_checkpoint_saved_on_the_gpu_loads_predicts_and_resumes_on_the_cpu(tmp_path: Path) -> None:
    cfg = config(tmp_path, "pepnet-tiny", "cuda")
    network = train(cfg)
    assert next(network.parameters()).device.type == "cuda"
    ckpt = load_checkpoint(Path(cfg.out) / "last.pt")
    assert all(t.device.type == "cpu" for t in ckpt.state_dict.values())
    on_cpu = ckpt.build_model()

    run = set_up(cfg, Processes())  # the same windows, on the CPU
    test = window_dataset(on_cpu, run.splits[0], "test", training=False, seed=0)
    gpu_pred, _ = predict(network, test, ckpt.label_stats, 16, CUDA)
    cpu_pred, _ = predict(on_cpu, test, ckpt.label_stats, 16, "cpu")
    np.testing.assert_allclose(cpu_pred, gpu_pred, rtol=1e-4, atol=1e-5)

    resumed = resume_config(Path(cfg.out) / "last.pt", device="cpu", epochs=2)
    train(resumed)  # optimiser state saved on the GPU, restored on the CPU
    history = json.loads((Path(cfg.out) / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]


def test_the_export_of_a_gpu_trained_network_equals_onnxruntime(tmp_path: Path) -> None:
    from pepnet.export import export_onnx

    cfg = config(tmp_path, "pepnet-tiny", "cuda")
    network = train(cfg)
    ckpt = load_checkpoint(Path(cfg.out) / "best.pt")
    model = export_onnx(ckpt, tmp_path / "model.onnx")

    run = set_up(cfg, Processes(device=CUDA))
    test = window_dataset(run.network, run.splits[0], "test", training=False, seed=0)
    network.load_state_dict({k: v.to(CUDA) for k, v in ckpt.state_dict.items()})  # best, not last
    gpu_pred, _ = predict(network, test, ckpt.label_stats, 16, CUDA)
    n = ckpt.config.num_points
    windows = (test.window_events(k) for k in range(len(test)))  # type: ignore[attr-defined]
    events = np.stack([relative_points(ev.t, ev.x, ev.y, n) for ev in windows])
    session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    translation, euler = session.run(["translation", "euler"], {"events": events})
    np.testing.assert_allclose(np.concatenate([translation, euler], axis=1), gpu_pred, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="NCCL data-parallel training needs two GPUs")
def test_two_nccl_processes_keep_identical_weights(tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    worker = Path(__file__).parent / "ddp_worker.py"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
        "--master-addr=127.0.0.1", f"--master-port={free_port()}",
        str(worker), str(tiny_sequence()), str(out), "cuda",
    ]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ))
    assert run.returncode == 0, run.stderr[-3000:]
    assert "2 process(es) on cuda:0" in run.stdout
    w0 = torch.load(out / "rank0.pt", weights_only=True)
    w1 = torch.load(out / "rank1.pt", weights_only=True)
    for k in w0:
        if "running" not in k and "num_batches" not in k:  # BatchNorm statistics are rank 0's
            torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=f"{k} differs between the ranks")
