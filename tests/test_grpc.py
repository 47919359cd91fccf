"""The gRPC door against a real server on loopback: Predict, StreamPoses, GetModelInfo, health,
reflection, message limits, flow control, and INVALID_ARGUMENT for every kind of bad window."""

from __future__ import annotations

import threading
import time

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from server_support import (
    SCENE,
    N,
    ServerThread,
    direct,
    metric,
    pose_array,
    real_windows,
    window_json,
    window_message,
)

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

MAX_EVENTS = 4096
MAX_MESSAGE = 256 * 1024
IN_FLIGHT = 8


@pytest.fixture(scope="module")
def server():
    s = ServerThread(
        max_events=MAX_EVENTS,
        grpc_max_message_bytes=MAX_MESSAGE,
        stream_max_in_flight=IN_FLIGHT,
        max_windows=8,
    )
    yield s
    s.stop()


@pytest.fixture(scope="module")
def channel(server):
    with grpc.insecure_channel(server.target) as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel):
    return pb_grpc.PoseServiceStub(channel)


def test_rest_grpc_and_onnxruntime_agree(server, stub):
    windows = real_windows()[:4]
    reply = stub.Predict(pb.PredictRequest(windows=[window_message(w, seq=i) for i, w in enumerate(windows)]))
    over_grpc = np.stack([pose_array(p) for p in reply.poses])
    body = {"windows": [window_json(w) for w in windows]}
    over_rest = np.stack(
        [pose_array(p) for p in httpx.post(f"{server.url}/v1/poses", json=body).json()["poses"]]
    )
    np.testing.assert_allclose(over_grpc, over_rest, atol=1e-5)
    np.testing.assert_allclose(over_grpc, direct(windows), atol=1e-5)
    assert [p.seq for p in reply.poses] == [0, 1, 2, 3]
    assert [p.timestamp_us for p in reply.poses] == [int(w["t"][-1]) for w in windows]


def test_request_id_and_model_info(stub):
    info, call = stub.GetModelInfo.with_call(pb.GetModelInfoRequest(), metadata=(("x-request-id", "r-42"),))
    assert dict(call.initial_metadata())["x-request-id"] == "r-42"
    assert (info.num_points, info.sensor_width, info.sensor_height) == (N, 240, 180)
    assert info.min_events == N and info.max_events == MAX_EVENTS and info.max_message_bytes == MAX_MESSAGE
    assert len(info.sha256) == 64 and info.variant == "pepnet-tiny" and info.scene == SCENE


def test_health_and_reflection(channel):
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "pepnet.v1.PoseService"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service)).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    db = ProtoReflectionDescriptorDatabase(channel)
    assert {"pepnet.v1.PoseService", "grpc.health.v1.Health"} <= set(db.get_services())
    assert db.FindFileContainingSymbol("pepnet.v1.EventWindow").name == "pepnet/v1/pose_service.proto"


def test_stream_of_1000_windows_answers_in_order(server, stub):
    windows = real_windows()
    count = 1000

    def requests():
        for i in range(count):
            yield pb.StreamPosesRequest(window=window_message(windows[i % len(windows)], seq=1000 + i))

    answers = list(stub.StreamPoses(requests(), timeout=240))
    assert len(answers) == count
    assert all(a.WhichOneof("result") == "pose" for a in answers)
    assert [a.pose.seq for a in answers] == list(range(1000, 1000 + count))
    assert [a.pose.timestamp_us for a in answers] == [
        int(windows[i % len(windows)]["t"][-1]) for i in range(count)
    ]
    expected = direct(windows)
    got = np.stack([pose_array(a.pose) for a in answers])
    np.testing.assert_allclose(got, expected[np.arange(count) % len(windows)], atol=1e-5)
    text = httpx.get(f"{server.url}/metrics").text
    assert metric(text, "pepnet_windows_total", door="grpc", route="StreamPoses") >= count


def test_bad_window_in_a_stream_gets_an_error_and_the_stream_goes_on(stub):
    good, bad = window_message(real_windows()[0], seq=1), window_message(real_windows()[1], seq=2)
    bad.x = bad.x[:-1]
    answers = list(stub.StreamPoses(iter([pb.StreamPosesRequest(window=w) for w in (good, bad, good)])))
    assert [a.WhichOneof("result") for a in answers] == ["pose", "error", "pose"]
    error = answers[1].error
    assert error.seq == 2 and error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and error.field == "x"
    assert "not a multiple of 2" in error.message
    assert error.reason == "invalid_argument"


def test_a_full_queue_has_the_same_reason_on_a_stream_as_on_predict_and_rest():
    # queue_size 1 and a long batching delay: a Predict holds the queue, the others find it full (a
    # stream's window has its place in the streams' half of the queue, but unary calls filled it)
    s = ServerThread(queue_size=1, max_queue_delay_us=3_000_000)
    try:
        w = [window_message(real_windows()[i], seq=i) for i in range(3)]
        with grpc.insecure_channel(s.target) as ch:
            stub = pb_grpc.PoseServiceStub(ch)
            holding = stub.Predict.future(pb.PredictRequest(windows=w[:1]))
            time.sleep(0.3)
            answers = list(stub.StreamPoses(iter([pb.StreamPosesRequest(window=m) for m in w])))
            errors = [a.error for a in answers if a.HasField("error")]
            assert errors and {e.reason for e in errors} == {"queue_full"}
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(pb.PredictRequest(windows=w))
            assert dict(info.value.trailing_metadata())["pepnet-reason"] == "queue_full"
            reply = httpx.post(f"{s.url}/v1/poses", json=[window_json(real_windows()[i]) for i in range(2)])
            assert reply.status_code == 429 and reply.json()["reason"] == "queue_full"
            holding.result(timeout=30)
    finally:
        s.stop()


