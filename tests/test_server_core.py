"""The core every door shares (server/core.py), against a real server on loopback: refused tokens are
logged and counted on gRPC as on REST, unexpected exceptions become `internal` errors (JSON on REST,
INTERNAL on gRPC, a stream that fails ends INTERNAL instead of OK), and the open-health rule covers
`/v2/models/{name}/ready`."""

from __future__ import annotations

import logging

import grpc
import httpx
import pytest
from server_support import ServerThread, metric, real_windows, window_json, window_message

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

TOKEN = "core-test-token"


@pytest.fixture(scope="module")
def server():
    s = ServerThread(auth_token=TOKEN, access_log=True)
    yield s
    s.stop()


def access_lines(caplog: pytest.LogCaptureFixture, **fields: object) -> list[logging.LogRecord]:
    return [
        r
        for r in caplog.records
        if r.getMessage() == "request" and all(getattr(r, k, None) == v for k, v in fields.items())
    ]


def test_a_wrong_grpc_token_is_logged_and_counted_like_a_rest_401(server, caplog):
    caplog.set_level(logging.INFO, logger="pepnet.server")
    with grpc.insecure_channel(server.target) as ch:
        stub = pb_grpc.PoseServiceStub(ch)
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(pb.PredictRequest(), metadata=[("authorization", "Bearer wrong")])
    assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert dict(info.value.trailing_metadata())["pepnet-reason"] == "unauthenticated"
    (line,) = access_lines(caplog, door="grpc", route="Predict")
    assert (line.status, line.reason) == ("UNAUTHENTICATED", "unauthenticated")
    assert httpx.post(f"{server.url}/v1/poses", json={}).status_code == 401
    text = httpx.get(f"{server.url}/metrics").text
    assert metric(text, "pepnet_requests_total", door="grpc", route="Predict", status="UNAUTHENTICATED") == 1
    assert metric(text, "pepnet_errors_total", door="grpc", route="Predict", reason="unauthenticated") == 1
    assert metric(text, "pepnet_requests_total", door="rest", route="unmatched", status="401") == 1


def test_model_readiness_follows_the_open_health_rule(server):
    assert httpx.get(f"{server.url}/v2/models/pepnet/ready").status_code == 200
    assert httpx.get(f"{server.url}/v1/model").status_code == 401


def _explode(*args: object, **kwargs: object) -> None:
    raise RuntimeError("boom")


def test_unexpected_errors_are_internal_on_every_door_and_the_connection_lives(server, monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger="pepnet.server")
    auth = {"authorization": f"Bearer {TOKEN}"}
    monkeypatch.setattr(server.engine, "submit", _explode)
    with httpx.Client(headers=auth) as client:
        reply = client.post(f"{server.url}/v1/poses", json=window_json(real_windows()[0]))
        assert reply.status_code == 500
        assert reply.json() == {
            "error": "server: internal error (RuntimeError)",
            "reason": "internal",
            "field": None,
        }
        assert client.get(f"{server.url}/v1/model").status_code == 200
    assert not [r for r in caplog.records if r.name.startswith("uvicorn")]  # no second traceback
    with grpc.insecure_channel(server.target) as ch:
        stub = pb_grpc.PoseServiceStub(ch)
        with pytest.raises(grpc.RpcError) as unary:
            stub.Predict(
                pb.PredictRequest(windows=[window_message(real_windows()[0])]), metadata=list(auth.items())
            )
        with pytest.raises(grpc.RpcError) as stream:
            list(
                stub.StreamPoses(
                    iter([pb.StreamPosesRequest(window=window_message(real_windows()[0]))]),
                    metadata=list(auth.items()),
                )
            )
    for err in (unary.value, stream.value):
        assert err.code() == grpc.StatusCode.INTERNAL, err
        assert dict(err.trailing_metadata())["pepnet-reason"] == "internal"
    logged = [r for r in caplog.records if r.getMessage() == "unexpected error"]
    assert {r.door for r in logged} == {"rest", "grpc"} and len(logged) == 3
    assert all(r.exc_info is not None for r in logged)
    assert [r.status for r in access_lines(caplog, route="StreamPoses")] == ["INTERNAL"]
