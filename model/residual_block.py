"""A residual block's training step as one autograd function, its BatchNorm + ReLU in fused kernels.

ResidualBlock is relu?(x + BN2(W2 h + b2)) with h = relu(BN1(W1 x + b1)), on
[M, C] rows (C from 16 to 256, M up to 400 k). The layers one by one write
and read back, per block and step: BN1's output and its ReLU's, the ReLU's
mask gradient, BatchNorm's gradient, the reduce layer's input gradient and
its sum with the residual's. Here, on the CPU with model/kernels.cpp built:
- forward: y = W1 x + b1 (oneDNN); BN1's batch statistics in one pass over y
  (each channel's sum and sum of squares, float64, summed over the
  data-parallel processes as SyncBatchNorm does); h = relu(a y + c) in one
  more; then the expand layer as model/folded_bn.py's one product, with the
  residual added in it (and the ReLU, unless the caller applies it);
- backward: the expand layer's folded gradients; BN1's two per-channel sums
  (over the whole batch) in one pass over h's gradient and y, with ReLU's
  mask recomputed from y; its input gradient in one more; and x's gradient
  as one product that adds the residual's: dx = dz + dy W1.
BatchNorm's algebra, with yhat = (y - mean) invstd, a = gamma invstd and dz
the gradient at a y + c through the ReLU's mask, over the whole batch of N
rows with S = sum(dz) and T = sum(dz (y - mean)):
    dy = a dz - a S / N - a invstd^2 T / N (y - mean),
    dgamma = invstd T, dbeta = S (this process's own sums, as in sync_batchnorm).
tests/test_residual_block.py holds it to the layers' plain forms in float64.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from pepnet.model import folded_bn, kernels, sync_batchnorm, train_ops

if TYPE_CHECKING:
    from pepnet.model.pepnet import ResidualBlock


class _ResidualBlock(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: torch.Tensor, relu: bool, sync: bool, eps1: float, eps2: float,
        w1: torch.Tensor, b1: torch.Tensor, gamma1: torch.Tensor, beta1: torch.Tensor,
        w2: torch.Tensor, b2: torch.Tensor, gamma2: torch.Tensor, beta2: torch.Tensor,
    ):  # fmt: skip
        dtype, rows, hidden = x.dtype, x.shape[0], w1.shape[0]
        y = train_ops.product(x, w1, b1)  # [M, H]
        own = torch.ops.pepnet.bn_moments(y)  # [2, H]: sum(y), sum(y^2)
        moments = sync_batchnorm.total(torch.cat([own.flatten(), own.new_tensor([rows])]), sync)
        count = moments[-1]
        mean = moments[:hidden] / count
        var = (moments[hidden:-1] / count - mean * mean).clamp_min(0)
        invstd = torch.rsqrt(var + eps1)
        scale = gamma1.double() * invstd
        shift = beta1.double() - mean * scale
        a, c, mu = scale.to(dtype), shift.to(dtype), mean.to(dtype)
        h, sums = torch.ops.pepnet.bn_relu(y, a, c)  # [M, H] and its column sums
        f = folded_bn.fold(h, w2, b2, gamma2, beta2, eps2, sync, sums)
        z = train_ops.product(h, f.folded, f.shift, relu, x)  # [M, C]
        ctx.save_for_backward(x, y, h, z if relu else None, w1, a, c, mu)
        ctx.fold, ctx.count, ctx.rows = f, count, rows
        ctx.scale, ctx.invstd, ctx.centred = scale, invstd, own[0] - rows * mean  # sum(y - mean), own rows
        unbiased = (var * count / (count - 1)).to(dtype)
        ctx.mark_non_differentiable(mu, unbiased, f.mean, f.var)
        return z, mu, unbiased, f.mean, f.var

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, *_: Any):  # type: ignore[override]
        x, y, h, z, w1, a, c, mu = ctx.saved_tensors
        dz, s_own = kernels.relu_grad_sums(grad, z)
        dh, *expand_grads = folded_bn.gradients(ctx.fold, dz, s_own, h, True)
        own = torch.ops.pepnet.bn_relu_grad_moments(dh, y, a, c, mu)  # [2, H]: S, T of this process
        s, t = sync_batchnorm.total(own, ctx.fold.sync)
        k = -ctx.scale * ctx.invstd**2 * t / ctx.count
        b = -ctx.scale * s / ctx.count
        dy = torch.ops.pepnet.bn_relu_backward(dh, y, a, c, mu, k.to(a.dtype), b.to(a.dtype))
        dx = train_ops.product(dy, w1.t().contiguous(), None, residual=dz)  # dz + dy W1
        dbias = ctx.scale * own[0] + k * ctx.centred + ctx.rows * b  # sum(dy) over this process's rows
        reduce_grads = (
            train_ops.weight_gradient(dy, x),
            dbias.to(a.dtype),
            (ctx.invstd * own[1]).to(a.dtype),
            own[0].to(a.dtype),
        )
        return dx, None, None, None, None, *reduce_grads, *expand_grads


def residual_block(block: ResidualBlock, x: torch.Tensor, relu: bool) -> torch.Tensor:
    """block(x, relu) in training, x [M, C]; updates both BatchNorms' running statistics as BatchNorm
    does (the whole data-parallel batch's when they are SyncBatchNorms)."""
    reduce, expand = block.reduce, block.expand
    bn1, bn2 = reduce.bn, expand.bn
    sync = sync_batchnorm.synchronised(bn1)
    params = [reduce.linear.weight, reduce.linear.bias, bn1.weight, bn1.bias]
    params += [expand.linear.weight, expand.linear.bias, bn2.weight, bn2.bias]
    z, mean1, var1, mean2, var2 = _ResidualBlock.apply(x, relu, sync, bn1.eps, bn2.eps, *params)
    sync_batchnorm.update_running(bn1, mean1, var1)
    sync_batchnorm.update_running(bn2, mean2, var2)
    return z
