"""LocalPoseModel (clients/python, onnxruntime on the device): the server's poses at B = 1 within 1e-6,
the same Pose type, and the server's window rules with the field named."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from client_support import CLIENTS  # puts the SDK on sys.path
from pepnet_client import Pose, PoseClient, Window
from pepnet_client.local import LocalPoseModel
from server_support import ServerThread, real_windows, tiny_model


def rows(poses: list[Pose]) -> np.ndarray:
    return np.array([[*p.translation, *p.quaternion, *p.euler] for p in poses])


def test_local_poses_equal_the_servers_batch_of_one():
    windows = [Window.of(w["t"], w["x"], w["y"], w["p"], seq=10 + i) for i, w in enumerate(real_windows())]
    local = LocalPoseModel(tiny_model())
    assert (local.num_points, local.sensor_width, local.sensor_height) == (1024, 240, 180)
    mine = local.predict(windows)
    server = ServerThread(max_batch=1)
    try:
        with PoseClient(grpc_target=server.target) as client:
            theirs = [client.predict(w)[0] for w in windows]
    finally:
        server.stop()
    assert all(p.batch_size == 1 for p in theirs)
    assert [(p.seq, p.timestamp_us) for p in mine] == [(p.seq, p.timestamp_us) for p in theirs]
    np.testing.assert_allclose(rows(mine), rows(theirs), rtol=0, atol=1e-6)
    assert [p.seq for p in local.stream(iter(windows[:2]))] == [10, 11]


def test_local_model_refuses_what_the_server_refuses():
    local = LocalPoseModel(tiny_model())
    w = Window.of(**{k: v for k, v in real_windows()[0].items()})
    with pytest.raises(ValueError, match=r"^x: must be in \[0, 240\) \(sensor width\), got 300 at index 0$"):
        local.predict(Window.of(w.t, np.full(len(w), 300), w.y))
    with pytest.raises(ValueError, match=r"^t: a window needs at least 1024 events, got 10$"):
        local.predict(Window.of(w.t[:10], w.x[:10], w.y[:10]))
    t = w.t.copy()
    t[5] = t[4] - 1
    with pytest.raises(ValueError, match=r"^t: timestamps must not decrease \(time order\), t\[5\]"):
        local.predict(Window.of(t, w.x, w.y))
    with pytest.raises(ValueError, match="path: no such model file"):
        LocalPoseModel("/nonexistent.onnx")


def test_local_pose_model_is_exported_without_importing_onnxruntime():
    code = (
        "import sys; from pepnet_client import LocalPoseModel; "
        "print(LocalPoseModel.__module__, 'onnxruntime' in sys.modules)"
    )
    env = {**os.environ, "PYTHONPATH": str(CLIENTS / "python" / "src")}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert run.stdout.split() == ["pepnet_client.local", "False"]
