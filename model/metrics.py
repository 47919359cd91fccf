"""The benchmark's error measures (docs/DESIGN.md, error measures), on plain numpy arrays.

Per test window: translation error = Euclidean distance in metres; rotation
error = geodesic angle between the two unit quaternions,
2 * acos(clamp(|<q1, q2>|, 0, 1)), in degrees. The network predicts Euler
angles (scipy's extrinsic 'xyz'), converted to a quaternion first. The
authors' later code measured rotation as the L2 norm of the Euler-angle
difference in degrees; it is reported beside ours, labelled, and is not a
rotation distance (it depends on the convention and on the unwrapping).
A benchmark reports the median per sequence and the mean of those medians.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

EULER_CONVENTION = "xyz"  # the regression target's convention (docs/DESIGN.md, the network)

Array = npt.NDArray[np.float64]


def euler_to_quaternion(euler: npt.ArrayLike) -> Array:
    """[..., 3] Euler angles (rad, scipy 'xyz') -> [..., 4] unit quaternions (x, y, z, w)."""
    e = np.asarray(euler, dtype=np.float64)
    return Rotation.from_euler(EULER_CONVENTION, e.reshape(-1, 3)).as_quat().reshape(*e.shape[:-1], 4)


def translation_errors(pred: npt.ArrayLike, true: npt.ArrayLike) -> Array:
    """[W, 3], [W, 3] positions (m) -> [W] Euclidean distances (m)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(true, np.float64), axis=-1)


def rotation_errors_deg(q_pred: npt.ArrayLike, q_true: npt.ArrayLike) -> Array:
    """[W, 4], [W, 4] quaternions (any norm, either sign) -> [W] geodesic angles in degrees."""
    a = np.asarray(q_pred, np.float64)
    b = np.asarray(q_true, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)  # |.|: q and -q are the same rotation
    return np.degrees(2.0 * np.arccos(dot))


def euler_l2_errors_deg(e_pred: npt.ArrayLike, e_true: npt.ArrayLike) -> Array:
    """The authors' code's measure: ||e_pred - e_true||_2 of the Euler angles, in degrees."""
    return np.degrees(
        np.linalg.norm(np.asarray(e_pred, np.float64) - np.asarray(e_true, np.float64), axis=-1)
    )


@dataclass
class WindowErrors:
    """Per-window errors of one sequence's test windows."""

    translation_m: Array
    rotation_deg: Array
    euler_l2_deg: Array

    @classmethod
    def compute(
        cls,
        pred: npt.ArrayLike,
        true_translation: npt.ArrayLike,
        true_quaternion: npt.ArrayLike,
        true_euler: npt.ArrayLike,
    ) -> WindowErrors:
        """pred [W, 6] (tx, ty, tz m, ex, ey, ez rad) against the labels of the same windows."""
        p = np.asarray(pred, np.float64)
        return cls(
            translation_m=translation_errors(p[:, :3], true_translation),
            rotation_deg=rotation_errors_deg(euler_to_quaternion(p[:, 3:]), true_quaternion),
            euler_l2_deg=euler_l2_errors_deg(p[:, 3:], true_euler),
        )

    def summary(self) -> dict[str, float]:
        return {
            "windows": len(self.translation_m),
            "median_translation_m": float(np.median(self.translation_m)),
            "median_rotation_deg": float(np.median(self.rotation_deg)),
            "median_euler_l2_deg": float(np.median(self.euler_l2_deg)),
            "mean_translation_m": float(np.mean(self.translation_m)),
            "mean_rotation_deg": float(np.mean(self.rotation_deg)),
        }


MEDIANS = ("median_translation_m", "median_rotation_deg", "median_euler_l2_deg")


def mean_of_medians(per_sequence: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """The benchmark's average row: the mean over sequences of each per-sequence median."""
    if not per_sequence:
        raise ValueError("per_sequence: needs at least one sequence")
    return {key: float(np.mean([s[key] for s in per_sequence.values()])) for key in MEDIANS}