def _window(**changes):
    w = {k: v.copy() for k, v in real_windows()[0].items()}
    w.update(changes)
    return w


W = real_windows()[0]
BAD_WINDOWS = {
    "empty window": (
        _window(t=W["t"][:0], x=W["x"][:0], y=W["y"][:0], p=W["p"][:0]),
        "t",
        "must not be empty",
    ),
    "fewer than the minimum": ({k: v[:10] for k, v in W.items()}, "t", f"at least {N} events"),
    "more than the maximum": ({k: np.resize(v, MAX_EVENTS + 1) for k, v in W.items()}, "t", "at most"),
    "arrays of different lengths": (_window(y=W["y"][:-3]), "y", "has 1022 elements"),
    "x >= width": (_window(x=np.full_like(W["x"], 300)), "x", "[0, 240)"),
    "y >= height": (_window(y=np.full_like(W["y"], 180)), "y", "[0, 180)"),
    "negative timestamps": (_window(t=W["t"] - W["t"][0] - 1), "t", ">= 0"),
    "decreasing timestamps": (_window(t=W["t"][::-1].copy()), "t", "must not decrease"),
}


@pytest.mark.parametrize("case", list(BAD_WINDOWS))
def test_bad_window_is_invalid_argument(stub, case):
    window, field, rule = BAD_WINDOWS[case]
    message = window_message(window)
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(pb.PredictRequest(windows=[window_message(W), message]))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.value.details().startswith(f"windows[1].{field}:") and rule in err.value.details()
    assert dict(err.value.trailing_metadata())["pepnet-field"] == f"windows[1].{field}"


@pytest.mark.parametrize(
    ("request_message", "code", "rule"),
    [
        (
            pb.PredictRequest(windows=[pb.EventWindow(num_events=1, t=b"\x00" * 7)]),
            "INVALID_ARGUMENT",
            "multiple of 8",
        ),
        (pb.PredictRequest(windows=[window_message(W)], model="other"), "NOT_FOUND", "no model 'other'"),
        (pb.PredictRequest(), "INVALID_ARGUMENT", "at least one window"),
        (pb.PredictRequest(windows=[window_message(W)] * 9), "INVALID_ARGUMENT", "at most 8 windows"),
    ],
)
def test_bad_request_is_a_clear_error(stub, request_message, code, rule):
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(request_message)
    assert err.value.code().name == code and rule in err.value.details()


def test_malformed_protobuf_is_invalid_argument(channel, stub):
    raw = channel.unary_unary("/pepnet.v1.PoseService/Predict")  # bytes in, bytes out
    with pytest.raises(grpc.RpcError) as err:
        raw(b"\x0a\xff\xff\xff")
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a serialized pepnet.v1.PredictRequest" in err.value.details()
    assert len(stub.Predict(pb.PredictRequest(windows=[window_message(W)])).poses) == 1  # still serving


def test_message_over_the_limit_is_refused_clearly(stub):
    big = {k: np.resize(v, 30_000) for k, v in W.items()}  # 390 kB > 256 KiB
    big["t"] = np.sort(big["t"])
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(pb.PredictRequest(windows=[window_message(big)]))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert dict(err.value.trailing_metadata())["pepnet-reason"] == "too_large"
    assert "390024 bytes is over the limit of 262144 bytes" in err.value.details()
    huge = {k: np.resize(v, 60_000) for k, v in W.items()}  # over twice the limit: grpc's own refusal
    huge["t"] = np.sort(huge["t"])
    with pytest.raises(grpc.RpcError) as err:
        stub.Predict(pb.PredictRequest(windows=[window_message(huge)]))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "larger than max" in err.value.details()


def test_a_client_that_stops_reading_cannot_grow_the_server(server):
    """Flow control: the client sends windows and never reads a pose; the server stops reading."""
    options = [("grpc.http2.lookahead_bytes", 1024), ("grpc.http2.bdp_probe", 0)]
    sent = 0
    stop = threading.Event()
    message = pb.StreamPosesRequest(window=window_message(W))

    def requests():
        nonlocal sent
        while not stop.is_set() and sent < 5000:
            sent += 1
            yield message

    with grpc.insecure_channel(server.target, options=options) as ch:
        call = pb_grpc.PoseServiceStub(ch).StreamPoses(requests())
        counts = []
        for _ in range(40):
            time.sleep(0.25)
            counts.append(sent)
            if len(counts) > 8 and counts[-1] == counts[-8]:  # no window taken for 2 s
                break
        in_flight = metric(httpx.get(f"{server.url}/metrics").text, "pepnet_stream_windows_in_flight")
        stop.set()
        call.cancel()
    assert counts[-1] == counts[-8], f"the client kept sending: {counts}"
    assert sent < 1000, sent
    assert in_flight <= IN_FLIGHT
    deadline = time.monotonic() + 10
    while (
        metric(httpx.get(f"{server.url}/metrics").text, "pepnet_open_streams") and time.monotonic() < deadline
    ):
        time.sleep(0.1)
    text = httpx.get(f"{server.url}/metrics").text
    assert metric(text, "pepnet_open_streams") == 0 and metric(text, "pepnet_stream_windows_in_flight") == 0
