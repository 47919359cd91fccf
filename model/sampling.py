"""Time-ordered farthest point sampling and K-nearest-neighbour grouping.

Plain tensor operations with fixed-count loops only, so that the ONNX export
turns them into standard operators (no custom op, no CUDA extension).

Exactness: distances are formed as ((dx^2 + dy^2) + dt^2) elementwise, never
through a matrix product, so that PyTorch, NumPy and ONNX produce the same
bits and therefore the same indices; ties go to the lowest index everywhere
(argmax returns the first maximum; knn resolves equal distances by index).
"""

from __future__ import annotations

import itertools

import torch


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points [B, N, C], idx [B, *S] -> [B, *S, C].

    Whole rows of the flat [B * N, C] view at idx + b * N: one row copy per
    index, and one ONNX Gather in the export (not a GatherElements on an
    index expanded to C channels).
    """
    b, n, c = points.shape
    offsets = torch.arange(b, device=idx.device).reshape(b, *[1] * (idx.dim() - 1)) * n
    return points.reshape(b * n, c)[idx + offsets]


def squared_distances(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """query [B, S, 3], points [B, N, 3] -> [B, S, N] squared Euclidean distances."""
    qx, qy, qt = query.unsqueeze(2).unbind(-1)  # each [B, S, 1]
    px, py, pt = points.unsqueeze(1).unbind(-1)  # each [B, 1, N]
    d = (qx - px).square_()  # in place: half the memory traffic of the [B, S, N] result
    d += (qy - py).square_()
    d += (qt - pt).square_()
    return d


def farthest_point_order(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """FPS from the earliest point: xyz [B, N, 3] -> [B, n] indices in the order chosen."""
    b, num, _ = xyz.shape
    x, y, t = xyz.unbind(-1)  # each [B, N]
    nearest = torch.full((b, num), float("inf"), dtype=xyz.dtype, device=xyz.device)
    current = torch.zeros(b, 1, dtype=torch.long, device=xyz.device)  # index 0: the earliest event
    chosen = []
    for _ in range(n):
        chosen.append(current)
        cx, cy, ct = x.gather(1, current), y.gather(1, current), t.gather(1, current)  # each [B, 1]
        d = ((x - cx) ** 2 + (y - cy) ** 2) + (t - ct) ** 2
        nearest = torch.minimum(nearest, d)
        current = nearest.argmax(dim=1, keepdim=True)
    return torch.cat(chosen, dim=1)


def farthest_point_sample(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """FPS centroids in time order: xyz [B, N, 3] -> [B, n] ascending indices."""
    return farthest_point_order(xyz, n).sort(dim=1).values


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """K nearest points of each query, in time order: [B, S, 3], [B, N, 3] -> [B, S, k] ascending."""
    d = squared_distances(query, points)  # [B, S, N], float32 >= 0
    # TopK does not promise which of several equal distances it keeps. For
    # non-negative floats the bit pattern orders like the value, so one int64
    # key (distance bits, then index) ranks by distance with ties to the lower
    # index, exactly.
    n = d.shape[-1]
    shift = max(n - 1, 1).bit_length()
    index = torch.arange(n, device=d.device)
    key = (d.view(torch.int32).long() << shift) | index  # [B, S, N]
    nearest = key.topk(k, dim=-1, largest=False, sorted=False).values & ((1 << shift) - 1)
    return nearest.sort(dim=-1).values


def nested_centroids(xyz: torch.Tensor, counts: tuple[int, ...]) -> list[torch.Tensor]:
    """The centroids of every stage from ONE farthest point run: xyz [B, N, 3] -> [B, counts[s]] each.

    Stage s samples counts[s] points from stage s-1's centroids (sorted, so in
    time order) and its indices point into that set. FPS from the same first
    point on a set that FPS itself selected returns a prefix of the larger
    run's order (tests/test_export_sampling.py proves it for this sorting), so
    stage s's centroids are the first counts[s] points of the order, located
    in stage s-1's sorted set by inverting the sort. Identical to running
    farthest_point_sample per stage wherever FPS selects distinct points.
    """
    order = farthest_point_order(xyz, counts[0])  # [B, counts[0]] original indices, order chosen
    stages = [order.sort(dim=1).values]
    for previous, current in itertools.pairwise(counts):
        sort = order[:, :previous].argsort(dim=1, stable=True)  # position -> rank in the sorted set
        rank = sort.argsort(dim=1)  # [B, previous]: where order[:, i] sits in stage s-1's set
        stages.append(rank[:, :current].sort(dim=1).values)
    return stages


def weigh_time(points: torch.Tensor, t_scale: float) -> torch.Tensor:
    """points [B, N, 3] with t multiplied by t_scale (a power of two: exact), the coordinates the
    network samples and reads (PEPNetConfig.t_scale)."""
    if t_scale == 1:
        return points
    return points * torch.tensor([1.0, 1.0, t_scale], dtype=points.dtype, device=points.device)


Samples = list[tuple[torch.Tensor, torch.Tensor]]  # per stage: centroids [B, S], neighbours [B, S, K]


def sample_stages(points: torch.Tensor, centroids: tuple[int, ...], k: int, t_scale: float = 1.0) -> Samples:
    """points [B, N, 3] -> per stage (centroids [B, S], neighbours [B, S, K]), all indices ascending;
    distances on (x, y, t_scale * t) (weigh_time).

    Each stage's indices point into the previous stage's points (stage 1: the N
    input points). They depend on the coordinates only, never on the weights,
    so a window sampled deterministically can compute them once and keep them
    (model/data/samples.py).
    """
    points = weigh_time(points, t_scale)
    samples = []
    xyz = points
    for centre_idx in nested_centroids(points, centroids):  # one FPS for all stages
        centre_xyz = gather_points(xyz, centre_idx)  # [B, S, 3]
        samples.append((centre_idx, knn(centre_xyz, xyz, k)))
        xyz = centre_xyz
    return samples
