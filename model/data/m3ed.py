"""M3ED (Chaney et al. 2023): events from `<seq>_data.h5`, poses from `<seq>_pose_gt.h5`.

- `/prophesee/left/{x, y, t, p}`: uint16, uint16, int64 us, 0/1; 1280 x 720;
- `/prophesee/left/ms_map_idx`: index of the first event of each millisecond, which
  lets a time slice be read without reading the whole (often 10^9-event) file;
- `/prophesee/left/calib/{intrinsics, resolution}` when present;
- poses: `Cn_T_C0` [M, 4, 4] (maps points from the first camera frame C0 into the
  camera frame at time n) and `ts` [M] us. Our trajectories are camera-to-world
  with the world = C0, so the pose is the inverse: C0_T_Cn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pepnet.model.data import cache
from pepnet.model.data.types import Calibration, DataFileError, Events, Sequence, Trajectory

SENSOR = (1280, 720)
CAMERA = "/prophesee/left"


def load_m3ed(
    data_h5: str | Path,
    pose_h5: str | Path | None = None,
    *,
    start_s: float = 0.0,
    duration_s: float | None = None,
    downsample: int = 1,
) -> Sequence:
    """An M3ED sequence (or the slice [start_s, start_s + duration_s) of it, via ms_map_idx).

    downsample > 1 divides x, y and the sensor size by that factor (the paper
    down-sampled M3ED's resolution).
    """
    import h5py

    data_h5 = Path(data_h5)
    with h5py.File(data_h5, "r") as f:
        for name in ("x", "y", "t", "p", "ms_map_idx"):
            if f"{CAMERA}/{name}" not in f:
                raise DataFileError(data_h5, None, f"missing dataset {CAMERA}/{name}")
        cam = f[CAMERA]
        ms_map = cam["ms_map_idx"]
        first_ms = round(start_s * 1000)
        last_ms = len(ms_map) if duration_s is None else first_ms + round(duration_s * 1000)
        if not 0 <= first_ms < len(ms_map):
            raise DataFileError(data_h5, None, f"start_s={start_s} is outside the recording")
        i0 = int(ms_map[first_ms])
        i1 = int(ms_map[last_ms]) if last_ms < len(ms_map) else len(cam["t"])
        events = Events(cam["t"][i0:i1], cam["x"][i0:i1], cam["y"][i0:i1], cam["p"][i0:i1])
        resolution = cam["calib/resolution"][:2] if "calib/resolution" in cam else SENSOR
        sensor = (int(resolution[0]), int(resolution[1]))
        calib = (
            Calibration(*(float(v) for v in cam["calib/intrinsics"][:4]))
            if "calib/intrinsics" in cam
            else None
        )
    if len(events) == 0:
        raise DataFileError(data_h5, None, "empty: no events in the requested slice")
    if np.any(np.diff(events.t) < 0):
        raise DataFileError(data_h5, None, f"decreasing timestamps in {CAMERA}/t")
    if np.any(events.x >= sensor[0]) or np.any(events.y >= sensor[1]):
        raise DataFileError(data_h5, None, f"x or y outside the {sensor[0]} x {sensor[1]} sensor")
    if np.any(events.p > 1):
        raise DataFileError(data_h5, None, f"polarity must be 0 or 1 in {CAMERA}/p")
    if downsample > 1:
        events.x //= downsample
        events.y //= downsample
        sensor = (sensor[0] // downsample, sensor[1] // downsample)
        if calib is not None:
            d = float(downsample)
            calib = Calibration(calib.fx / d, calib.fy / d, calib.cx / d, calib.cy / d)
    trajectory = read_m3ed_poses(pose_h5) if pose_h5 is not None else None
    sources = [data_h5] + ([Path(pose_h5)] if pose_h5 is not None else [])
    return Sequence(
        name=data_h5.name.removesuffix(".h5").removesuffix("_data"),
        events=events,
        trajectory=trajectory,
        calib=calib,
        sensor=sensor,
        cache_key=cache.combine(*(cache.fingerprint(p) for p in sources), start_s, duration_s, downsample),
        cache_dir=data_h5.parent,
    )


def read_m3ed_poses(pose_h5: str | Path) -> Trajectory:
    """`Cn_T_C0` and `ts` -> the camera-to-world trajectory C0_T_Cn."""
    import h5py
    from scipy.spatial.transform import Rotation

    pose_h5 = Path(pose_h5)
    with h5py.File(pose_h5, "r") as f:
        for name in ("Cn_T_C0", "ts"):
            if name not in f:
                raise DataFileError(pose_h5, None, f"missing dataset {name}")
        cn_t_c0 = np.asarray(f["Cn_T_C0"], dtype=np.float64)
        ts = np.asarray(f["ts"]).astype(np.int64)
    if cn_t_c0.ndim != 3 or cn_t_c0.shape[1:] != (4, 4) or len(cn_t_c0) != len(ts):
        raise DataFileError(pose_h5, None, f"Cn_T_C0 must be [M, 4, 4] with M = len(ts), got {cn_t_c0.shape}")
    if len(ts) == 0 or np.any(np.diff(ts) <= 0):
        raise DataFileError(pose_h5, None, "ts must be non-empty and strictly increasing")
    c0_t_cn = np.linalg.inv(cn_t_c0)
    quaternion = Rotation.from_matrix(c0_t_cn[:, :3, :3]).as_quat()
    return Trajectory(ts, c0_t_cn[:, :3, 3].astype(np.float64), np.asarray(quaternion, np.float64))
