"""The training step's per-group operations as fused CPU loops (model/kernels.cpp): building them,
and grouping and pooling as autograd functions (model/residual_block.py uses the BatchNorm loops,
model/folded_bn.py the column sums).

A stage groups its points (gather the K neighbours and the centroid, the
geometric affine, the concatenation) and pools each group (a score per
neighbour, a softmax over them, the weighted sum). In torch ops each of these
writes and reads back tensors of the whole batch: [B, S, K, C] offsets, their
normalisation, the concatenation, the gradients of each and their sums.
Those are 25-100 MB each at 32 windows, so every pass runs at memory speed:
over a third of a PEPNet-tiny step went to these two (docs/RESULTS.md,
training speed). A group is a few kilobytes, so these loops keep it in the
first-level cache and write only their outputs; the previous stage's
features they gather from stay in the second-level cache.

The C++ file is built at first use by torch's extension builder (the C++
compiler the project already needs; `make install` builds it ahead) for
this machine's CPU (`-march=native`) and cached in torch's extension folder
(`TORCH_EXTENSIONS_DIR`, by default under ~/.cache: set it per machine
where machines of different CPUs share a home). Where it cannot be built (`available()`
is False, with a warning), or for tensors it does not take (not on the CPU,
not float32/float64: `takes()`), the network keeps its torch forms
(model/train_ops.py). Both functions equal the plain forms to float
rounding, gradients included (tests/test_kernels.py, in float64).
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import torch

log = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("kernels.cpp")


@functools.cache
def available() -> bool:
    """Build (once per source, cached by torch) and load the kernels; False, with a warning, where
    that fails."""
    from torch.utils import cpp_extension

    # the ninja wheel installs next to this interpreter, which need not be on PATH
    if shutil.which("ninja") is None:
        os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    try:
        cpp_extension.load(
            name="pepnet_kernels",
            sources=[str(SOURCE)],
            # omp simd: the sums over a row may vectorise, in any order
            extra_cflags=["-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd"],
            is_python_module=False,
            verbose=False,
        )
    except Exception as e:  # no compiler, no ninja, a compile or load error: torch's forms serve
        log.warning("the fused training kernels could not be built (%s); training uses torch's forms", e)
        return False
    return True


def takes(*tensors: torch.Tensor) -> bool:
    """Whether the kernels serve these tensors: on the CPU, float32 or float64, and built."""
    return all(t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64) for t in tensors) and (
        available()
    )


def relu_grad_sums(grad: torch.Tensor, out: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """grad [M, C] where out > 0 and 0 elsewhere (the gradient through a ReLU whose output is `out`),
    or grad itself where `out` is None, and its column sums [C] in float64: one pass (model/folded_bn.py's
    sums of x and of its gradients)."""
    grad, out = grad.contiguous(), None if out is None else out.contiguous()
    if takes(grad):
        dz, sums = torch.ops.pepnet.relu_grad_sums(grad, out)
        return dz, sums
    dz = grad if out is None else torch.ops.aten.threshold_backward(grad, out, 0)
    return dz, dz.sum(0).double()


class _GroupAffine(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, feats: torch.Tensor, centres: torch.Tensor, neighbours: torch.Tensor,
        alpha: torch.Tensor, beta: torch.Tensor, eps: float,
    ) -> torch.Tensor:  # fmt: skip
        x, stats = torch.ops.pepnet.group_affine_forward(feats, neighbours, centres, alpha, beta, eps)
        ctx.save_for_backward(feats, centres, neighbours, alpha, stats)
        ctx.eps = eps
        return x

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor):  # type: ignore[override]
        feats, centres, neighbours, alpha, stats = ctx.saved_tensors
        dfeats, dalpha, dbeta = torch.ops.pepnet.group_affine_backward(
            grad.contiguous(), feats, neighbours, centres, alpha, stats, ctx.eps
        )
        return dfeats, None, None, dalpha, dbeta, None


def group_affine(
    feats: torch.Tensor, centres: torch.Tensor, neighbours: torch.Tensor, alpha: torch.Tensor,
    beta: torch.Tensor, eps: float,
) -> torch.Tensor:  # fmt: skip
    """feats [B, N, C], centres [B, S] and neighbours [B, S, K] indexing N -> [B, S, K, 2C]: the
    neighbours' offsets from their centroid, alpha * offsets / (std + eps) + beta with one std per
    sample, then the centroid's features (GeometricAffine's plain form)."""
    args = feats.contiguous(), centres.contiguous(), neighbours.contiguous(), alpha, beta, eps
    return _GroupAffine.apply(*args)


class _AttentionPool(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool
    ):
        pooled, weights = torch.ops.pepnet.attention_pool_forward(x, weight, bias, relu)
        ctx.save_for_backward(x, weight, weights, pooled)
        ctx.relu = relu
        return pooled, weights

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor, grad_weights: torch.Tensor | None):  # type: ignore[override]
        x, weight, weights, pooled = ctx.saved_tensors
        grad_weights = torch.zeros_like(weights) if grad_weights is None else grad_weights.contiguous()
        dx, dweight, dbias = torch.ops.pepnet.attention_pool_backward(
            grad.contiguous(), grad_weights, x, weight, weights, pooled, ctx.relu
        )
        return dx, dweight.view_as(weight), dbias, None


def attention_pool(
    x: torch.Tensor, score: torch.nn.Linear, relu: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """x [..., L, D] -> with v = relu?(x), the softmax_L(score(v))-weighted sum of v [..., D] and the
    weights [..., L] (AttentionPool's plain form, after a ReLU where `relu`)."""
    *lead, length, width = x.shape
    pooled, weights = _AttentionPool.apply(
        x.reshape(-1, length, width).contiguous(), score.weight, score.bias, relu
    )
    return pooled.view(*lead, width), weights.view(*lead, length)
