"""The training step's faster forms (model/train_ops.py) against the plain ones, and the trainer's
processes: same values and gradients, evaluation untouched, checkpoints the same either way."""

from __future__ import annotations

import contextlib
import copy
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from support import real_windows
from train_support import tiny_sequence

from pepnet import BUNDLED_CHECKPOINT
from pepnet.model import train_ops
from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.config import VARIANTS
from pepnet.model.pepnet import PEPNet
from pepnet.model.train import TrainConfig, local_processes, train

torch.set_num_threads(1)


def grads(f, *inputs: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """f's output and the gradients of a fixed random projection of it."""
    leaves = [t.detach().clone().requires_grad_() for t in inputs]
    out = f(*leaves)
    out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(1)))
    return out.detach(), [t.grad for t in leaves]


def close(a: torch.Tensor, b: torch.Tensor, tol: float) -> None:
    """Equal within tol of b's largest magnitude (rounding, not a different function)."""
    scale = b.abs().max().clamp_min(1e-12)
    assert (a - b).abs().max() <= tol * scale, (
        f"off by {((a - b).abs().max() / scale).item():.2e} of the scale"
    )


@pytest.mark.parametrize(
    ("rows", "d_in", "d_out"), [(4096, 16, 8), (4096, 8, 16), (512, 6, 64), (300, 64, 64)]
)
def test_linear_gives_f_linear_and_its_gradients(rows: int, d_in: int, d_out: int) -> None:
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(rows, d_in, generator=g), torch.randn(d_out, d_in, generator=g), torch.randn(d_out)
    fast, fast_grads = grads(train_ops.linear, x, w, b)
    plain, plain_grads = grads(F.linear, x, w, b)
    close(fast, plain, 1e-6)
    for mine, theirs in zip(fast_grads, plain_grads, strict=True):
        close(mine, theirs, 1e-5)


def test_per_sample_std_gives_torch_std_and_its_gradient() -> None:
    # offsets from centroids: near zero mean, as the network's are, and one sample with a large mean
    x = torch.randn(3, 256, 24, 16, generator=torch.Generator().manual_seed(0)) * torch.tensor(
        [0.1, 1, 3]
    ).view(3, 1, 1, 1)
    x[2] += 2.0
    fast, (fast_grad,) = grads(train_ops.per_sample_std, x)
    plain, (plain_grad,) = grads(lambda t: t.reshape(3, -1).std(dim=-1), x)
    close(fast, plain, 1e-5)
    close(fast_grad, plain_grad, 1e-4)


