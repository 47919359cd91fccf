"""A residual block's fused training step (model/residual_block.py) against its layers' plain forms:
the same output, gradients and running statistics in float64, float32 as close as the plain form,
and the plain forms wherever the fused step does not apply. Over several processes (BatchNorm's
statistics of the whole batch) tests/test_sync_batchnorm.py steps the network through it."""

from __future__ import annotations

import contextlib
import copy

import pytest
import torch

from pepnet.model import kernels, residual_block, train_ops
from pepnet.model.pepnet import ResidualBlock

torch.set_num_threads(1)


@pytest.fixture(scope="module", autouse=True)
def built() -> None:
    assert kernels.available(), "the kernels did not build: see the warning logged"


def block(width: int, dtype: torch.dtype) -> ResidualBlock:
    """A block whose parameters are away from their initial values (gamma 1, beta 0, ...)."""
    torch.manual_seed(0)
    b = ResidualBlock(width, 0.5).to(dtype).train()
    with torch.no_grad():
        for p in b.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return b


def features(rows: int, width: int, dtype: torch.dtype) -> torch.Tensor:
    """Post-ReLU-like features: non-negative, mean well above zero."""
    g = torch.Generator().manual_seed(1)
    return torch.randn(rows, width, generator=g, dtype=dtype).relu() + 0.5


def step(b: ResidualBlock, x: torch.Tensor, relu: bool, fused: bool) -> list[torch.Tensor]:
    """The block's output, the gradients of x and of every parameter, its running statistics."""
    b = copy.deepcopy(b)
    x = x.clone().requires_grad_()
    with contextlib.nullcontext() if fused else train_ops.plain():
        out = b(x, relu=relu)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(2), dtype=out.dtype)
    grads = torch.autograd.grad((out * g).sum(), [x, *b.parameters()])
    return [out.detach(), *grads, *(t.clone() for t in b.buffers() if t.is_floating_point())]


@pytest.mark.parametrize("relu", [True, False])
# widths whose hidden layer the BatchNorm loops take as a constant (8, 32) and at run time (10)
@pytest.mark.parametrize(("rows", "width"), [(3000, 16), (500, 64), (700, 20)])
def test_the_fused_step_is_the_layers_step_in_float64(rows: int, width: int, relu: bool) -> None:
    b, x = block(width, torch.float64), features(rows, width, torch.float64)
    fused, plain = step(b, x, relu, fused=True), step(b, x, relu, fused=False)
    assert len(fused) == len(plain) == 1 + 1 + 8 + 4
    for mine, theirs in zip(fused, plain, strict=True):
        # reduce's Linear bias has no gradient (BatchNorm subtracts the mean): 0 up to rounding
        assert (mine - theirs).abs().max() <= 1e-11 * theirs.abs().max().clamp_min(1)


def test_float32_is_as_close_as_the_plain_form() -> None:
    b, x = block(32, torch.float64), features(20000, 32, torch.float64)
    exact = step(b, x, True, fused=False)
    b32, x32 = copy.deepcopy(b).float(), x.float()

    def error(fused: bool) -> float:
        got = step(b32, x32, True, fused)
        return max(
            ((g.double() - e).abs().max() / e.abs().max().clamp_min(1)).item()
            for g, e in zip(got, exact, strict=True)
        )

    assert error(fused=True) <= 2 * error(fused=False) + 1e-6


def test_the_plain_forms_serve_where_the_fused_step_does_not(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    original = residual_block.residual_block
    monkeypatch.setattr(
        residual_block,
        "residual_block",
        lambda *a: calls.append(1) or original(*a),  # type: ignore[func-returns-value]
    )
    b, x = block(16, torch.float32), features(256, 16, torch.float32)
    b(x)
    assert calls == [1]
    with train_ops.plain():
        b(x)
    with torch.no_grad():
        b.eval()(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        b.train()(x)  # the expand layer's variance from h^T h needs fp32's digits
    assert calls == [1]
