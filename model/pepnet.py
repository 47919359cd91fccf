"""PEPNet: a point-based network for event-camera 6-DOF pose relocalisation.

Ren et al., "A Simple and Effective Point-based Network for Event Camera
6-DOFs Pose Relocalization", CVPR 2024. Points stay in time order throughout;
see docs/DESIGN.md, the network, for every choice made here.

Input: [B, N, 3] normalised (x, y, t) in time order (pepnet.events).
Output: [B, 6] standardised (translation xyz, Euler xyz).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pepnet.model import folded_bn, kernels, residual_block, train_ops
from pepnet.model.config import PEPNetConfig
from pepnet.model.sampling import Samples, gather_points, sample_stages, weigh_time


class LinearBN(nn.Module):
    """relu?(BatchNorm(Linear(x)) + residual?) over the last (channel) axis of a tensor of any rank."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.linear = nn.Linear(d_in, d_out)
        self.bn = nn.BatchNorm1d(d_out)

    def forward(
        self, x: torch.Tensor, relu: bool = False, residual: torch.Tensor | None = None
    ) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(-1, shape[-1])
        res = None if residual is None else residual.reshape(flat.shape[0], -1)
        if self.folds(x):
            return folded_bn.linear_bn(flat, self.linear, self.bn, relu, res).reshape(*shape[:-1], -1)
        y = self.bn(
            train_ops.linear(flat, self.linear.weight, self.linear.bias)
            if train_ops.active(self)
            else self.linear(flat)
        )
        if res is not None:
            y = res + y
        if relu:
            y = y.relu_()  # in place: these tensors are the largest of a training step
        return y.reshape(*shape[:-1], -1)

    def folds(self, x: torch.Tensor) -> bool:
        """Whether training folds BatchNorm into the product (model/folded_bn.py). That costs x^T x,
        I^2 products per row against the layer's I x O: worth it for the widening layers, where it
        saves the passes over the wide output. Its variance from x^T x needs fp32 or better: not
        under bf16 autocast."""
        widening = self.linear.in_features < self.linear.out_features
        return train_ops.active(self) and widening and not torch.is_autocast_enabled(x.device.type)

    def after_affine(self, units: torch.Tensor, affine: GeometricAffine) -> torch.Tensor:
        """relu(self(affine's output)) in training, from affine.units [..., 2C]: alpha and beta fold
        into the weights (as in the export): their gradients come from the weights', and none passes
        back over the [..., 2C] inputs."""
        weight, bias = affine.fold_into(self.linear.weight, self.linear.bias)
        flat = units.reshape(-1, units.shape[-1])
        out = folded_bn.linear_bn(flat, self.linear, self.bn, True, None, weight, bias)
        return out.reshape(*units.shape[:-1], -1)


class ResidualBlock(nn.Module):
    """relu(x + BN(Lin2(relu(BN(Lin1(x)))))), applied to every vector along the last axis."""

    def __init__(self, d: int, bottleneck: float):
        super().__init__()
        hidden = int(d * bottleneck)
        self.reduce = LinearBN(d, hidden)
        self.expand = LinearBN(hidden, d)

    def forward(self, x: torch.Tensor, relu: bool = True) -> torch.Tensor:
        """relu: False leaves the final ReLU to the caller (a pooling that applies it as it reads)."""
        if train_ops.active(self):
            if self.expand.folds(x) and kernels.takes(x):  # the block's step as one function
                flat = x.reshape(-1, x.shape[-1])
                return residual_block.residual_block(self, flat, relu).view_as(x)
            # the residual add in the expand layer's product
            return self.expand(self.reduce(x, relu=True), relu=relu, residual=x)
        # Plain calls: the export swaps both layers for Linears with BatchNorm folded in
        # (export/rewrites.py). In place where autograd allows it: the step's largest tensors.
        out = x + self.expand(F.relu(self.reduce(x), inplace=True))
        return out.relu_() if relu else out