@pytest.mark.parametrize("width", [16, 64])
def test_attention_pool_gives_the_batched_product(width: int) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 64, 24, width, generator=g)
    weights = torch.softmax(torch.randn(2, 64, 24, 1, generator=g), dim=-2)
    fast, fast_grads = grads(train_ops.attention_pool, weights, x)
    plain, plain_grads = grads(lambda w, v: (w.transpose(-1, -2) @ v).squeeze(-2), weights, x)
    close(fast, plain, 1e-6)
    for mine, theirs in zip(fast_grads, plain_grads, strict=True):
        close(mine, theirs, 1e-5)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_a_training_step_is_the_same_function_with_the_faster_forms(variant: str) -> None:
    """Training mode, against the plain forms in float64: the faster forms' poses, gradients and
    BatchNorm statistics are on average as close as the plain forms' in float32. (Either form's own
    rounding reaches a few percent on some gradients, where it flips a ReLU on 4 windows, and oneDNN's
    rounding varies from run to run with the tensors' alignment: the largest error is noise; the
    float64 tests in tests/test_folded_bn.py and tests/test_sync_batchnorm.py hold the forms
    equal.) Evaluation mode takes the plain forms, bit for bit."""
    points = torch.from_numpy(real_windows(4))
    target = torch.randn(4, 6, generator=torch.Generator().manual_seed(2))
    first = PEPNet(VARIANTS[variant])
    with torch.no_grad():
        samples = first.sample(points)
    runs = {}
    for form, dtype in (("fast", torch.float32), ("plain", torch.float32), ("reference", torch.float64)):
        net = copy.deepcopy(first).to(dtype).train()
        torch.manual_seed(3)  # the same dropout
        with train_ops.plain() if form != "fast" else contextlib.nullcontext():
            pose = net(points.to(dtype), samples)
            (pose - target.to(dtype)).square().sum().backward()
        runs[form] = (net, pose.detach().double())

    reference, reference_pose = runs["reference"]

    def error(form: str) -> float:
        """The mean error of the pose, the gradients and the statistics, each against its scale."""
        net, pose = runs[form]
        errors = [((pose - reference_pose).abs().max() / reference_pose.abs().max()).item()]
        pairs = [(p.grad, q.grad) for p, q in zip(net.parameters(), reference.parameters(), strict=True)]
        pairs += [
            (a, b) for a, b in zip(net.buffers(), reference.buffers(), strict=True) if b.is_floating_point()
        ]
        for mine, exact in pairs:
            scale = exact.abs().max().item()
            if scale > 1e-3:  # biases before a BatchNorm have a zero gradient: rounding alone
                errors.append((mine.double() - exact).abs().max().item() / scale)
        return sum(errors) / len(errors)

    # + 0.03: the tail of the run-to-run rounding (means up to 0.013 measured, either form); a wrong
    # gradient is off by its whole scale, and every gradient upstream of it with it
    assert error("fast") <= 2.5 * error("plain") + 0.03, (error("fast"), error("plain"))
    trained = runs["fast"][0].eval()
    with torch.no_grad():
        mine = trained(points, samples)
        with train_ops.plain():
            theirs = trained(points, samples)
    torch.testing.assert_close(mine, theirs, rtol=0, atol=0)


def test_processes_one_per_core_with_sixteen_windows_each(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("os.sched_getaffinity", lambda _: set(range(4)))
    assert local_processes(TrainConfig(batch_size=32, device="cpu")) == 2
    assert local_processes(TrainConfig(batch_size=64, device="cpu")) == 4
    assert local_processes(TrainConfig(batch_size=48, device="cpu")) == 3
    assert local_processes(TrainConfig(batch_size=8, device="cpu")) == 1
    assert local_processes(TrainConfig(batch_size=8, processes=2, device="cpu")) == 2
    assert local_processes(TrainConfig(batch_size=32, device="cuda")) == 1
    with pytest.raises(ValueError, match="processes: must be 1 to batch_size / 2"):
        TrainConfig(batch_size=8, processes=5)


def test_train_starts_its_processes_and_its_checkpoints_load_either_way(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """`train` with 2 processes: the returned network is last.pt's, the loss is over both ranks'
    windows, and the checkpoint has the bundled checkpoint's parameters (the trainer of before wrote
    it), so each loads where the other does."""
    cfg = TrainConfig(
        sequences=[str(tiny_sequence())],
        out=str(tmp_path),
        epochs=1,
        batch_size=4,
        max_windows=48,
        processes=2,
    )
    network = train(cfg)
    assert "2 process(es)" in capfd.readouterr().out
    ckpt = load_checkpoint(tmp_path / "last.pt")
    for name, value in network.state_dict().items():
        assert torch.equal(value, ckpt.state_dict[name]), name
    assert ckpt.extra["history"][0]["train_loss"] > 0
    bundled = load_checkpoint(BUNDLED_CHECKPOINT)
    shapes = {k: v.shape for k, v in bundled.state_dict.items()}
    assert {k: v.shape for k, v in ckpt.state_dict.items()} == shapes
    PEPNet(bundled.pepnet_config).load_state_dict(ckpt.state_dict)  # strict
    network.load_state_dict(bundled.state_dict)


def test_a_process_error_reaches_the_caller_as_its_own_message(tmp_path: Path) -> None:
    cfg = TrainConfig(
        sequences=[str(tmp_path / "missing")], out=str(tmp_path / "run"), batch_size=4, processes=2
    )
    with pytest.raises(ValueError, match="not a sequence folder or zip file"):
        train(cfg)
