"""Linear + BatchNorm (+ ReLU, + a residual) in training as one product: the statistics from x's moments.

BatchNorm after a Linear layer normalises y = W x + b with y's batch mean and
variance, and those follow from x's: mean(y) = W mean(x) + b and
var(y)_j = w_j^T cov(x) w_j. Known before y is, they fold into the product:
    BN(W x + b) = (a W) x + beta + a (b - mean(y)),    a = gamma / sqrt(var(y) + eps),
and oneDNN applies the ReLU, or the residual add, in the same pass. The
training forward so writes one tensor where Linear, BatchNorm, the add and
ReLU wrote up to four, and stores none of y or BN's output for the backward;
it reads x twice for its moments (its sum, and x^T x: I x I products per row,
against the layer's I x O, so model/pepnet.py folds the widening layers only).

The backward is BatchNorm's gradient written in the same moments. With dz the
gradient at the output (through the ReLU's mask, which the output holds),
s = sum(dz) and t = sum(dz xhat) = (rows of dz^T x . w_j + (b_j - mean_j) s_j) / sigma_j,
and e = a t / (M sigma), c = a s / M + e (b - mean):
    dx = dz (a W) - x (W^T diag(e) W) - c W
    dW = a dz^T x - c sum(x)^T - e (W x^T x),    db = a s - M c - e (W sum(x)) = 0 on one process
    dgamma = t, dbeta = s
two products over the rows besides the weight gradient's own dz^T x, where
BatchNorm's backward took three passes. Under data parallelism the moments
(sum x, x^T x, the count) and then (s, t) are summed over the processes
(model/sync_batchnorm.py's exchange), giving the whole batch's statistics as
SyncBatchNorm does; the other sums stay each process's own, as there.

Precision: the [I, I] and [O] algebra is float64; var(y) from x^T x / M -
mean mean^T keeps float32's digits while |mean(x)| is not far above std(x),
as holds for these features (tests/test_folded_bn.py holds a step to float64,
and to BatchNorm's own form at float64 within 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from pepnet.model import kernels, sync_batchnorm, train_ops


@dataclass
class _Fold:
    """One LinearBN's batch statistics and folded weights, and what its backward needs of them."""

    w: torch.Tensor  # [O, I] float64, the Linear's weight
    centre: torch.Tensor  # [O]: b - mean(y)
    sx: torch.Tensor  # [I], [I, I]: this process's sum of x and x^T x, float64
    sxx: torch.Tensor
    rows: int  # this process's rows, and the whole batch's
    count: torch.Tensor
    invstd: torch.Tensor  # [O]: 1 / sqrt(var(y) + eps), and a = gamma invstd
    scale: torch.Tensor
    folded: torch.Tensor  # [O, I] and [O] in x's dtype: a W and beta + a (b - mean(y))
    shift: torch.Tensor
    mean: torch.Tensor  # [O] in x's dtype: y's mean and unbiased variance, for the running statistics
    var: torch.Tensor
    sync: bool


def fold(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
    eps: float, sync: bool, sx: torch.Tensor | None = None,
) -> _Fold:  # fmt: skip
    """x's moments (the whole batch's when `sync`), y's batch statistics from them, the folded weights;
    sx: x's column sums in float64, where the layer that wrote x summed them already."""
    rows, i = x.shape  # x [M, I]
    sx = kernels.relu_grad_sums(x)[1] if sx is None else sx  # [I]: x's column sums (no mask: x itself)
    sxx = (x.t() @ x).double()  # [I, I]
    moments = sync_batchnorm.total(torch.cat([sx, sxx.flatten(), sx.new_tensor([rows])]), sync)
    count = moments[-1]
    mean_x = moments[:i] / count
    cov = moments[i:-1].view(i, i) / count - torch.outer(mean_x, mean_x)
    w = weight.double()
    mean = w @ mean_x + bias.double()  # [O]: y's batch mean and variance
    var = ((w @ cov) * w).sum(1).clamp_min(0)
    invstd = torch.rsqrt(var + eps)
    scale = gamma.double() * invstd
    centre = bias.double() - mean
    return _Fold(
        w, centre, sx, sxx, rows, count, invstd, scale,
        folded=(scale[:, None] * w).to(x.dtype), shift=(beta.double() + scale * centre).to(x.dtype),
        mean=mean.to(x.dtype), var=(var * count / (count - 1)).to(x.dtype), sync=sync,
    )  # fmt: skip


