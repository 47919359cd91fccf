"""PoseFilter: the one-euro filter over a stream of poses (docs/CLIENTS.md, "Smoothing").

The same rule as the reference, pepnet/filter.py, held to it by the shared
vectors (clients/vectors/filter.json): time is the pose's own timestamp,
translation is filtered per axis, rotation on the manifold (increments as
rotation vectors, q and -q the same input). Plain floats, not numpy: on
3- and 4-vectors numpy's per-call cost is most of the work.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from pepnet_client.pose import Pose

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # Hamilton, scalar last (x, y, z, w)


def _alpha(cutoff_hz: float, dt_s: float) -> float:
    r = 2.0 * math.pi * cutoff_hz * dt_s
    return r / (r + 1.0)


def _mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a b."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def _between(a: Quat, b: Quat) -> Quat:
    """a^-1 b, in the hemisphere w >= 0 (the shorter way round)."""
    d = _mul((-a[0], -a[1], -a[2], a[3]), b)
    return d if d[3] >= 0.0 else (-d[0], -d[1], -d[2], -d[3])


def _log(q: Quat) -> Vec3:
    """Rotation vector (axis * angle, radians) of a unit quaternion with w >= 0."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    if n == 0.0:
        return (0.0, 0.0, 0.0)
    s = 2.0 * math.atan2(n, q[3]) / n
    return (q[0] * s, q[1] * s, q[2] * s)


def _exp(r: Vec3) -> Quat:
    angle = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if angle == 0.0:
        return (0.0, 0.0, 0.0, 1.0)
    s = math.sin(angle / 2.0) / angle
    return (r[0] * s, r[1] * s, r[2] * s, math.cos(angle / 2.0))


def _toward(prev: Vec3, target: Sequence[float], a: Sequence[float]) -> Vec3:
    """One low-pass step per axis: prev + a (target - prev)."""
    return (
        prev[0] + a[0] * (target[0] - prev[0]),
        prev[1] + a[1] * (target[1] - prev[1]),
        prev[2] + a[2] * (target[2] - prev[2]),
    )


def _vector3(x: Sequence[float]) -> Vec3:
    if len(x) != 3:
        raise ValueError(f"translation: must hold 3 numbers, got {len(x)}")
    v = (float(x[0]), float(x[1]), float(x[2]))
    if not all(map(math.isfinite, v)):
        raise ValueError(f"translation: must be finite, got {list(v)}")
    return v


def _unit(q: Sequence[float]) -> Quat:
    if len(q) != 4:
        raise ValueError(f"quaternion: must hold 4 numbers (x, y, z, w), got {len(q)}")
    x, y, z, w = map(float, q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"quaternion: must be finite with a nonzero norm, got {[x, y, z, w]}")
    return (x / norm, y / norm, z / norm, w / norm)


def euler_xyz(q: Sequence[float]) -> Vec3:
    """scipy's extrinsic 'xyz' Euler angles (radians) of a unit quaternion: the convention of Pose.euler."""
    x, y, z, w = q
    return (
        math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        math.asin(min(1.0, max(-1.0, 2.0 * (w * y - x * z)))),
        math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


class PoseFilter:
    """A one-euro filter over one stream of poses; update() or apply() them in stream order.

    `min_cutoff` (Hz): the cutoff when still, lower is smoother and lags more; `beta`: cutoff added
    per unit of speed (Hz per m/s for translation, per rad/s for rotation); `d_cutoff` (Hz): the
    cutoff of the speed estimate; `reset_gap_us`: a pose this long after the previous one starts over.
    """

    def __init__(
        self,
        min_cutoff: float = 2.0,
        beta: float = 0.3,
        d_cutoff: float = 4.0,
        reset_gap_us: int = 1_000_000,
    ) -> None:
        positive = {"min_cutoff": min_cutoff, "d_cutoff": d_cutoff, "reset_gap_us": reset_gap_us}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"{name}: must be > 0, got {value}")
        if not beta >= 0:
            raise ValueError(f"beta: must be >= 0, got {beta}")
        self.min_cutoff, self.beta, self.d_cutoff = float(min_cutoff), float(beta), float(d_cutoff)
        self.reset_gap_us = int(reset_gap_us)
        self._t_us: int | None = None
        self._x = self._x_raw = self._dx = self._w = (0.0, 0.0, 0.0)
        self._q = self._q_raw = (0.0, 0.0, 0.0, 1.0)

    def reset(self) -> None:
        """Forget the stream: the next pose starts the filter over."""
        self._t_us = None

    def update(
        self, t_us: int, translation: Sequence[float], quaternion: Sequence[float]
    ) -> tuple[Vec3, Quat]:
        """The filtered translation and quaternion (x, y, z, w) after the pose at t_us (microseconds)."""
        t_us = int(t_us)
        x = _vector3(translation)
        q = _unit(quaternion)
        if self._t_us is None or t_us < self._t_us or t_us - self._t_us > self.reset_gap_us:
            self._t_us, self._x, self._x_raw, self._dx = t_us, x, x, (0.0, 0.0, 0.0)
            self._q, self._q_raw, self._w = q, q, (0.0, 0.0, 0.0)
            return x, q
        if t_us > self._t_us:
            dt = (t_us - self._t_us) * 1e-6
            a_d = _alpha(self.d_cutoff, dt)
            dx = _toward(self._dx, [(v - r) / dt for v, r in zip(x, self._x_raw, strict=True)], [a_d] * 3)
            self._x = _toward(self._x, x, [_alpha(self.min_cutoff + self.beta * abs(d), dt) for d in dx])
            self._dx = dx
            step = _log(_between(self._q_raw, q))
            w = _toward(self._w, [v / dt for v in step], [a_d] * 3)
            a = _alpha(self.min_cutoff + self.beta * math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]), dt)
            toward = _log(_between(self._q, q))
            f = _mul(self._q, _exp((a * toward[0], a * toward[1], a * toward[2])))
            n = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2] + f[3] * f[3])
            self._q = (f[0] / n, f[1] / n, f[2] / n, f[3] / n)
            self._w = w
            self._t_us, self._x_raw, self._q_raw = t_us, x, q
        f = self._q
        same = f[0] * q[0] + f[1] * q[1] + f[2] * q[2] + f[3] * q[3] >= 0.0
        return self._x, f if same else (-f[0], -f[1], -f[2], -f[3])

    def apply(self, pose: Pose) -> Pose:
        """The pose with its translation and quaternion filtered and its Euler angles those of the result."""
        translation, quaternion = self.update(pose.timestamp_us, pose.translation, pose.quaternion)
        return dataclasses.replace(
            pose, translation=translation, quaternion=quaternion, euler=euler_xyz(quaternion)
        )
