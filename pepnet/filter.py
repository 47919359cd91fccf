"""The one definition of the pose filter for streams: a one-euro filter on the pose.

Every pose the model returns is an independent estimate from one window, so
consecutive poses jitter far more than the camera moves. The one-euro filter
(Casiez, Roussel and Vogel, CHI 2012, with the speed from the raw values as
in the authors' code) is a low-pass filter whose cutoff rises
with the speed: still, it averages the noise away; moving, it follows with
little lag. This module is the reference (numpy only, so the server can use it
without torch); the SDKs reproduce it and are held to it by shared test vectors
(clients/vectors/filter.json).

Rules:
- time is the pose's own timestamp (the window's last event, microseconds),
  not the time the pose arrived, so the result does not depend on the network;
- per update, dt = (t - t_prev) seconds, and a low-pass step with cutoff f Hz
  weighs the new value by alpha = r / (r + 1), r = 2 pi f dt;
- translation: one filter per axis; the speed is the change from the previous
  pose, (x - x_prev) / dt, low-passed at d_cutoff; the cutoff is min_cutoff +
  beta * |speed|, and x_f <- x_f + alpha (x - x_f);
- rotation, on the manifold (q taken in the hemisphere of the filtered
  rotation, so q and -q are the same input): the angular rate is the rotation
  vector log(q_prev^-1 q) / dt (radians per second), low-passed at d_cutoff as
  a vector; the cutoff is min_cutoff + beta * |rate|, and
  q_f <- q_f exp(alpha log(q_f^-1 q));
- the first pose, a pose whose time goes backwards (a new stream) and a pose
  more than reset_gap_us after the previous one start over: the output is the
  pose itself; a pose at the same time as the previous one leaves the filter
  as it is (alpha -> 0 as dt -> 0) and gets the current estimate;
- the output quaternion is unit norm, in the hemisphere of the input one.

Quaternions are Hamilton, scalar last (x, y, z, w), as on the wire.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

# The defaults, in one place: the SDKs' defaults are these numbers (the vectors check them).
# Chosen on the scene benchmark's held-out paths of the poster scene (PEPNet-tiny's poses, about 25
# and 110 windows/s on the two scenes): they keep the jitter within 3x the true motion on both
# scenes and lower the median errors a little; the price is lag (about 80 ms on a slow pass).
MIN_CUTOFF_HZ = 2.0  # the cutoff when still: lower is smoother and lags more
BETA = 0.3  # cutoff added per unit of speed (Hz per m/s for translation, per rad/s for rotation)
D_CUTOFF_HZ = 4.0  # the cutoff of the speed estimate itself
RESET_GAP_US = 1_000_000  # a pose this long after the previous one starts the filter over

Vector = npt.NDArray[np.float64]


def _alpha(cutoff_hz: float | Vector, dt_s: float) -> float | Vector:
    r = 2.0 * math.pi * cutoff_hz * dt_s
    return r / (r + 1.0)


def _mul(a: Vector, b: Vector) -> Vector:
    """Hamilton product a b of (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _between(a: Vector, b: Vector) -> Vector:
    """a^-1 b, in the hemisphere w >= 0 (the shorter way round)."""
    d = _mul(a * [-1.0, -1.0, -1.0, 1.0], b)
    return d if d[3] >= 0.0 else -d


def _log(q: Vector) -> Vector:
    """Rotation vector (axis * angle, radians) of a unit quaternion with w >= 0."""
    v = q[:3]
    n = math.sqrt(float(v @ v))
    if n == 0.0:
        return np.zeros(3)
    return v * (2.0 * math.atan2(n, float(q[3])) / n)


def _exp(r: Vector) -> Vector:
    """Unit quaternion of a rotation vector (radians)."""
    angle = math.sqrt(float(r @ r))
    if angle == 0.0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([r * (math.sin(angle / 2.0) / angle), [math.cos(angle / 2.0)]])


def _unit(q: npt.ArrayLike) -> Vector:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion: must hold 4 numbers (x, y, z, w), got shape {q.shape}")
    norm = math.sqrt(float(q @ q))
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"quaternion: must be finite with a nonzero norm, got {q.tolist()}")
    return q / norm