def gradients(
    f: _Fold, dz: torch.Tensor, s_own: torch.Tensor, x: torch.Tensor, input_grad: bool
) -> tuple[torch.Tensor | None, ...]:
    """The gradients of x, W, b, gamma and beta from dz [M, O], the gradient at the BatchNorm's output,
    and its column sums s_own [O] in float64 (kernels.relu_grad_sums gives both)."""
    dtype = x.dtype
    g = train_ops.weight_gradient(dz, x).double()  # dz^T x [O, I]
    t_own = ((g * f.w).sum(1) + f.centre * s_own) * f.invstd  # sum(dz xhat)
    s, t = sync_batchnorm.total(torch.cat([s_own, t_own]), f.sync).chunk(2)
    e = f.scale * t * f.invstd / f.count
    c = f.scale * s / f.count + e * f.centre
    grad_x = None
    if input_grad:
        grad_x = train_ops.product(dz, f.folded.t().contiguous(), -(c @ f.w).to(dtype))  # dz (a W) - c W
        grad_x.addmm_(x, ((f.w.t() * e) @ f.w).to(dtype), alpha=-1)  # - x W^T diag(e) W
    grad_w = f.scale[:, None] * g - torch.outer(c, f.sx) - e[:, None] * (f.w @ f.sxx)
    grad_b = f.scale * s_own - f.rows * c - e * (f.w @ f.sx)
    return grad_x, grad_w.to(dtype), grad_b.to(dtype), t_own.to(dtype), s_own.to(dtype)


class _LinearBN(torch.autograd.Function):
    """relu?(BN(Lin(x)) + residual?)."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: torch.Tensor, residual: torch.Tensor | None, relu: bool, eps: float, sync: bool,
        weight: torch.Tensor, bias: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
    ):  # fmt: skip
        f = fold(x, weight, bias, gamma, beta, eps, sync)
        out = train_ops.product(x, f.folded, f.shift, relu, residual)  # [M, O]
        ctx.save_for_backward(x, out if relu else None)
        ctx.fold, ctx.residual = f, residual is not None
        ctx.mark_non_differentiable(f.mean, f.var)
        return out, f.mean, f.var

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, *_: Any):  # type: ignore[override]
        x, out = ctx.saved_tensors
        dz, s_own = kernels.relu_grad_sums(grad, out)
        grad_x, *grads = gradients(ctx.fold, dz, s_own, x, ctx.needs_input_grad[0])
        return grad_x, dz if ctx.residual else None, None, None, None, *grads


def linear_bn(
    x: torch.Tensor,
    linear: nn.Linear,
    bn: nn.BatchNorm1d,
    relu: bool = False,
    residual: torch.Tensor | None = None,
    weight: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """relu?(bn(linear(x)) + residual?) in training mode, x [M, I], residual [M, O]; updates bn's
    running statistics as BatchNorm does, the whole data-parallel batch's when bn is a
    SyncBatchNorm. weight and bias, where given, stand for the linear layer's (a function of them)."""
    assert bn.weight is not None and bn.bias is not None
    weight = linear.weight if weight is None else weight
    params = weight, linear.bias if bias is None else bias, bn.weight, bn.bias
    out, mean, var = _LinearBN.apply(x, residual, relu, bn.eps, sync_batchnorm.synchronised(bn), *params)
    sync_batchnorm.update_running(bn, mean, var)
    return out
