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

from pepnet.model.pepnet import LinearBN, PEPNet, Stage
from pepnet.model.sampling import gather_points


def folded_linear(linear: nn.Linear, bn: nn.BatchNorm1d) -> nn.Linear:
    """One Linear equal to bn(linear(x)) in eval mode: W' = s W, b' = s (b - mean) + beta, s = gamma / sd."""
    assert bn.running_mean is not None and bn.running_var is not None  # eval-mode statistics
    scale = bn.weight.double() / (bn.running_var.double() + bn.eps).sqrt()
    out = nn.Linear(linear.in_features, linear.out_features)
    with torch.no_grad():
        out.weight.copy_(linear.weight.double() * scale[:, None])
        out.bias.copy_((linear.bias.double() - bn.running_mean.double()) * scale + bn.bias.double())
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
    expanded over K and multiplies the result by the transfer weights; tract
    cannot simplify a MatMul over a Concat of an Expand. Here the transfer is
    two products, W_o offsets + W_c centre, the second once per centroid and
    broadcast over K (K times fewer multiplications for that half); without a
    transfer, the centroid rows are gathered K times, as the Expand did.

    The blocks run on 2-D [rows, channels] views (reshapes to constant shapes,
    -1 for the batch): every Linear is then one Gemm with its bias, which
    onnxruntime fuses with the ReLU after it, instead of a MatMul, an Add and a
    ReLU, each a pass over the [B, S, K, D] tensor.
    """

    def __init__(self, stage: Stage):
        super().__init__()
        self.stage = stage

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
        grouped, centre = gather_points(feats, neighbours), gather_points(feats, centre_idx)
        b = grouped.shape[0]
        offsets = grouped - centre.unsqueeze(2)  # GeometricAffine.forward, up to its Concat
        std = offsets.reshape(b, -1).std(dim=-1).reshape(b, 1, 1, 1)
        offsets = torch.addcmul(st.affine.beta, offsets, st.affine.alpha / (std + 1e-5)).reshape(-1, c)
        if st.transfer is not None:
            assert isinstance(st.transfer, nn.Linear)  # folded
            w = st.transfer.weight
            x = F.linear(offsets, w[:, :c], st.transfer.bias)
            if st.xyz:  # Stage.forward's xyz offsets, the last 3 input channels
                assert xyz is not None
                moved = gather_points(xyz, neighbours) - gather_points(xyz, centre_idx).unsqueeze(2)
                x = x + F.linear(moved.reshape(-1, 3), w[:, 2 * c :])
            x = x.reshape(-1, k, d) + F.linear(centre.reshape(-1, c), w[:, c : 2 * c]).unsqueeze(1)
            x = F.relu(x).reshape(-1, d)
        else:
            repeated = gather_points(feats, centre_idx.unsqueeze(-1).expand(-1, -1, k)).reshape(-1, c)
            x = torch.cat([offsets, repeated], dim=-1)
        x = st.local(x)  # [B * S * K, D]
        x, _ = st.pool(x.reshape(-1, k, d))  # over the K neighbours: [B * S, D]
        return st.glob(x).reshape(-1, s, d)


def export_copy(model: PEPNet) -> PEPNet:
    """The copy that is exported: BatchNorm folded, stages in their portable form."""
    folded = fold_batchnorm(model)
    folded.stages = nn.ModuleList(PortableStage(s) for s in folded.stages)  # type: ignore[arg-type]
    return folded
