"""Faster forms of three of the network's operations, for the training step.

model/pepnet.py calls these while training; evaluation and the export keep the
plain forms (`torch.std`, `F.linear`, a batched product), which these equal up
to float rounding (tests/test_train_ops.py holds them to 1e-5). Measured on 2
cores with AVX2 (bench/bench_train.py, docs/RESULTS.md, training speed):

- `linear`: the per-neighbour layers are narrow (8 to 256 channels) and long
  (up to 400 k rows); oneDNN's product is up to 2x MKL's there, for the
  forward and the input gradient; the weight gradient takes whichever of
  g^T x and (x^T g)^T runs the faster way for its shape. The two products
  (`product`, `weight_gradient`) serve model/folded_bn.py's layers too.
- `per_sample_std`: one sum and one dot product per sample (6x faster than
  `torch.std`'s Welford pass on CPU). The offsets it reads are centred on
  their centroids, so the sum of squares does not cancel.
- `attention_pool`: the softmax-weighted sum over K neighbours; for narrow
  features a multiply and a sum beat a batch of [1, K] x [K, D] products
  (3x at D = 16), for wide ones the products win.
On the CPU, where model/kernels.cpp is built, its loops take the place of
the last two (the grouping and the pooling whole); these serve GPUs.

The network takes these forms where `train_ops.active(module)` (training, and not `plain()`);
`plain()` turns them off for a block of code: the benchmark's baseline step
and the tests that compare the two forms.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

_enabled = True
_onednn = torch.backends.mkldnn.is_available()


@contextlib.contextmanager
def plain() -> Iterator[None]:
    """Within the block, the network's training step uses the plain forms."""
    global _enabled
    was, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = was


def active(module: nn.Module) -> bool:
    """Whether `module` takes the training forms now: in training, and not within `plain()`."""
    return module.training and _enabled


def product(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    relu: bool = False,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """relu?(x [M, I] @ weight [O, I]^T + bias? + residual?): oneDNN's product, the ReLU or the add as
    its post-op, for fp32 on CPU; torch's otherwise."""
    if _onednn and x.device.type == "cpu" and x.dtype == torch.float32:
        if residual is None:
            return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
        out = torch.ops.mkldnn._linear_pointwise.binary(x, residual, weight, bias, "add")
    else:
        out = F.linear(x, weight, bias)
        if residual is not None:
            out += residual
    return out.relu_() if relu else out


def weight_gradient(grad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """grad [M, O]^T @ x [M, I] -> [O, I]: MKL is quick when the output's rows are the shorter side,
    so transpose to get that."""
    return grad.t() @ x if grad.shape[1] <= x.shape[1] else (x.t() @ grad).t()


class _Linear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return product(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x = product(grad, weight.t().contiguous(), None) if ctx.needs_input_grad[0] else None
        return grad_x, weight_gradient(grad, x), grad.sum(0)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """F.linear of x [M, I]."""
    if _onednn and x.device.type == "cpu" and x.dtype == torch.float32 and torch.is_grad_enabled():
        return _Linear.apply(x, weight, bias)
    return F.linear(x, weight, bias)


def per_sample_std(x: torch.Tensor) -> torch.Tensor:
    """x [B, ...] -> [B], the unbiased std of each sample's values (torch.std over all but dim 0)."""
    flat = x.reshape(x.shape[0], -1)
    n = flat.shape[1]
    total = flat.sum(dim=-1)
    squares = torch.linalg.vecdot(flat, flat)
    return ((squares - total * total / n) / (n - 1)).clamp_min(0).sqrt()


def attention_pool(weights: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """weights [..., L, 1], x [..., L, D] -> [..., D]: the weighted sum over L."""
    if x.shape[-1] < 32:
        return (weights * x).sum(dim=-2)
    return (weights.transpose(-1, -2) @ x).squeeze(-2)
