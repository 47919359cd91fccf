"""FPS and KNN indices computed once per window, for windows sampled by the deterministic rule.

The indices depend on a window's coordinates only, never on the weights, and
the deterministic rule (`pepnet.events.window_points`) always gives a window
the same coordinates. So they are computed once, here, instead of in every
forward pass of every epoch: in a PEPNet-tiny training step the 512-step
farthest point run costs more than the network (bench/bench_train.py). They
are kept as int16 (every index is below N) and cached beside the sequence,
keyed by the window bounds, N, the centroids and K.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch

from pepnet.events import window_points
from pepnet.model.config import PEPNetConfig
from pepnet.model.data import cache
from pepnet.model.data.types import Sequence
from pepnet.model.sampling import Samples, sample_stages

WindowSamples = list[npt.NDArray[np.int16]]  # [centroids_1, neighbours_1, centroids_2, ...], each [W, ...]


def window_samples(
    sequence: Sequence, bounds: npt.NDArray[np.int64], config: PEPNetConfig, batch_size: int = 64
) -> WindowSamples:
    """Every stage's centroid and neighbour indices for each window of bounds (cached when possible)."""
    bounds = np.asarray(bounds, dtype=np.int64)
    path = key = None
    if sequence.cache_key is not None and sequence.cache_dir is not None:
        scale = () if config.t_scale == 1 else (config.t_scale,)  # keeps the unscaled caches' keys
        key = cache.combine(
            sequence.cache_key, cache.digest(bounds), config.num_points, config.centroids, config.k, *scale
        )
        path = sequence.cache_dir / f"samples-n{config.num_points}-{key[:8]}{cache.SUFFIX}"
        if (hit := cache.load(path, key)) is not None:
            return [hit[f"a{i}"] for i in range(2 * len(config.centroids))]
    width, height = sequence.sensor
    ev = sequence.events
    parts: list[list[npt.NDArray[np.int16]]] = []
    with torch.no_grad():
        for first in range(0, len(bounds), batch_size):
            points = np.stack(
                [
                    window_points(ev.t[a:b], ev.x[a:b], ev.y[a:b], config.num_points, width, height)
                    for a, b in bounds[first : first + batch_size]
                ]
            )
            stages = sample_stages(torch.from_numpy(points), config.centroids, config.k, config.t_scale)
            parts.append([i.numpy().astype(np.int16) for pair in stages for i in pair])
    arrays = [np.concatenate(column) for column in zip(*parts, strict=True)] if parts else []
    if path is not None and key is not None:
        cache.save(path, key, {f"a{i}": a for i, a in enumerate(arrays)})
    return arrays


def as_samples(flat: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> Samples:
    """A batch's flat [centroids_1, neighbours_1, ...] (as the DataLoader stacks them) -> PEPNet's pairs."""
    flat = [t.long() for t in flat]
    return list(zip(flat[0::2], flat[1::2], strict=True))


def batch_samples(item: dict, device: torch.device) -> list[Samples]:
    """The extra forward argument of a batch: its precomputed sampling indices, if it carries them."""
    return [as_samples([t.to(device) for t in item["samples"]])] if "samples" in item else []
