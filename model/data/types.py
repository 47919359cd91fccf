"""The in-memory form of a recorded (or simulated) sequence, whatever file it came from.

Conventions (docs/DESIGN.md, data): timestamps int64 microseconds, x column and y row
uint16, polarity uint8 0/1 (1 = brighter); poses camera-to-world, positions in
metres, Hamilton quaternions scalar last (x, y, z, w).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt


class DataFileError(ValueError):
    """A data file that breaks a rule; the message names the file, the line and the rule."""

    def __init__(self, path: str | Path, line: int | None, rule: str) -> None:
        self.path, self.line, self.rule = str(path), line, rule
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {rule}")


@dataclass
class Events:
    t: npt.NDArray[np.int64]  # [E] microseconds, non-decreasing
    x: npt.NDArray[np.uint16]  # [E] column
    y: npt.NDArray[np.uint16]  # [E] row
    p: npt.NDArray[np.uint8]  # [E] 1 = brighter, 0 = darker

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.int64)
        self.x = np.asarray(self.x, dtype=np.uint16)
        self.y = np.asarray(self.y, dtype=np.uint16)
        self.p = np.asarray(self.p, dtype=np.uint8)
        if not len(self.t) == len(self.x) == len(self.y) == len(self.p):
            raise ValueError("events: t, x, y and p need the same length")

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, key: slice | npt.NDArray[np.integer] | npt.NDArray[np.bool_]) -> Events:
        return Events(self.t[key], self.x[key], self.y[key], self.p[key])

    @staticmethod
    def concatenate(parts: list[Events]) -> Events:
        return Events(*(np.concatenate([getattr(e, f) for e in parts]) for f in "txyp"))


@dataclass
class Trajectory:
    t: npt.NDArray[np.int64]  # [M] microseconds, strictly increasing
    position: npt.NDArray[np.float64]  # [M, 3] metres, camera centre in the world
    quaternion: npt.NDArray[np.float64]  # [M, 4] x, y, z, w, camera-to-world, unit norm

    def __len__(self) -> int:
        return len(self.t)

    def interpolate(
        self, t: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Pose at times t (us): positions linearly, rotations by slerp (docs/DESIGN.md, windows and labels).

        Returns (position [T, 3], quaternion [T, 4] xyzw, inside [T]); times outside
        the trajectory get the nearest end pose and inside = False.
        """
        from scipy.spatial.transform import Rotation, Slerp

        t = np.asarray(t, dtype=np.int64)
        # Seconds relative to the first pose: float64 keeps microseconds exact for days.
        times = (self.t - self.t[0]) / 1e6
        query = np.clip((t - self.t[0]) / 1e6, times[0], times[-1])
        position = np.stack([np.interp(query, times, self.position[:, k]) for k in range(3)], axis=1)
        if len(times) == 1:
            quaternion = np.repeat(self.quaternion[:1], len(t), axis=0)
        else:
            quaternion = Slerp(times, Rotation.from_quat(self.quaternion))(query).as_quat()
        inside = (t >= self.t[0]) & (t <= self.t[-1])
        return position, quaternion, inside


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics (pixels) and OpenCV radial-tangential distortion, as in IJRR's calib.txt."""

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def as_list(self) -> list[float]:
        return [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2, self.k3]


@dataclass
class Sequence:
    name: str
    events: Events
    trajectory: Trajectory | None  # None when the recording has no ground truth
    calib: Calibration | None
    sensor: tuple[int, int] = (240, 180)  # (width, height) in pixels
    # Identifies the files the sequence came from; derived data (window labels)
    # is cached in cache_dir under this key. None: nothing is cached.
    cache_key: str | None = None
    cache_dir: Path | None = None
