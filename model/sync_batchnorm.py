"""BatchNorm over the whole batch of a data-parallel step, on any device (gloo included).

Each process of a DDP step holds a part of the batch; a plain BatchNorm
normalises with its own part's statistics, so a step of 2 processes x 16
windows is not the step of 32 windows (its training loss ran 0.04-0.05 above
the one-process curve in bench/train_curves.py). Here each process gathers
every part's mean, sum of squared deviations and count (2C + 1 numbers) and
combines them exactly (Chan's parallel variance), and the backward sums the
two per-channel gradient terms over the processes (2C numbers): through
shared memory among `pepnet train`'s own processes (LocalExchange), an
all_gather of the process group otherwise. The passes over the big tensors
are torch's own batch-norm kernels, plus two in place in the backward.
torch's nn.SyncBatchNorm does the same on GPUs only.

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

import time
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm
from torch.nn.parallel import DistributedDataParallel


class _BatchStatistics(torch.autograd.Function):
    """BatchNorm with the whole batch's statistics, computed by torch's own kernels: the forward
    normalises with the gathered statistics as evaluation does; the backward takes the training
    gradient centred on this part's means and moves it to the whole batch's (one pass in place)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float):
        c = x.shape[1]
        count = x.numel() // c
        # this part's mean and variance by the kernel BatchNorm's training forward uses (var_mean is
        # several times slower on CPU)
        mean, var = torch.batch_norm_update_stats(x, None, None, 0.0)
        gathered = gather(torch.cat([mean, var * count, x.new_tensor([count])]))  # [W, 2C + 1]
        counts = gathered[:, -1:]  # [W, 1]
        total = counts.sum()
        mean = (counts * gathered[:, :c]).sum(0) / total
        var = (gathered[:, c : 2 * c] + counts * (gathered[:, :c] - mean) ** 2).sum(0) / total
        y = torch.native_batch_norm(x, weight, bias, mean, var, False, 0.0, eps)[0]
        ctx.save_for_backward(x, weight, mean, torch.rsqrt(var + eps))
        ctx.eps, ctx.count, ctx.total = eps, count, total
        unbiased = var * total / (total - 1)  # for the running variance, as BatchNorm keeps it
        ctx.mark_non_differentiable(mean, unbiased)
        return y, mean, unbiased

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, *_: Any):
        x, weight, mean, invstd = ctx.saved_tensors
        c = x.shape[1]
        shape = [1, -1] + [1] * (x.dim() - 2)
        grad_x, grad_weight, grad_bias = torch.ops.aten.native_batch_norm_backward(
            grad.contiguous(), x, weight, None, None, mean, invstd, True, ctx.eps, [True, True, True]
        )
        sums = gather(torch.cat([grad_bias, grad_weight])).sum(0)  # [2C]: the sums of g and g xhat
        # grad_x = w invstd (g - mean(g) - xhat mean(g xhat)) with this part's means; the whole batch's
        # differ by w invstd (a + c xhat): an affine function of x per channel
        a = grad_bias / ctx.count - sums[:c] / ctx.total
        slope = weight * invstd * invstd * (grad_weight / ctx.count - sums[c:] / ctx.total)
        grad_x.addcmul_(x, slope.view(shape)).add_((weight * invstd * a - slope * mean).view(shape))
        return grad_x, grad_weight, grad_bias, None