class GeometricAffine(nn.Module):
    """PointMLP's standardisation of a group around its centroid, then the centroid concatenated."""

    EPS = 1e-5  # alpha * offsets / (std + EPS) + beta

    def __init__(self, channels: int):
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(channels))
        self.beta = nn.Parameter(torch.zeros(channels))

    def forward(
        self, feats: torch.Tensor, centre_idx: torch.Tensor, neighbours: torch.Tensor
    ) -> torch.Tensor:
        # feats [B, N, C]; centre_idx [B, S] and neighbours [B, S, K] index its points
        if train_ops.active(self) and kernels.takes(feats):
            return kernels.group_affine(feats, centre_idx, neighbours, self.alpha, self.beta, self.EPS)
        grouped, centre = gather_points(feats, neighbours), gather_points(feats, centre_idx)
        b, _, k, _ = grouped.shape  # grouped [B, S, K, C], centre [B, S, C]
        offsets = grouped - centre.unsqueeze(2)
        if train_ops.active(self):
            std = train_ops.per_sample_std(offsets).reshape(b, 1, 1, 1)
        else:
            std = offsets.reshape(b, -1).std(dim=-1).reshape(b, 1, 1, 1)  # one std per sample
        offsets = torch.addcmul(self.beta, offsets, self.alpha / (std + self.EPS))  # one pass over the groups
        return torch.cat([offsets, centre.unsqueeze(2).expand(-1, -1, k, -1)], dim=-1)  # [B, S, K, 2C]

    def units(self, feats: torch.Tensor, centre_idx: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        """The training grouping without alpha and beta (offsets / (std + EPS), then the centroid), for
        a layer that takes them into its weights (fold_into); model/kernels.cpp's loop."""
        ones = torch.ones_like(self.alpha)
        return kernels.group_affine(feats, centre_idx, neighbours, ones, torch.zeros_like(ones), self.EPS)

    def fold_into(self, weight: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A layer's weight [O, 2C] and bias [O] on this affine's output, as the weight and bias that
        give the same on its units: alpha scales the first C columns, beta moves the bias."""
        c = self.alpha.numel()
        alpha, beta = self.alpha.to(weight.dtype), self.beta.to(weight.dtype)
        return torch.cat([weight[:, :c] * alpha, weight[:, c:]], dim=1), bias + weight[:, :c] @ beta


class AttentionPool(nn.Module):
    """Softmax attention over one axis, in place of max-pooling; returns the pooled vector and the weights."""

    def __init__(self, d: int):
        super().__init__()
        self.score = nn.Linear(d, 1)

    def forward(self, x: torch.Tensor, relu: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """relu?(x) [..., L, D] pooled over L (the second-to-last axis) -> [..., D], the weights [..., L]."""
        if train_ops.active(self) and kernels.takes(x):
            return kernels.attention_pool(x, self.score, relu)
        if relu:
            x = F.relu(x)
        weights = torch.softmax(self.score(x), dim=-2)  # [..., L, 1]
        if train_ops.active(self):
            return train_ops.attention_pool(weights, x), weights.squeeze(-1)
        # A batched [1, L] x [L, D] product: no [..., L, D] temporary for weights * x.
        return (weights.transpose(-1, -2) @ x).squeeze(-2), weights.squeeze(-1)


class MaxPool(nn.Module):
    """Max over one axis (PointNet's pooling): the ablation of AttentionPool, same interface."""

    def forward(self, x: torch.Tensor, relu: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        pooled, where = x.max(dim=-2)  # [..., D]
        return (pooled.relu_() if relu else pooled), where  # max(relu(x)) = relu(max(x))


class Stage(nn.Module):
    """Group around given centroids, standardise, extract locally, aggregate in time, extract globally.

    Sampling (which centroids, which neighbours) is decided for all stages at
    once by PEPNet.sample, so that one farthest point run serves every stage
    and the exported graph can compute the indices apart from the network.
    """

    def __init__(
        self,
        d_in: int,
        d_out: int,
        centroids: int,
        k: int,
        n_local: int,
        n_global: int,
        bottleneck: float,
        pool: str = "attention",
        xyz: bool = False,
    ):
        super().__init__()
        self.centroids, self.k, self.xyz = centroids, k, xyz
        self.affine = GeometricAffine(d_in)
        # Widths double from stage to stage, so concatenating the centroid already gives d_out
        # channels; only a mismatch (stage 1, or the xyz offsets appended) needs a layer.
        grouped = 2 * d_in + (3 if xyz else 0)
        self.transfer = LinearBN(grouped, d_out) if grouped != d_out else None
        self.local = nn.Sequential(*[ResidualBlock(d_out, bottleneck) for _ in range(n_local)])
        self.pool = AttentionPool(d_out) if pool == "attention" else MaxPool()
        self.glob = nn.Sequential(*[ResidualBlock(d_out, bottleneck) for _ in range(n_global)])

    def forward(
        self,
        feats: torch.Tensor,
        centre_idx: torch.Tensor,
        neighbours: torch.Tensor,
        xyz: torch.Tensor | None = None,
    ) -> torch.Tensor:
        # feats [B, N, C] and xyz [B, N, 3] (for self.xyz) of the N points; centre_idx [B, S] and
        # neighbours [B, S, K] index them, ascending
        # Stage 1 in training: its features, the points, need no gradient, so the affine's alpha
        # and beta can fold into the transfer layer's weights (LinearBN.after_affine)
        constant = not (self.xyz or feats.requires_grad)
        if self.transfer is not None and constant and self.transfer.folds(feats) and kernels.takes(feats):
            units = self.affine.units(feats, centre_idx, neighbours)
            return self.extract(self.transfer.after_affine(units, self.affine))
        x = self.affine(feats, centre_idx, neighbours)  # [B, S, K, 2C]
        if self.xyz:
            assert xyz is not None
            offsets = gather_points(xyz, neighbours) - gather_points(xyz, centre_idx).unsqueeze(2)
            x = torch.cat([x, offsets], dim=-1)  # [B, S, K, 2C + 3]
        if self.transfer is not None:
            x = self.transfer(x, relu=True)  # [B, S, K, D]
        return self.extract(x)

    def extract(self, x: torch.Tensor) -> torch.Tensor:
        """The grouped features [B, S, K, D] -> [B, S, D]: local blocks, pooling, global blocks."""
        # the last local block's ReLU is the pooling's to apply, as it reads (model/kernels.py)
        for i, block in enumerate(self.local, start=1):
            x = block(x, relu=i < len(self.local))
        x, _ = self.pool(x, relu=len(self.local) > 0)  # [B, S, D]
        return self.glob(x)


class PEPNet(nn.Module):
    def __init__(self, config: PEPNetConfig):
        super().__init__()
        self.config = c = config
        d_ins = (3, *c.widths[:-1])
        self.stages = nn.ModuleList(
            # stage 1's features are the coordinates already: xyz offsets from stage 2 on
            Stage(d_in, d_out, s, c.k, nl, ng, c.bottleneck, c.pool, c.stage_xyz and i > 0)
            for i, (d_in, d_out, s, nl, ng) in enumerate(
                zip(d_ins, c.widths, c.centroids, c.local_blocks, c.global_blocks, strict=True)
            )
        )
        # temporal = "none" (ablation) pools the last stage's steps without the Bi-LSTM
        self.lstm = (
            nn.LSTM(c.widths[-1], c.hidden, batch_first=True, bidirectional=True)
            if c.temporal == "lstm"
            else None
        )
        width = 2 * c.hidden if self.lstm is not None else c.widths[-1]
        self.temporal = AttentionPool(width)
        self.head = nn.Sequential(
            nn.Linear(width, c.head_width),
            nn.BatchNorm1d(c.head_width),
            nn.ReLU(),
            nn.Dropout(c.dropout),
            nn.Linear(c.head_width, 6),
        )

    def sample(self, points: torch.Tensor) -> Samples:
        """points [B, N, 3] -> per stage (centroids [B, S], neighbours [B, S, K]), in time order."""
        c = self.config
        return sample_stages(points, c.centroids, c.k, c.t_scale)

    def forward_sampled(self, points: torch.Tensor, samples: Samples) -> tuple[torch.Tensor, torch.Tensor]:
        """The network on given sampling indices (from sample): pose [B, 6] and attention [B, S3]."""
        feats = xyz = weigh_time(points, self.config.t_scale)
        for stage, (centre_idx, neighbours) in zip(self.stages, samples, strict=True):
            if self.config.stage_xyz:
                feats = stage(feats, centre_idx, neighbours, xyz)  # [B, S, D]
                xyz = gather_points(xyz, centre_idx)  # [B, S, 3]: the next stage's points
            else:
                feats = stage(feats, centre_idx, neighbours)
        seq = self.lstm(feats)[0] if self.lstm is not None else feats  # [B, S3, 2H], in time order
        pooled, attention = self.temporal(seq)  # [B, 2H], [B, S3]
        return self.head(pooled), attention

    def forward_with_attention(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points [B, N, 3] -> pose [B, 6] and the A-Bi-LSTM attention over the last stage's steps [B, S3]."""
        return self.forward_sampled(points, self.sample(points))

    def forward(self, points: torch.Tensor, samples: Samples | None = None) -> torch.Tensor:
        """points [B, N, 3] -> pose [B, 6]; samples: the indices sample() would give, if known already."""
        return self.forward_sampled(points, self.sample(points) if samples is None else samples)[0]


def build(variant_or_config: str | PEPNetConfig) -> PEPNet:
    from pepnet.model.config import get_config

    cfg = get_config(variant_or_config) if isinstance(variant_or_config, str) else variant_or_config
    return PEPNet(cfg)
