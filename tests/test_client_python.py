"""The Python SDK (clients/python): its windower against the shared vectors, its stubs against the
server's, and PoseClient against a real server on loopback (same poses as onnxruntime directly,
the server's errors surfaced with field and rule)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest
from server_support import N, ServerThread, direct
from support import load_ijrr_slice

CLIENTS = Path(__file__).resolve().parent.parent / "clients"
sys.path.insert(0, str(CLIENTS / "python" / "src"))  # the SDK is its own distribution, not part of pepnet

from pepnet_client import Pose, PoseClient, PoseError, Window, Windower  # noqa: E402

CASES = json.loads((CLIENTS / "vectors" / "windows.json").read_text())["cases"]
SAMPLING = json.loads((CLIENTS / "vectors" / "sampling.json").read_text())["cases"]
REFUSALS = json.loads((CLIENTS / "vectors" / "refusals.json").read_text())["cases"]


def push_in_chunks(
    windower: Windower, events: dict[str, list[int]], chunk: int | str | list[int]
) -> list[Window]:
    """Push the stream in chunks of one size ("all": one push), or of the sizes listed (0: empty)."""
    total = len(events["t"])
    if isinstance(chunk, list):
        sizes = chunk
    else:
        size = max(total if chunk == "all" else int(chunk), 1)
        sizes = [min(size, total - a) for a in range(0, total, size)]
    windows, a = [], 0
    for size in sizes:
        part = [np.asarray(events[k][a : a + size], dtype=np.int64) for k in "txy"]
        p = np.asarray(events["p"][a : a + size], dtype=np.int64) if "p" in events else None
        windows += windower.push(*part, p)
        a += size
    return windows


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_windower_matches_the_vectors(case):
    for chunk in case["chunks"] + case["schedules"]:
        windower = Windower(case["n"], first_seq=case["first_seq"])
        windows = push_in_chunks(windower, case["events"], chunk)
        assert len(windows) == len(case["windows"]), f"chunks of {chunk}"
        assert windower.pending == case["tail"]
        for got, want in zip(windows, case["windows"], strict=True):
            a, b = want["start"], want["stop"]
            assert got.seq == want["seq"] and len(got) == b - a
            assert got.t.tolist() == case["events"]["t"][a:b] and got.timestamp_us == want["timestamp_us"]
            encoded = got.encode()
            assert {k: getattr(encoded, k).hex() for k in "txyp"} == want["encoded_hex"]
            assert encoded.SerializeToString().hex() == want["message_hex"]
            points = got.points(case["n"])
            assert points.dtype == np.float32
            assert points.tolist() == want["relative_points"]


@pytest.mark.parametrize("case", SAMPLING, ids=[f"{c['m']}-{c['n']}" for c in SAMPLING])
def test_sampling_matches_the_vectors(case):
    from pepnet_client.windower import sample_indices

    assert sample_indices(case["m"], case["n"]).tolist() == case["indices"]


@pytest.mark.parametrize("case", REFUSALS, ids=[c["name"] for c in REFUSALS])
def test_windower_refuses_what_the_vectors_refuse(case):
    windower = Windower(case["n"])
    *accepted, refused = case["chunks"]
    for chunk in accepted:
        windower.push(chunk["t"], chunk["x"], chunk["y"], chunk.get("p"))
    with pytest.raises(ValueError) as caught:
        windower.push(refused["t"], refused["x"], refused["y"], refused.get("p"))
    assert str(caught.value) == case["error"]


def test_windower_refuses_bad_chunks():
    w = Windower(4)
    with pytest.raises(ValueError, match=r"events: t, x, y \(and p\) need the same length, got t 3, x 2"):
        w.push([1, 2, 3], [0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="t: must hold integers"):
        w.push([0.5, 1.0], [0, 0], [0, 0])
    with pytest.raises(ValueError, match=r"x: must hold integers in \[0, 65535\], got -1 at index 0"):
        w.push([1, 2], [-1, 3], [0, 0])
    assert Windower(4).push(np.array([1.0, 2.0]), [0, 0], [0, 0]) == []  # whole microseconds as floats: fine
    w.push([1, 2], [0, 0], [0, 0], [1, 0])
    with pytest.raises(ValueError, match="p: this stream's first chunk came with polarities"):
        w.push([3], [0], [0])
    with pytest.raises(ValueError, match="n: must be positive, got 0"):
        Windower(0)


def test_windows_own_their_events_when_the_caller_reuses_its_buffers():
    """A camera driver refills the same arrays for every chunk: the windows (views of the windower's
    one copy of the events) must keep the events they were cut from, tail and all."""
    ev = load_ijrr_slice("shapes_rotation")
    n, chunk = 8, 5
    buffers = {k: np.empty(chunk, dtype=v.dtype) for k, v in ev.items()}
    windower, windows = Windower(n), []
    for a in range(0, 50, chunk):
        for k, buf in buffers.items():
            buf[:] = ev[k][a : a + chunk]
        windows += windower.push(buffers["t"], buffers["x"], buffers["y"], buffers["p"])
    for buf in buffers.values():
        buf[:] = 0
    assert [len(w) for w in windows] == [n + 1] * 5 and windower.pending == 50 - 5 * (n + 1)
    for i, w in enumerate(windows):  # windows spanning 2 chunks, each cut from the tail and the next chunk
        a, b = i * (n + 1), (i + 1) * (n + 1)
        assert w.t.tolist() == ev["t"][a:b].tolist() and w.x.tolist() == ev["x"][a:b].tolist()
        assert w.p is not None and w.p.tolist() == ev["p"][a:b].tolist()


def test_a_window_held_over_many_chunks_and_chunks_of_many_windows():
    ev = load_ijrr_slice("poster_translation")
    n = 64
    windower, windows = Windower(n), []
    sizes = [10] * 6 + [0, 5 + 3 * (n + 1), 1, n + 1, 2]  # a tail over 7 pushes, then 3 windows in one push
    a = 0
    for size in sizes:
        windows += windower.push(*(ev[k][a : a + size] for k in "txyp"))
        a += size
    assert windower.pending == a % (n + 1)
    assert [w.seq for w in windows] == list(range(a // (n + 1)))
    for w in windows:
        lo = w.seq * (n + 1)
        assert w.t.tolist() == ev["t"][lo : lo + n + 1].tolist()


def test_pushed_windows_are_frozen_windows_like_those_window_makes():
    """push builds its windows without Window's __init__ (for speed): they must be the same objects."""
    ev = load_ijrr_slice("boxes_rotation")
    got = Windower(4, first_seq=3).push(*(ev[k][:12] for k in "txyp"))[1]
    want = Window.of(*(ev[k][5:10] for k in "txyp"), seq=4)
    for f in dataclasses.fields(Window):
        assert np.array_equal(getattr(got, f.name), getattr(want, f.name)), f.name
    assert repr(got) == repr(want)
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.seq = 5  # type: ignore[misc]


