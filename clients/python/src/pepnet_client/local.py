"""LocalPoseModel: the exported model in onnxruntime on the device, with the server's window rules
and the same `Pose` type as PoseClient (`pip install "pepnet-client[local]"`).

Each window is checked as the server checks it, sampled by the shared rule
(`Window.points`), and run at batch size 1 by default, so the poses equal the
server's B = 1 poses (tests/test_client_local.py holds them within 1e-6).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pepnet_client.pose import Pose
from pepnet_client.windower import Window

OUTPUTS = ("translation", "quaternion", "euler")


class LocalPoseModel:
    """An exported pepnet model (.onnx) on this machine.

    `threads`: onnxruntime's intra-op threads (1 is the steadiest on a
    device; 0 lets onnxruntime choose). `providers`: onnxruntime execution
    providers (default CPU). The model file carries N and the sensor size
    (`num_points`, `sensor_width`, `sensor_height`), read from its metadata.
    """

    def __init__(self, path: str | Path, *, threads: int = 1, providers: Sequence[str] | None = None):
        # onnxruntime's telemetry off (a device id on disk, uploads); read when onnxruntime starts
        os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")
        try:
            import onnxruntime as ort
        except ImportError as err:  # pragma: no cover - depends on the install
            raise ImportError('LocalPoseModel needs onnxruntime: pip install "pepnet-client[local]"') from err
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"path: no such model file {self.path}")
        ort.disable_telemetry_events()  # where onnxruntime had started before
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(
            str(self.path), options, providers=list(providers or ["CPUExecutionProvider"])
        )
        props = self.session.get_modelmeta().custom_metadata_map
        meta = {k[len("pepnet.") :]: json.loads(v) for k, v in props.items() if k.startswith("pepnet.")}
        missing = {"num_points", "sensor_width", "sensor_height"} - meta.keys()
        if missing:
            raise ValueError(
                f"path: {self.path} is not an exported pepnet model (no {sorted(missing)} metadata)"
            )
        self.metadata: dict[str, Any] = meta
        self.num_points: int = int(meta["num_points"])
        self.sensor_width: int = int(meta["sensor_width"])
        self.sensor_height: int = int(meta["sensor_height"])
        self.variant: str = str(meta.get("variant", ""))

    def check(self, w: Window) -> None:
        """The server's rules for one window; ValueError naming the field and the rule."""
        m = len(w.t)
        if m < self.num_points:
            raise ValueError(f"t: a window needs at least {self.num_points} events, got {m}")
        if w.t[0] < 0:
            raise ValueError(f"t: timestamps must be >= 0 microseconds, got {w.t[0]} at index 0")
        steps = np.diff(w.t)
        if (steps < 0).any():
            i = int(np.argmax(steps < 0)) + 1
            raise ValueError(
                f"t: timestamps must not decrease (time order), t[{i}] = {w.t[i]} < t[{i - 1}] = {w.t[i - 1]}"
            )
        for name, bound, what in (("x", self.sensor_width, "width"), ("y", self.sensor_height, "height")):
            a = getattr(w, name)
            bad = a >= bound
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"{name}: must be in [0, {bound}) (sensor {what}), got {a[i]} at index {i}")
        if w.p is not None and (w.p > 1).any():
            i = int(np.argmax(w.p > 1))
            raise ValueError(f"p: polarity must be 0 or 1, got {w.p[i]} at index {i}")

    def predict(self, windows: Window | Sequence[Window], *, batch_size: int = 1) -> list[Pose]:
        """One pose per window, in order (`batch_size` > 1 runs several windows per model call:
        faster, equal to B = 1 only within onnxruntime's float rounding)."""
        batch = [windows] if isinstance(windows, Window) else list(windows)
        for w in batch:
            self.check(w)
        poses: list[Pose] = []
        for a in range(0, len(batch), batch_size):
            part = batch[a : a + batch_size]
            events = np.stack([w.points(self.num_points) for w in part])
            start = time.perf_counter()
            t, q, e = self.session.run(list(OUTPUTS), {"events": events})
            compute_us = round((time.perf_counter() - start) * 1e6)
            for i, w in enumerate(part):
                translation = (float(t[i, 0]), float(t[i, 1]), float(t[i, 2]))
                quaternion = (float(q[i, 0]), float(q[i, 1]), float(q[i, 2]), float(q[i, 3]))
                euler = (float(e[i, 0]), float(e[i, 1]), float(e[i, 2]))
                poses.append(
                    Pose(w.seq, w.timestamp_us, translation, quaternion, euler, compute_us, 0, len(part))
                )
        return poses

    def stream(self, windows: Iterable[Window]) -> Iterator[Pose]:
        """One pose per window as they come (the local counterpart of PoseClient.stream)."""
        for w in windows:
            yield self.predict(w)[0]
