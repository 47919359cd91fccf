"""The Python SDK's PoseFilter against the shared vectors (clients/vectors/filter.json, made from
pepnet/filter.py), and a stream smoothed two ways against a real server: the SDK's opt-in filter
and the server's (metadata `pepnet-filter: one-euro`) both give the reference's poses."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from client_support import CLIENTS
from pepnet_client import Pose, PoseClient, PoseError, PoseFilter, StreamSession, Window
from pepnet_client.filter import euler_xyz
from server_support import ServerThread, real_windows

from pepnet.filter import smooth

VECTORS = json.loads((CLIENTS / "vectors" / "filter.json").read_text())


@pytest.mark.parametrize("case", VECTORS["cases"], ids=[c["name"] for c in VECTORS["cases"]])
def test_filter_matches_the_vectors(case):
    f = PoseFilter(**case["params"])
    for i, (t, x, q) in enumerate(zip(case["t_us"], case["translation"], case["quaternion"], strict=True)):
        out_x, out_q = f.update(t, x, q)
        np.testing.assert_allclose(out_x, case["out_translation"][i], rtol=0, atol=1e-12, err_msg=f"pose {i}")
        np.testing.assert_allclose(out_q, case["out_quaternion"][i], rtol=0, atol=1e-12, err_msg=f"pose {i}")
        np.testing.assert_allclose(euler_xyz(out_q), case["out_euler"][i], rtol=0, atol=1e-12)


@pytest.mark.parametrize("case", VECTORS["refusals"], ids=[c["name"] for c in VECTORS["refusals"]])
def test_filter_refuses_what_the_vectors_refuse(case):
    with pytest.raises(ValueError, match=f"^{re.escape(case['error'])}, got "):
        PoseFilter().update(0, case["translation"], case["quaternion"])


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: PoseFilter(min_cutoff=0), "min_cutoff: must be > 0, got 0"),
        (lambda: PoseFilter(d_cutoff=-1.0), "d_cutoff: must be > 0, got -1.0"),
        (lambda: PoseFilter(beta=float("nan")), "beta: must be >= 0, got nan"),
        (lambda: PoseFilter().update(0, [0, 0, float("inf")], [0, 0, 0, 1]), "translation: must be finite"),
        (lambda: PoseFilter().update(0, [0, 0, 0], [0, float("nan"), 0, 1]), "quaternion: must be finite"),
    ],
)
def test_filter_refuses_bad_parameters_and_values(call, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        call()


def test_apply_smooths_translation_and_rotation_and_keeps_the_rest():
    f = PoseFilter()
    first = Pose(7, 1000, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 11, 12, 3)
    assert f.apply(first) == first
    half = np.sin(0.1), np.cos(0.1)  # 0.2 rad about z
    second = Pose(8, 2500, (0.1, 0.0, 0.0), (0.0, 0.0, half[0], half[1]), (9.0, 9.0, 9.0), 21, 22, 4)
    out = f.apply(second)
    assert (out.seq, out.timestamp_us, out.compute_us, out.queue_us, out.batch_size) == (8, 2500, 21, 22, 4)
    assert 0 < out.translation[0] < 0.1 and 0 < out.euler[2] < 0.2  # part of the way there
    assert out.euler[:2] == (0.0, 0.0) and out.euler == euler_xyz(out.quaternion)


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_batch=1)  # batches of one: every stream gets the same poses to the bit
    yield s
    s.stop()


def _rows(answers: list) -> np.ndarray:
    assert all(isinstance(a, Pose) for a in answers), answers
    return np.array([[*a.translation, *a.quaternion, *a.euler] for a in answers])


def test_the_sdk_and_the_server_smooth_a_stream_as_the_reference_does(server):
    windows = [Window.of(w["t"], w["x"], w["y"], w["p"], seq=i) for i, w in enumerate(real_windows())]
    with PoseClient(grpc_target=server.target) as client:
        raw = _rows(list(client.stream(iter(windows))))
        mine = _rows(list(client.stream(iter(windows), filter=PoseFilter())))
    served = StreamSession(iter(windows), [server.target], metadata=[("pepnet-filter", "one-euro")])
    theirs = _rows(list(served))
    t = np.array([w.timestamp_us for w in windows])
    x, q = smooth(t, raw[:, :3], raw[:, 3:7])
    want = np.concatenate([x, q, [euler_xyz(r) for r in q]], axis=1)
    assert len(windows) > 10 and np.abs(want - raw).max() > 1e-3  # the filter moved the poses
    np.testing.assert_allclose(mine, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(theirs, want, rtol=0, atol=1e-12)
    none = _rows(list(StreamSession(iter(windows), [server.target], metadata=[("pepnet-filter", "none")])))
    np.testing.assert_array_equal(none, raw)


def test_the_server_refuses_an_unknown_filter_with_the_field_and_rule(server):
    windows = [Window.of(**real_windows()[0])]
    with pytest.raises(PoseError) as e:
        list(StreamSession(iter(windows), [server.target], metadata=[("pepnet-filter", "kalman")]))
    assert (e.value.reason, e.value.field) == ("invalid_argument", "pepnet-filter")
    assert e.value.message == "pepnet-filter: must be 'one-euro' or 'none', got 'kalman'"