def test_points_of_any_window_length_are_the_reference_rule():
    """Windows of N + 1 events drop only the last one (the windower's case); other lengths take
    floor(i * M / N), computed once per (M, N): asked in turn, each keeps its own indices."""
    from pepnet.events import relative_points

    ev = load_ijrr_slice("boxes_rotation")
    for _ in range(2):
        for m, n in [(1025, 1024), (3000, 1024), (1024, 1024), (5000, 7), (9, 8), (1, 1)]:
            w = Window.of(ev["t"][:m], ev["x"][:m], ev["y"][:m], ev["p"][:m])
            got = w.points(n)
            assert got.dtype == np.float32 and got.flags.c_contiguous
            assert np.array_equal(got, relative_points(w.t, w.x, w.y, n)), (m, n)
            got[:] = -1  # the caller's to change: the next call is unaffected
            assert np.array_equal(w.points(n), relative_points(w.t, w.x, w.y, n))


def test_every_integer_dtype_gives_the_same_windows():
    """uint16 x/y pass without a pass over the data, wider integers and floats are checked value by value:
    the windows and their bytes are the same whatever the caller's types."""
    ev = load_ijrr_slice("dynamic_rotation")
    want = [w.encode().SerializeToString() for w in Windower(16).push(ev["t"], ev["x"], ev["y"], ev["p"])]
    for types in [(np.float64, np.int64, np.uint32, np.int16), (np.uint64, np.float32, np.int32, np.uint16)]:
        cast = [ev[k].astype(d) for k, d in zip("txyp", types, strict=True)]
        got = [w.encode().SerializeToString() for w in Windower(16).push(*cast)]
        assert got == want, types
    with pytest.raises(ValueError, match=r"^p: must hold integers in \[0, 255\], got 256 at index 2$"):
        Windower(4).push([1, 2, 3], [0, 0, 0], [0, 0, 0], np.array([0, 1, 256], dtype=np.uint16))
    with pytest.raises(ValueError, match=r"^x: must hold integers in \[0, 65535\], got -1 at index 1$"):
        Windower(4).push([1, 2], np.array([0, -1], dtype=np.int32), [0, 0])


def test_stubs_are_the_servers():
    """The client's stubs come from the same proto/ (tests/test_server_proto.py holds the server's to it)."""
    from pepnet.server import gen_proto

    ours = CLIENTS / "python" / "src" / "pepnet_client" / "proto_gen"
    theirs = Path(gen_proto.__file__).parent / "proto_gen"
    names = ["pose_service_pb2.py", "pose_service_pb2.pyi", "pose_service_pb2_grpc.py"]
    assert sorted(p.name for p in ours.glob("pose_service_pb2*")) == names
    for name in names:
        assert (ours / name).read_bytes() == (theirs / name).read_bytes(), (
            f"clients/python/src/pepnet_client/proto_gen/{name} is stale: run `make proto` and commit it"
        )


