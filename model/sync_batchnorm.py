"""BatchNorm over the whole batch of a data-parallel step, on any device (gloo included).

Each process of a DDP step holds a part of the batch; a plain BatchNorm
normalises with its own part's statistics, so a step of 2 processes x 16
windows is not the step of 32 windows (its training loss ran 0.04-0.05 above
the one-process curve in bench/train_curves.py). Here each process gathers
every part's mean, sum of squared deviations and count (one all_gather of
2C + 1 numbers) and combines them exactly (Chan's parallel variance), and the
backward sums the two per-channel gradient terms over the processes (one
all_reduce of 2C). torch's nn.SyncBatchNorm does the same on GPUs only.

Why the backward is right under DDP: DDP averages the parameter gradients of
the processes' losses L_r, i.e. it descends L = mean_r L_r. For x_i on
process r, dL/dx_i = (1/W) w / sigma (g_i - mean(g) - xhat_i mean(g xhat)),
with g = dL_r/dy on each process and both means over the whole batch; each
process returns W times that, and DDP's average of the parameter gradients
then gives dL/dtheta. The affine's own gradients are local sums, averaged by
DDP like any parameter's. With equal parts, L is the mean loss over the
whole batch: the one-process step (tests/test_sync_batchnorm.py holds the two
to float64 rounding).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm


class _BatchStatistics(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float):
        dims = [0, *range(2, x.dim())]  # every axis but the channels'
        shape = [1, -1] + [1] * (x.dim() - 2)
        c = x.shape[1]
        count = x.numel() // c
        var, mean = torch.var_mean(x, dim=dims, correction=0)
        mine = torch.cat([mean, var * count, x.new_tensor([count])])  # [2C + 1]
        parts = [torch.empty_like(mine) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, mine)
        gathered = torch.stack(parts)  # [W, 2C + 1]
        counts = gathered[:, -1:]  # [W, 1]
        total = counts.sum()
        mean = (counts * gathered[:, :c]).sum(0) / total
        m2 = (gathered[:, c : 2 * c] + counts * (gathered[:, :c] - mean) ** 2).sum(0)
        invstd = torch.rsqrt(m2 / total + eps)
        xhat = (x - mean.view(shape)) * invstd.view(shape)
        ctx.save_for_backward(xhat, weight, invstd)
        ctx.dims, ctx.shape, ctx.total = dims, shape, total
        unbiased = m2 / (total - 1)  # for the running variance, as BatchNorm keeps it
        ctx.mark_non_differentiable(mean, unbiased)
        return xhat * weight.view(shape) + bias.view(shape), mean, unbiased

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, *_: Any):
        xhat, weight, invstd = ctx.saved_tensors
        c = xhat.shape[1]
        sums = torch.cat([grad.sum(ctx.dims), (grad * xhat).sum(ctx.dims)])  # [2C]: this part's
        grad_bias, grad_weight = sums[:c].clone(), sums[c:].clone()
        dist.all_reduce(sums)
        mean_g, mean_gxhat = (s.view(ctx.shape) / ctx.total for s in (sums[:c], sums[c:]))
        grad_x = (grad - mean_g - xhat * mean_gxhat) * (weight * invstd).view(ctx.shape)
        return grad_x, grad_weight, grad_bias, None


class SyncBatchNorm(_BatchNorm):
    """A BatchNorm (1d, 2d, ...) whose training statistics are the whole data-parallel batch's; a
    plain BatchNorm outside a process group of several, and always in evaluation."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"SyncBatchNorm: expected at least 2 dimensions, got {x.dim()}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        y, mean, var = _BatchStatistics.apply(x, self.weight, self.bias, self.eps)
        with torch.no_grad():
            self.num_batches_tracked += 1
            factor = self.momentum if self.momentum is not None else 1 / int(self.num_batches_tracked)
            self.running_mean.lerp_(mean, factor)
            self.running_var.lerp_(var, factor)
        return y


def convert(module: nn.Module) -> nn.Module:
    """`module` with each affine BatchNorm that tracks running statistics replaced by a SyncBatchNorm
    holding the same parameters and buffers (state-dict keys unchanged)."""
    if isinstance(module, _BatchNorm) and module.affine and module.track_running_stats:
        synced = SyncBatchNorm(module.num_features, module.eps, module.momentum)
        synced.weight, synced.bias = module.weight, module.bias
        synced.running_mean, synced.running_var = module.running_mean, module.running_var
        synced.num_batches_tracked = module.num_batches_tracked
        synced.train(module.training)
        return synced
    for name, child in module.named_children():
        module.add_module(name, convert(child))
    return module
