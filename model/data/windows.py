"""Windows of a sequence and their pose labels (docs/DESIGN.md, windows and labels).

Two ways to cut a recorded sequence, both into windows of N + 1 events:
- "stream": `pepnet.events.cut_windows`, consecutive and non-overlapping, the
  rule the server and the SDKs apply to a live stream;
- "pose": the paper's benchmark protocol, one window per ground-truth pose
  (200 Hz in IJRR), made of the last N + 1 events at or before that pose, so
  neighbouring windows overlap and every pose of the sequence is scored.
Either way a window is a run of N + 1 events, so the service's rule (any such
run, labelled at its last event) holds for both. A window's label is the pose at its last event:
positions interpolated linearly and rotations by slerp between the ground-truth
samples; the regression target's Euler angles ('xyz', extrinsic, as scipy's
`as_euler('xyz')`) are unwrapped along the sequence so that they do not jump by
2 pi. Labels are cached beside the sequence, keyed by its cache key and N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pepnet.events import cut_windows
from pepnet.model.data import cache
from pepnet.model.data.splits import carve_validation, novel_split, random_split
from pepnet.model.data.types import Sequence

__all__ = [
    "WINDOW_KINDS",
    "WindowLabels",
    "carve_validation",
    "cut",
    "label_windows",
    "make_windows",
    "novel_split",
    "pose_windows",
    "random_split",
]

WINDOW_KINDS = ("stream", "pose")


@dataclass
class WindowLabels:
    t_end: npt.NDArray[np.int64]  # [W] us, time of each window's last event
    translation: npt.NDArray[np.float64]  # [W, 3] metres
    quaternion: npt.NDArray[np.float64]  # [W, 4] x, y, z, w; sign kept continuous along the sequence
    euler: npt.NDArray[np.float64]  # [W, 3] radians, 'xyz' extrinsic, unwrapped
    valid: npt.NDArray[np.bool_]  # [W] t_end inside the ground truth's time span (else the end pose)

    def __len__(self) -> int:
        return len(self.t_end)

    @property
    def targets(self) -> npt.NDArray[np.float32]:
        """[W, 6] regression targets (tx, ty, tz, ex, ey, ez)."""
        return np.concatenate([self.translation, self.euler], axis=1).astype(np.float32)


def pose_windows(sequence: Sequence, n: int) -> npt.NDArray[np.int64]:
    """[W, 2] bounds of one window per ground-truth pose: the last n + 1 events at or before it.

    Poses preceded by fewer than n + 1 events, or with no event since the
    previous pose (nothing new to see), get no window.
    """
    if sequence.trajectory is None:
        raise ValueError(f"sequence {sequence.name!r}: no ground truth to place pose windows at")
    stops = np.searchsorted(sequence.events.t, sequence.trajectory.t, side="right")
    stops = np.unique(stops[stops >= n + 1])  # one window per distinct last event
    return np.stack([stops - (n + 1), stops], axis=1).astype(np.int64)


def cut(sequence: Sequence, n: int, kind: str) -> npt.NDArray[np.int64]:
    """The [W, 2] window bounds of a sequence, cut the given way ("stream" or "pose")."""
    if kind == "stream":
        return cut_windows(len(sequence.events), n)
    if kind == "pose":
        return pose_windows(sequence, n)
    raise ValueError(f"windows: must be one of {WINDOW_KINDS}, got {kind!r}")


def make_windows(sequence: Sequence, n: int) -> tuple[npt.NDArray[np.int64], WindowLabels]:
    """Bounds [W, 2] of the windows of N + 1 events and their labels."""
    bounds = cut_windows(len(sequence.events), n)
    return bounds, label_windows(sequence, bounds)


def label_windows(
    sequence: Sequence, bounds: npt.NDArray[np.int64], *, use_cache: bool = True
) -> WindowLabels:
    """The pose at each window's last event (vectorised; cached when the sequence has a cache key)."""
    if sequence.trajectory is None:
        raise ValueError(f"sequence {sequence.name!r}: no ground truth to label windows with")
    bounds = np.asarray(bounds, dtype=np.int64)
    n = int(bounds[0, 1] - bounds[0, 0]) - 1 if len(bounds) else 0
    path = key = None
    if use_cache and sequence.cache_key is not None and sequence.cache_dir is not None:
        key = cache.combine(sequence.cache_key, cache.digest(bounds))
        path = sequence.cache_dir / f"labels-n{n}-{key[:8]}{cache.SUFFIX}"  # stream and pose windows apart
        if (hit := cache.load(path, key)) is not None:
            return WindowLabels(**hit)
    labels = _interpolate(sequence, bounds)
    if path is not None and key is not None:
        cache.save(path, key, vars(labels))
    return labels


def _interpolate(sequence: Sequence, bounds: npt.NDArray[np.int64]) -> WindowLabels:
    from scipy.spatial.transform import Rotation

    assert sequence.trajectory is not None
    t_end = sequence.events.t[bounds[:, 1] - 1] if len(bounds) else np.zeros(0, np.int64)
    position, quaternion, inside = sequence.trajectory.interpolate(t_end)
    # q and -q are the same rotation: keep the sign continuous so the sequence has no jumps.
    if len(quaternion) > 1:
        flips = np.cumsum(np.einsum("ij,ij->i", quaternion[1:], quaternion[:-1]) < 0) % 2
        quaternion[1:] *= np.where(flips == 1, -1.0, 1.0)[:, None]
    euler = Rotation.from_quat(quaternion).as_euler("xyz") if len(quaternion) else np.zeros((0, 3))
    return WindowLabels(t_end, position, quaternion, np.unwrap(euler, axis=0), inside)