# --- against a real server ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=8)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server):
    with PoseClient(server.url, grpc_target=server.target) as c:
        yield c


@pytest.fixture(scope="module")
def windows():
    """Real IJRR events pushed through the SDK's windower in uneven chunks: 5 windows of N + 1."""
    ev = load_ijrr_slice("shapes_rotation")
    windower, out = Windower(N), []
    for a, b in [(0, 1), (1, 1000), (1000, 3333), (3333, 6000)]:
        out += windower.push(ev["t"][a:b], ev["x"][a:b], ev["y"][a:b], ev["p"][a:b])
    assert windower.pending == 6000 - 5 * (N + 1)
    return out


def as_array(poses: list[Pose]) -> np.ndarray:
    return np.array([[*p.translation, *p.quaternion, *p.euler] for p in poses])


def expected(windows: list[Window]) -> np.ndarray:
    return direct([{"t": w.t, "x": w.x, "y": w.y} for w in windows])


@pytest.mark.parametrize("via", ["grpc", "protobuf", "json"])
def test_predict_gives_onnxruntime_poses(client, windows, via):
    poses = client.predict(windows, via=via)
    assert all(isinstance(p, Pose) for p in poses)
    assert [p.seq for p in poses] == [0, 1, 2, 3, 4]
    assert [p.timestamp_us for p in poses] == [w.timestamp_us for w in windows]
    np.testing.assert_allclose(as_array(poses), expected(windows), atol=1e-5)
    assert all(p.batch_size >= 1 for p in poses)
    assert client.predict([], via=via) == []


def test_stream_yields_poses_in_order_and_window_errors_in_place(client, windows):
    bad = Window.of(windows[0].t, np.full(N + 1, 300), windows[0].y, seq=99)  # x beyond the sensor
    answers = list(client.stream(iter([windows[0], windows[1], bad, windows[2]])))
    assert [type(a) for a in answers] == [Pose, Pose, PoseError, Pose]
    error = answers[2]
    assert isinstance(error, PoseError)
    assert (error.seq, error.field, error.grpc_code) == (99, "x", grpc.StatusCode.INVALID_ARGUMENT)
    assert "must be in [0, 240) (sensor width), got 300 at index 0" in error.message
    poses = [a for a in answers if isinstance(a, Pose)]
    assert [p.seq for p in poses] == [0, 1, 2]
    np.testing.assert_allclose(as_array(poses), expected(windows[:3]), atol=1e-5)


def test_model_info_over_both_doors(server, windows):
    with PoseClient(server.url) as rest, PoseClient(grpc_target=server.target) as rpc:
        a, b = rest.model_info(), rpc.model_info()
    assert a == b
    assert (a.num_points, a.sensor_width, a.sensor_height, a.max_windows) == (N, 240, 180, 8)


@pytest.mark.parametrize("via", ["grpc", "protobuf", "json"])
def test_errors_carry_the_servers_field_and_rule(client, windows, via):
    w = windows[1]
    bad_y = Window.of(w.t, w.x, np.full(N + 1, 180), w.p)
    with pytest.raises(PoseError) as caught:
        client.predict([windows[0], bad_y], via=via)
    err = caught.value
    assert err.field == "windows[1].y" and err.reason == "invalid_argument"
    assert err.message == "windows[1].y: must be in [0, 180) (sensor height), got 180 at index 0"
    assert (err.http_status, err.grpc_code) == (
        (None, grpc.StatusCode.INVALID_ARGUMENT) if via == "grpc" else (400, None)
    )
    short = Window.of(w.t[:100], w.x[:100], w.y[:100])
    with pytest.raises(PoseError, match=f"a window needs at least {N} events, got 100$"):
        client.predict(short, via=via)
    with pytest.raises(PoseError, match="a request may carry at most 8 windows, got 9") as caught:
        client.predict([w] * 9, via=via)
    assert caught.value.field == "windows"


def test_bearer_token_and_unreachable_server(windows):
    token_server = ServerThread(auth_token="s3cret", max_windows=8)
    try:
        for token, ok in [(None, False), ("wrong", False), ("s3cret", True)]:
            with PoseClient(token_server.url, grpc_target=token_server.target, token=token) as c:
                for via in ("grpc", "json"):
                    if ok:
                        assert c.predict(windows[0], via=via)[0].seq == 0
                        continue
                    with pytest.raises(PoseError, match="authorization: a valid bearer token") as caught:
                        c.predict(windows[0], via=via)
                    assert caught.value.reason == "unauthenticated"
    finally:
        token_server.stop()
    with PoseClient(token_server.url, grpc_target=token_server.target, timeout_s=2) as gone:
        for via in ("grpc", "json"):
            with pytest.raises(PoseError) as caught:
                gone.predict(windows[0], via=via)
            assert caught.value.reason == "unavailable"