class LocalExchange:
    """Every process's statistics through shared memory, for processes of one machine started together
    (`pepnet train`'s own): made before they start, handed to each, installed there with `use_local`.
    A gloo collective took 2-3 ms on 2 cores while both computed, 36 of them a PEPNet-tiny step.

    Each process writes its numbers into its slot, then its count of calls into `done`, and waits
    until every count has reached its own: spinning for up to SPIN_S, as the other process is
    usually that close (a multiprocessing Barrier's wake-up took 75-130 us, about 4 ms a step),
    then sleeping between looks. The count is written under a lock and the numbers read after
    taking it, so that a process sees the others' numbers once it sees their counts, on any CPU's
    memory order (an uncontended lock costs about a microsecond). Two sets of slots, and of their
    sizes (which each process checks agree), in turns: a process writes a set again only after
    every other has counted the call between, so had read it."""

    # numbers per process and call: 2C + 1 for a BatchNorm of C channels, I + I^2 + 1 for a folded
    # LinearBN of I inputs (model/folded_bn.py), I up to 256 in PEPNet
    SLOT = 1 << 17
    TIMEOUT_S = 300.0
    SPIN_S = 0.002

    def __init__(self, world: int, context: Any):
        self.world = world
        self.slots = torch.zeros(2, world, self.SLOT, dtype=torch.float64).share_memory_()
        self.done = torch.zeros(world, dtype=torch.int64).share_memory_()  # calls counted
        self.sizes = torch.zeros(2, world, dtype=torch.int64).share_memory_()  # numbers, per set
        self.lock = context.Lock()
        self.calls = 0

    def gather(self, t: torch.Tensor, rank: int) -> torch.Tensor:
        """[W, n]: every process's flat `t` of n numbers, this one's at `rank`."""
        n = t.numel()
        if n > self.SLOT:
            raise ValueError(f"sync_batchnorm: at most {self.SLOT} numbers per exchange, got {n}")
        slots, sizes = self.slots[self.calls % 2], self.sizes[self.calls % 2].numpy()
        self.calls += 1
        slots[rank, :n] = t
        done = self.done.numpy()
        with self.lock:
            sizes[rank] = n
            done[rank] = self.calls
        start = time.perf_counter()
        while done.min() < self.calls:
            waited = time.perf_counter() - start
            if waited > self.TIMEOUT_S:
                raise RuntimeError("sync_batchnorm: another training process stopped")
            if waited > self.SPIN_S:
                time.sleep(1e-4)
        with self.lock:  # after every count's writer released it: their numbers are visible
            if (sizes != n).any():  # the processes' calls out of step: a statistic for a gradient
                raise RuntimeError(
                    f"sync_batchnorm: the processes exchanged {sizes.tolist()} numbers at once"
                )
        return slots[:, :n].to(t.dtype, copy=True)

    def mean(self, flat: torch.Tensor, rank: int) -> torch.Tensor:
        """`flat` replaced by its mean over the processes, in parts of SLOT numbers."""
        for part in flat.split(self.SLOT):
            part.copy_(self.gather(part, rank).sum(0).div_(self.world))
        return flat


_local: LocalExchange | None = None


def use_local(exchange: LocalExchange | None) -> None:
    """This process gathers through `exchange` (None: through the process group, gloo or nccl)."""
    global _local
    _local = exchange


def gather(t: torch.Tensor) -> torch.Tensor:
    """[W, *t.shape]: every process's `t`."""
    if _local is not None:
        return _local.gather(t.reshape(-1), dist.get_rank()).view(-1, *t.shape)
    parts = [torch.empty_like(t) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, t)  # faster than gloo's all_reduce
    return torch.stack(parts)


def data_parallel(network: nn.Module, device_ids: list | None = None) -> DistributedDataParallel:
    """`network` in DistributedDataParallel; where this process gathers through a LocalExchange, DDP
    averages the gradients through it too (its communication hook): gloo's all-reduce of PEPNet-tiny's
    gradients took about 6 ms a step on 2 cores."""
    model = DistributedDataParallel(network, device_ids=device_ids)
    if _local is not None:
        model.register_comm_hook(_local, _mean_hook)
    return model


def _mean_hook(exchange, bucket):  # type: ignore[no-untyped-def]  # DDP rejects string annotations
    """A DDP communication hook: the bucket of gradients (a dist.GradBucket) averaged through `exchange`."""
    done: torch.futures.Future[torch.Tensor] = torch.futures.Future()
    done.set_result(exchange.mean(bucket.buffer(), dist.get_rank()))
    return done


def total(t: torch.Tensor, sync: bool) -> torch.Tensor:
    """`t` summed over the processes where `sync` (the whole batch's sums), this process's otherwise."""
    return gather(t).sum(0) if sync else t


class SyncBatchNorm(_BatchNorm):
    """A BatchNorm (1d, 2d, ...) whose training statistics are the whole data-parallel batch's; a
    plain BatchNorm outside a process group of several, and always in evaluation."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"SyncBatchNorm: expected at least 2 dimensions, got {x.dim()}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not synchronised(self):
            return super().forward(x)
        y, mean, var = _BatchStatistics.apply(x, self.weight, self.bias, self.eps)
        update_running(self, mean, var)
        return y


def synchronised(bn: nn.Module) -> bool:
    """Whether `bn` takes the whole data-parallel batch's statistics now: a SyncBatchNorm in training
    in a process group of several."""
    return (
        isinstance(bn, SyncBatchNorm) and bn.training and dist.is_initialized() and dist.get_world_size() > 1
    )


def update_running(bn: _BatchNorm, mean: torch.Tensor, var: torch.Tensor) -> None:
    """BatchNorm's update of its running statistics from a batch's mean and unbiased variance."""
    running_mean, running_var, tracked = bn.running_mean, bn.running_var, bn.num_batches_tracked
    assert running_mean is not None and running_var is not None and tracked is not None
    with torch.no_grad():
        tracked.add_(1)
        factor = bn.momentum if bn.momentum is not None else 1 / int(tracked)
        running_mean.lerp_(mean, factor)
        running_var.lerp_(var, factor)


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