def _vector3(x: npt.ArrayLike) -> Vector:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3,):
        raise ValueError(f"translation: must hold 3 numbers, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"translation: must be finite, got {x.tolist()}")
    return x


class PoseFilter:
    """A one-euro filter over one stream of poses; update() them in stream order."""

    def __init__(
        self,
        min_cutoff: float = MIN_CUTOFF_HZ,
        beta: float = BETA,
        d_cutoff: float = D_CUTOFF_HZ,
        reset_gap_us: int = RESET_GAP_US,
    ) -> None:
        positive = {"min_cutoff": min_cutoff, "d_cutoff": d_cutoff, "reset_gap_us": reset_gap_us}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"{name}: must be > 0, got {value}")
        if not beta >= 0:
            raise ValueError(f"beta: must be >= 0, got {beta}")
        self.min_cutoff = float(min_cutoff)
        self.beta = float(beta)
        self.d_cutoff = float(d_cutoff)
        self.reset_gap_us = int(reset_gap_us)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next pose starts the filter over."""
        self._t_us: int | None = None
        self._x = self._x_raw = self._dx = np.zeros(3)
        self._q = self._q_raw = np.array([0.0, 0.0, 0.0, 1.0])
        self._w = np.zeros(3)

    def update(
        self, t_us: int, translation: npt.ArrayLike, quaternion: npt.ArrayLike
    ) -> tuple[Vector, Vector]:
        """The filtered (translation [3], quaternion [4] x, y, z, w) after the pose at t_us."""
        t_us = int(t_us)
        x = _vector3(translation)
        q = _unit(quaternion)
        if self._t_us is None or t_us < self._t_us or t_us - self._t_us > self.reset_gap_us:
            self._t_us, self._x, self._x_raw, self._dx = t_us, x, x, np.zeros(3)
            self._q, self._q_raw, self._w = q, q, np.zeros(3)
            return x.copy(), q.copy()
        if t_us > self._t_us:
            dt = (t_us - self._t_us) * 1e-6
            a_d = _alpha(self.d_cutoff, dt)
            # Translation, per axis.
            self._dx = self._dx + a_d * ((x - self._x_raw) / dt - self._dx)
            self._x = self._x + _alpha(self.min_cutoff + self.beta * np.abs(self._dx), dt) * (x - self._x)
            # Rotation: increments in the tangent space, each the shorter way round.
            self._w = self._w + a_d * (_log(_between(self._q_raw, q)) / dt - self._w)
            rate = math.sqrt(float(self._w @ self._w))
            a = _alpha(self.min_cutoff + self.beta * rate, dt)
            q_f = _mul(self._q, _exp(a * _log(_between(self._q, q))))
            self._q = q_f / math.sqrt(float(q_f @ q_f))
            self._t_us, self._x_raw, self._q_raw = t_us, x, q
        out_q = self._q if float(self._q @ q) >= 0.0 else -self._q
        return self._x.copy(), out_q.copy()


def euler_xyz(q: npt.ArrayLike) -> Vector:
    """Extrinsic 'xyz' Euler angles (radians, scipy's as_euler('xyz')) of a unit quaternion: a
    filtered pose's `euler`, the convention of the model's own (which may be unwrapped past pi)."""
    x, y, z, w = _unit(q)
    return np.array(
        [
            math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
            math.asin(min(1.0, max(-1.0, 2.0 * (w * y - x * z)))),
            math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
        ]
    )


def smooth(
    t_us: npt.ArrayLike, translation: npt.ArrayLike, quaternion: npt.ArrayLike, **params: float
) -> tuple[Vector, Vector]:
    """One PoseFilter(**params) run over a sequence: t [T] us, translation [T, 3], quaternion [T, 4]."""
    t = np.asarray(t_us)
    xs = np.asarray(translation, dtype=np.float64)
    qs = np.asarray(quaternion, dtype=np.float64)
    if t.ndim != 1 or (len(t) and not np.issubdtype(t.dtype, np.integer)):
        raise ValueError(f"t_us: must be 1-D integer microseconds, got {t.dtype} of shape {t.shape}")
    if xs.shape != (len(t), 3):
        raise ValueError(f"translation: must be [{len(t)}, 3], got {xs.shape}")
    if qs.shape != (len(t), 4):
        raise ValueError(f"quaternion: must be [{len(t)}, 4], got {qs.shape}")
    f = PoseFilter(**params)  # type: ignore[arg-type]
    out_x = np.empty_like(xs)
    out_q = np.empty_like(qs)
    for i in range(len(t)):
        try:
            out_x[i], out_q[i] = f.update(int(t[i]), xs[i], qs[i])
        except ValueError as e:
            raise ValueError(f"{e} at index {i}") from None
    return out_x, out_q
