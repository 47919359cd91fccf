"""Camera trajectories, as smooth functions of time (exact ground truth at any t).

The camera looks along the world's +z at the textured plane z = depth. Each
degree of freedom is a sum of sinusoids A_h sin(2 pi f_h tau(t) + phase_h), with
amplitudes, frequencies and phases drawn from the motion seed, on a warped clock tau.

- "rotation": the camera turns about all three axes (tens of degrees) in place;
- "translation": it moves (tens of centimetres) without turning;
- "6dof": both, with 80% of the amplitudes;
  these three are the IJRR kinds: one sinusoid per axis, on a clock whose rate rises
  from 1 to `speedup` over the sequence (slow at first and fast at the end, like the recordings);
- "survey": a person mapping a room: the 6dof amplitudes split over three sinusoids per
  axis (slow sweeps with faster turns on top), on a clock whose rate wanders (between
  about 0.5x and 1.5x over the paths of a scene), so a path passes the same places
  several times at varied speed and orientation, and paths of other seeds cross it
  everywhere in the same volume;
- "static": it does not move (for tests: no motion, no events).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

MOTIONS = ("rotation", "translation", "6dof", "survey", "static")
ROTATION_AMPLITUDE = np.radians([14.0, 12.0, 30.0])  # tilt (about x), pan (about y), roll (about z)
TRANSLATION_AMPLITUDE = np.array([0.25, 0.18, 0.15])  # metres: sideways, up-down, towards the plane
SURVEY_SHARES = np.array([0.55, 0.3, 0.15])  # of the amplitude, per sinusoid (slow to fast)
SURVEY_BANDS = ((0.05, 0.12), (0.12, 0.25), (0.25, 0.5))  # Hz, per sinusoid
SURVEY_RATE = (0.3, 0.2)  # the clock's rate is 1 + these amplitudes of two slow cosines


@dataclass(frozen=True)
class Motion:
    kind: str
    duration_s: float
    rotation_amplitude: npt.NDArray[np.float64]  # [H, 3] rad, per sinusoid
    translation_amplitude: npt.NDArray[np.float64]  # [H, 3] m
    frequency: npt.NDArray[np.float64]  # [H, 6] Hz on the clock tau (rotation xyz, translation xyz)
    phase: npt.NDArray[np.float64]  # [H, 6] rad
    speedup: float = 1.0  # rate of the clock at the end (IJRR kinds)
    # the wandering rate (survey): 1 + sum_j a_j cos(2 pi f_j t + phase_j)
    rate_amplitude: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # [J]
    rate_frequency: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # [J] Hz
    rate_phase: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # [J] rad

    def clock(self, t: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """tau(t): rate 1 at t = 0 rising to `speedup` at t = T, times the wandering rate's integral."""
        t = np.asarray(t, dtype=np.float64)
        tau = t + (self.speedup - 1) * t * t / (2 * self.duration_s)
        for a, f, p in zip(self.rate_amplitude, self.rate_frequency, self.rate_phase, strict=True):
            w = 2 * np.pi * f
            tau = tau + a * (np.sin(w * t + p) - np.sin(p)) / w
        return tau

    def pose(self, t: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Camera-to-world rotation matrices [T, 3, 3] and camera centres [T, 3] at times t (s)."""
        from scipy.spatial.transform import Rotation

        tau = self.clock(np.atleast_1d(t))
        angle = 2 * np.pi * self.frequency[None] * tau[:, None, None] + self.phase[None]  # [T, H, 6]
        amplitude = np.concatenate([self.rotation_amplitude, self.translation_amplitude], axis=1)  # [H, 6]
        wave = (np.sin(angle) * amplitude[None]).sum(axis=1)  # [T, 6]
        return Rotation.from_rotvec(wave[:, :3]).as_matrix(), wave[:, 3:]

    def quaternion(self, t: npt.ArrayLike) -> npt.NDArray[np.float64]:
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.pose(t)[0]).as_quat()


def make_motion(kind: str, duration_s: float, seed: int, speedup: float = 3.0) -> Motion:
    """The motion of a kind, drawn from seed (speedup applies to the IJRR kinds)."""
    if kind not in MOTIONS:
        raise ValueError(f"motion: must be one of {MOTIONS}, got {kind!r}")
    if duration_s <= 0:
        raise ValueError(f"duration: must be positive, got {duration_s}")
    rng = np.random.default_rng([seed, 7])
    if kind == "survey":
        return _survey(duration_s, rng)
    rot = {"rotation": 1.0, "translation": 0.0, "6dof": 0.8, "static": 0.0}[kind]
    trans = {"rotation": 0.0, "translation": 1.0, "6dof": 0.8, "static": 0.0}[kind]
    return Motion(
        kind=kind,
        duration_s=duration_s,
        rotation_amplitude=(rot * ROTATION_AMPLITUDE * rng.uniform(0.8, 1.0, 3))[None],
        translation_amplitude=(trans * TRANSLATION_AMPLITUDE * rng.uniform(0.8, 1.0, 3))[None],
        frequency=rng.uniform(0.12, 0.3, 6)[None],
        phase=rng.uniform(0, 2 * np.pi, 6)[None],
        speedup=speedup,
    )


def _survey(duration_s: float, rng: np.random.Generator) -> Motion:
    share = SURVEY_SHARES[:, None] * rng.uniform(0.8, 1.0, (len(SURVEY_SHARES), 6))  # [H, 6]
    return Motion(
        kind="survey",
        duration_s=duration_s,
        rotation_amplitude=0.8 * ROTATION_AMPLITUDE * share[:, :3],
        translation_amplitude=0.8 * TRANSLATION_AMPLITUDE * share[:, 3:],
        frequency=np.stack([rng.uniform(lo, hi, 6) for lo, hi in SURVEY_BANDS]),
        phase=rng.uniform(0, 2 * np.pi, (len(SURVEY_BANDS), 6)),
        rate_amplitude=np.array(SURVEY_RATE),
        rate_frequency=rng.uniform(0.03, 0.08, len(SURVEY_RATE)),
        rate_phase=rng.uniform(0, 2 * np.pi, len(SURVEY_RATE)),
    )
