"""Helpers for the server tests: a freshly exported PEPNet-tiny, real IJRR windows, and real servers
on loopback (in a thread of the test process, or as a `pepnet serve` subprocess)."""

from __future__ import annotations

import asyncio
import atexit
import functools
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
from prometheus_client.parser import text_string_to_metric_families
from support import load_ijrr_slice

from pepnet.events import cut_windows, relative_points
from pepnet.launcher import ServeProcess

N = 1024
SLICES = ["shapes_rotation", "poster_translation", "boxes_rotation", "dynamic_translation"]


SCENE = "test_scene"  # the one sequence tiny_model() says it was trained on


@functools.cache
def tiny_model() -> Path:
    """A PEPNet-tiny with fresh weights, exported once per test process by the real exporter."""
    from pepnet.export import export_onnx
    from pepnet.model.checkpoint import Checkpoint, LabelStats
    from pepnet.model.config import get_config
    from pepnet.model.pepnet import build

    folder = Path(tempfile.mkdtemp(prefix="pepnet-server-tests-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    ckpt = Checkpoint(
        config=get_config("pepnet-tiny"),
        state_dict=build("pepnet-tiny").state_dict(),
        label_stats=LabelStats([0.0] * 6, [1.0] * 6),
        data_summary={"sequences": [{"name": SCENE}]},  # scene-specific, as the benchmark's models
    )
    return export_onnx(ckpt, folder / "pepnet-tiny.onnx")


@functools.cache
def real_windows() -> list[dict[str, np.ndarray]]:
    """Windows of N + 1 real events (the shared windowing rule) from the IJRR fixture slices."""
    windows = []
    for name in SLICES:
        ev = load_ijrr_slice(name)
        for start, stop in cut_windows(len(ev["t"]), N):
            windows.append({k: v[start:stop] for k, v in ev.items()})
    return windows


@functools.cache
def _session() -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(tiny_model()), options, providers=["CPUExecutionProvider"])


def direct(windows: list[dict[str, np.ndarray]]) -> np.ndarray:
    """onnxruntime in-process on the same windows, sampled by the shared rule: [W, 10] like pose_array."""
    events = np.stack([relative_points(w["t"], w["x"], w["y"], N) for w in windows])
    outputs = _session().run(["translation", "quaternion", "euler"], {"events": events})
    return np.concatenate(outputs, axis=1)


def window_json(w: dict[str, np.ndarray], **extra: Any) -> dict[str, Any]:
    return {**{k: v.tolist() for k, v in w.items()}, **extra}


def window_message(w: dict[str, np.ndarray], seq: int = 0) -> Any:
    from pepnet.server.wire import encode_window

    return encode_window(w["t"], w["x"], w["y"], w["p"], seq)


def pose_array(pose: Any) -> np.ndarray:
    """translation, quaternion, euler of a Pose message or a pose JSON object, as one [10] array."""
    if isinstance(pose, dict):
        return np.array([*pose["translation"], *pose["quaternion"], *pose["euler"]])
    t, q, e = pose.translation, pose.quaternion, pose.euler
    return np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w, e.x, e.y, e.z])


def settings(**overrides: Any) -> Any:
    from pepnet.server.settings import ServerSettings

    base = {"model": tiny_model(), "http_port": 0, "grpc_port": 0, "intra_op_threads": 1, "access_log": False}
    return ServerSettings(**{**base, **overrides})


class ServerThread:
    """A real PoseServer (both doors) on loopback, run by its own event loop in a thread."""

    def __init__(self, load: bool = True, **overrides: Any):
        from pepnet.server.runner import PoseServer

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="pose-server", daemon=True)
        self.thread.start()
        self.server = PoseServer(settings(**overrides))
        self.call(self.server.start())
        if load:
            self.call(self.server.load())

    def call(self, coro: Any, timeout: float = 120) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    @property
    def engine(self) -> Any:
        return self.server.engine

    @property
    def url(self) -> str:
        scheme = "https" if self.server.settings.tls else "http"
        return f"{scheme}://127.0.0.1:{self.server.http_port}"

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.server.grpc_port}"

    def stop(self) -> None:
        self.call(self.server.drain())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


def metric(text: str, name: str, **labels: str) -> float:
    """The value of one sample in a Prometheus text exposition (0 when absent)."""
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and sample.labels == labels:
                return float(sample.value)
    return 0.0


def serve_process(*args: str, env: dict[str, str] | None = None) -> ServeProcess:
    """`pepnet serve *args` (free ports unless args name some) with one onnxruntime thread."""
    return ServeProcess(*args, env={"PEPNET_INTRA_OP_THREADS": "1", **(env or {})})
