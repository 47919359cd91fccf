"""The network as exported: a copy of the trained model rewritten into fewer, more portable operators.

Each rewrite computes the same function as the PyTorch module it replaces, up
to float32 rounding (the parity tests hold the outputs within 1e-4 of PyTorch);
the model passed in and its parameter names stay as they are.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from pepnet.model.pepnet import AttentionPool, GeometricAffine, LinearBN, PEPNet, Stage


def folded_linear(linear: nn.Linear, bn: nn.BatchNorm1d) -> nn.Linear:
    """One Linear equal to bn(linear(x)) in eval mode: W' = s W, b' = s (b - mean) + beta, s = gamma / sd."""
    assert bn.running_mean is not None and bn.running_var is not None  # eval-mode statistics
    scale = bn.weight.double() / (bn.running_var.double() + bn.eps).sqrt()
    out = nn.Linear(linear.in_features, linear.out_features)
    with torch.no_grad():
        out.weight.copy_(linear.weight.double() * scale[:, None])
        out.bias.copy_((linear.bias.double() - bn.running_mean.double()) * scale + bn.bias.double())
    return out


def affine_folded(transfer: nn.Module, affine: GeometricAffine) -> nn.Linear:
    """One Linear equal to transfer (folded) after the affine's alpha * u + beta on its first C inputs."""
    assert isinstance(transfer, nn.Linear)  # BatchNorm folded already
    out = nn.Linear(transfer.in_features, transfer.out_features)
    with torch.no_grad():
        weight, bias = affine.fold_into(transfer.weight.double(), transfer.bias.double())
        out.weight.copy_(weight)
        out.bias.copy_(bias)
    return out


def fold_batchnorm(model: PEPNet) -> PEPNet:
    """A copy of the model (eval mode) with every BatchNorm folded into the Linear before it.

    Fewer nodes and no reshapes around them in the exported graph (a Linear
    works on any rank). The model passed in is left as it is.
    """
    folded = copy.deepcopy(model).eval()
    for module in list(folded.modules()):
        for name, child in module.named_children():
            if isinstance(child, LinearBN):
                setattr(module, name, folded_linear(child.linear, child.bn))
        if isinstance(module, nn.Sequential):  # the head: Linear, BatchNorm1d, ReLU, ...
            for i in range(len(module) - 1):
                if isinstance(module[i], nn.Linear) and isinstance(module[i + 1], nn.BatchNorm1d):
                    module[i], module[i + 1] = folded_linear(module[i], module[i + 1]), nn.Identity()
    return folded


class PortableStage(nn.Module):
    """Stage.forward (GeometricAffine, transfer, blocks, pool) in fewer, more portable operators.

    PyTorch's graph concatenates the standardised neighbours with the centroid
    expanded over K; tract cannot simplify a MatMul over a Concat of an Expand,
    so here the centroid rows are gathered K times instead, and the transfer
    is one Gemm over the concatenation with its ReLU fused. (Two products,
    W_o offsets + W_c centre broadcast over K, do fewer multiplications but
    cost two more passes over the [B * S * K, D] tensor; docs/EXPORT.md.) The
    offsets are the neighbours less those gathered rows, a difference of two
    tensors of one shape: onnxruntime is slow at broadcasting over small inner
    axes (the [B, S, 1, 3] centre, the [B, 1, 1, C] scale), which cost the
    first stage 0.8 ms per window. Where a transfer follows, GeometricAffine's
    alpha and beta are folded into its weights; otherwise they are one addcmul.

    The blocks run on 2-D [rows, channels] views (reshapes to constant shapes,
    -1 for the batch): every Linear is then one Gemm with its bias, which
    onnxruntime fuses with the ReLU after it, instead of a MatMul, an Add and a
    ReLU, each a pass over the [B, S, K, D] tensor. The gathers (gather_points'
    rows of the flat view at idx + b * N) and the standard deviation use the
    stage's constant sizes too, and one offset b * N serves all of a stage's
    gathers: about 4 nodes a gather instead of 19 of shape arithmetic, which
    onnxruntime-web pays for at session creation (docs/EXPORT.md).
    """

    def __init__(self, stage: Stage, points: int):
        super().__init__()
        self.stage, self.points = stage, points  # points: N of the stage's input
        self.transfer = None if stage.transfer is None else affine_folded(stage.transfer, stage.affine)

    def gather(self, rows: torch.Tensor, c: int, idx: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """rows [B, N, c], idx [B, *S] -> [B, *S, c], as gather_points (offsets [B, 1]: b * N)."""
        return rows.reshape(-1, c)[idx + offsets.reshape(-1, *[1] * (idx.dim() - 1))]

    def forward(
        self,
        feats: torch.Tensor,
        centre_idx: torch.Tensor,
        neighbours: torch.Tensor,
        xyz: torch.Tensor | None = None,
    ) -> torch.Tensor:
        st = self.stage
        s, k, c = st.centroids, st.k, st.affine.alpha.numel()  # Python ints: constant shapes in the graph
        d = 2 * c if st.transfer is None else st.transfer.out_features
        rows = torch.arange(centre_idx.shape[0], device=centre_idx.device).unsqueeze(1) * self.points  # b * N
        grouped = self.gather(feats, c, neighbours, rows).reshape(-1, s * k * c)
        repeated = self.gather(feats, c, centre_idx.unsqueeze(-1).expand(-1, -1, k), rows).reshape(
            -1, s * k * c
        )
        flat = grouped - repeated  # GeometricAffine's offsets, [B, S * K * C]: no broadcast over small axes
        mean = flat.mean(dim=-1, keepdim=True)  # Tensor.std (unbiased) with a constant count
        std = ((flat - mean).square().sum(dim=-1, keepdim=True) / (s * k * c - 1)).sqrt()
        scaled = (flat / (std + st.affine.EPS)).reshape(-1, c)  # by one number per window
        if self.transfer is None:
            scaled = torch.addcmul(st.affine.beta, scaled, st.affine.alpha)
        x = torch.cat([scaled, repeated.reshape(-1, c)], dim=-1)  # [B * S * K, 2C]: GeometricAffine's output
        if st.xyz:  # Stage.forward's xyz offsets, the last 3 input channels
            assert xyz is not None
            moved = self.gather(xyz, 3, neighbours, rows) - self.gather(xyz, 3, centre_idx, rows).unsqueeze(2)
            x = torch.cat([x, moved.reshape(-1, 3)], dim=-1)
        if self.transfer is not None:
            x = F.relu(self.transfer(x))  # one Gemm with its ReLU
        x = st.local(x)  # [B * S * K, D]
        x, _ = st.pool(x.reshape(-1, k, d))  # over the K neighbours: [B * S, D]
        return st.glob(x).reshape(-1, s, d)


def export_copy(model: PEPNet) -> PEPNet:
    """The copy that is exported: BatchNorm folded, attention scores without their bias, portable stages."""
    folded = fold_batchnorm(model)
    for pool in list(folded.modules()):
        if isinstance(pool, AttentionPool):  # a softmax does not change when its scores shift together
            score = nn.Linear(pool.score.in_features, 1, bias=False)
            with torch.no_grad():
                score.weight.copy_(pool.score.weight)
            pool.score = score
    inputs = (model.config.num_points, *model.config.centroids[:-1])  # each stage's N
    folded.stages = nn.ModuleList(PortableStage(s, n) for s, n in zip(folded.stages, inputs, strict=True))  # type: ignore[arg-type]
    return folded
