"""An adversarial battery for every door against one real server: REST JSON, REST protobuf, the Open
Inference Protocol, gRPC unary and gRPC streams. Every case gets a 4xx with a JSON body naming a
field (REST) or INVALID_ARGUMENT / NOT_FOUND / RESOURCE_EXHAUSTED with a message (gRPC): never a
500, INTERNAL, UNKNOWN, a hang or a dropped connection; and the server serves on afterwards."""

from __future__ import annotations

import json
import socket

import grpc
import httpx
import numpy as np
import pytest
from server_support import N, ServerThread, real_windows, window_json, window_message

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

GOOD = window_json(real_windows()[0])
JSON = "application/json"
PROTOBUF = "application/x-protobuf"


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_events=4096, max_windows=4, max_body_bytes=1 << 20, grpc_max_message_bytes=1 << 20)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def channel(server):
    with grpc.insecure_channel(server.target) as ch:
        yield ch


def _nested(depth: int, inner: str = "0") -> str:
    return "[" * depth + inner + "]" * depth


def _good_with(**changes: object) -> bytes:
    return json.dumps({**GOOD, **changes}).encode()


REST_JSON = {
    "deeply nested array": _nested(100_000).encode(),
    "deeply nested in a field": json.dumps({**GOOD, "t": None}).replace("null", _nested(5000)).encode(),
    "deeply nested objects": ('{"a":' * 50_000 + "0" + "}" * 50_000).encode(),
    "integer of 5000 digits": _good_with(t=None).replace(b"null", b"[" + b"9" * 5000 + b"]"),
    "integer of 4000 digits": _good_with(t=None).replace(b"null", b"[" + b"9" * 4000 + b"]"),
    "integer over int64": _good_with(t=[2**63, *GOOD["t"][1:]]),
    "seq over uint64": _good_with(seq=2**64),
    "seq of 30 digits": _good_with(seq=10**30),
    "negative seq": _good_with(seq=-1),
    "float literal 1e999": _good_with(t=None).replace(b"null", b"[1e999]"),
    "NaN": _good_with(x=None).replace(b"null", b"[NaN]"),
    "bool for an int": _good_with(x=[True] * len(GOOD["x"])),
    "strings for ints": _good_with(x=[str(v) for v in GOOD["x"]]),
    "invalid UTF-8": b'{"t": "\xff\xfe"}',
    "empty body": b"",
    "null": b"null",
    "a number": b"12345678901234567890123456789",
    "a string": b'"windows"',
    "windows not a list": b'{"windows": {}}',
    "windows of numbers": b'{"windows": [1, 2]}',
    "windows empty": b'{"windows": []}',
    "too many windows": json.dumps({"windows": [GOOD] * 5}).encode(),
    "unknown field": _good_with(z=[1]),
    "model not a string": json.dumps({"windows": [GOOD], "model": 7}).encode(),
    "unknown model": json.dumps({"windows": [GOOD], "model": "x" * 10_000}).encode(),
    "p of 2": _good_with(p=[2] * len(GOOD["p"])),
    "NUL bytes": b"\x00" * 1000,
    "truncated": json.dumps(GOOD).encode()[:-100],
}


def _rest_refused(reply: httpx.Response) -> None:
    assert 400 <= reply.status_code < 500, (reply.status_code, reply.text[:300])
    body = reply.json()
    assert set(body) == {"error", "reason", "field"} and body["reason"] != "internal"
    assert body["field"] is None or body["error"].startswith(body["field"])
    assert len(body["error"]) < 500


@pytest.mark.parametrize("case", REST_JSON)
def test_rest_json(client, case):
    _rest_refused(client.post("/v1/poses", content=REST_JSON[case], headers={"Content-Type": JSON}))


def _message(**changes: object) -> bytes:
    w = window_message(real_windows()[0])
    for k, v in changes.items():
        setattr(w, k, v)
    return pb.PredictRequest(windows=[w]).SerializeToString()


def _deep_group(depth: int) -> bytes:
    # unknown field 15 as nested groups (start tag 0x7b, end tag 0x7c): the parser's recursion
    return b"\x7b" * depth + b"\x7c" * depth


PROTOBUF_BODIES = {
    "garbage": bytes(range(256)) * 4,
    "truncated": _message()[:-7],
    "deeply nested unknown groups": _deep_group(100_000),
    "num_events of 2^32 - 1": _message(num_events=2**32 - 1),
    "t of 13 bytes": _message(t=b"\x00" * 13),
    "x beyond the sensor": _message(x=np.full(N + 1, 60000, "<u2").tobytes()),
    "decreasing t": _message(t=np.arange(N + 1, 0, -1, dtype="<i8").tobytes()),
    "no windows": pb.PredictRequest().SerializeToString(),
    "too many windows": pb.PredictRequest(
        windows=[window_message(real_windows()[0])] * 5
    ).SerializeToString(),
    "unknown model": pb.PredictRequest(
        windows=[window_message(real_windows()[0])], model="y" * 5000
    ).SerializeToString(),
    "over the body limit": b"\x0a" + b"\xff" * (1 << 20),
}


@pytest.mark.parametrize("case", PROTOBUF_BODIES)
def test_rest_protobuf(client, case):
    reply = client.post(
        "/v1/poses", content=PROTOBUF_BODIES[case], headers={"Content-Type": PROTOBUF, "Accept": JSON}
    )
    _rest_refused(reply)


def _infer(**tensor: object) -> dict:
    base = {"name": "events", "datatype": "FP32", "shape": [1, N, 3], "data": [0.0] * (N * 3)}
    return {"inputs": [{**base, **tensor}]}


OIP = {
    "deeply nested data": json.dumps(_infer(data=None)).replace("null", _nested(50_000)).encode(),
    "shape of huge integers": json.dumps(_infer(shape=[10**30, N, 3])).encode(),
    "shape negative": json.dumps(_infer(shape=[-1, N, 3])).encode(),
    "shape of 2 numbers": json.dumps(_infer(shape=[1, N])).encode(),
    "FP64": json.dumps(_infer(datatype="FP64")).encode(),
    "data of strings": json.dumps(_infer(data=["a"] * (N * 3))).encode(),
    "ragged data": json.dumps(_infer(data=[[1.0], [1.0, 2.0]])).encode(),
    "NaN in data": json.dumps(_infer(data=[float("nan")] * (N * 3))).encode(),
    "binary size a string": json.dumps(_infer(parameters={"binary_data_size": "many"})).encode(),
    "binary size 1e400": json.dumps(_infer(parameters={"binary_data_size": 1}))
    .replace("1}", "1e400}")
    .encode(),
    "parameters a list": json.dumps(_infer(parameters=[1])).encode(),
    "id a number": json.dumps({**_infer(), "id": 5}).encode(),
    "unknown output": json.dumps({**_infer(), "outputs": [{"name": "nope"}]}).encode(),
    "no inputs": b'{"inputs": []}',
    "two inputs": json.dumps({"inputs": _infer()["inputs"] * 2}).encode(),
    "not JSON": b"\x00\x01\x02",
    "integer of 5000 digits": json.dumps(_infer(shape=[1, N, 3]))
    .replace("[1, ", "[" + "9" * 5000 + ", ", 1)
    .encode(),
}


@pytest.mark.parametrize("case", OIP)
def test_open_inference_protocol(client, case):
    _rest_refused(client.post("/v2/models/pepnet/infer", content=OIP[case], headers={"Content-Type": JSON}))


@pytest.mark.parametrize("length", ["-1", "abc", "99999999999", "1e3"])
def test_open_inference_protocol_header_length(client, length):
    body = json.dumps(_infer()).encode()
    _rest_refused(
        client.post(
            "/v2/models/pepnet/infer", content=body, headers={"Inference-Header-Content-Length": length}
        )
    )


@pytest.mark.parametrize("value", ["nan", "-1", "inf", "1e309", "", "0", "ten"])
def test_rest_timeout_header(client, value):
    _rest_refused(client.post("/v1/poses", json=GOOD, headers={"X-Timeout-Ms": value}))


def test_rest_bad_http_gets_json_and_the_door_stays_open(server):
    for raw in (
        b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\nZZZ\r\n",
        b"GET /v1/model HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n",
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + b"\x00" * 64,  # a TLS hello
    ):
        with socket.create_connection(("127.0.0.1", server.server.http_port), timeout=10) as sock:
            sock.sendall(raw)
            data = b""
            while chunk := sock.recv(65536):
                data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 400"), data[:200]
        assert json.loads(body)["reason"] == "malformed"


GRPC_REFUSED = {
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
}
RAW_MESSAGES = {name: body for name, body in PROTOBUF_BODIES.items() if name != "over the body limit"}
RAW_MESSAGES["over the message limit"] = b"\x0a" + b"\xff" * (1 << 20)


@pytest.mark.parametrize("case", RAW_MESSAGES)
@pytest.mark.parametrize("method", ["Predict", "GetModelInfo"])
def test_grpc_unary(channel, case, method):
    call = channel.unary_unary(f"/pepnet.v1.PoseService/{method}")  # raw bytes both ways
    try:
        call(RAW_MESSAGES[case], timeout=30)
    except grpc.RpcError as raised:
        err = raised
    else:  # a PredictRequest's bytes parse as a GetModelInfoRequest with unknown fields
        assert method == "GetModelInfo"
        return
    assert err.code() in GRPC_REFUSED, (err.code(), err.details())
    assert err.details() and len(err.details()) < 500


def test_grpc_stream_answers_every_bad_message_and_goes_on(channel):
    cases = [
        body for name, body in RAW_MESSAGES.items() if name not in ("no windows", "over the message limit")
    ]
    good = pb.StreamPosesRequest(window=window_message(real_windows()[0], seq=7)).SerializeToString()
    stream = channel.stream_stream(
        "/pepnet.v1.PoseService/StreamPoses", response_deserializer=pb.StreamPosesResponse.FromString
    )
    # a PredictRequest's bytes as a StreamPosesRequest: field 1 holds a window, or does not parse
    answers = list(stream(iter([*cases, good] * 3), timeout=60))
    assert len(answers) == 3 * (len(cases) + 1)
    for i, answer in enumerate(answers):
        if i % (len(cases) + 1) == len(cases):
            assert answer.WhichOneof("result") == "pose" and answer.pose.seq == 7
        elif answer.HasField("error"):
            assert answer.error.code in {c.value[0] for c in GRPC_REFUSED}, answer
            assert answer.error.reason in ("invalid_argument", "malformed", "unknown_model"), answer


def test_everything_still_served(server, client, channel):
    assert client.post("/v1/poses", json=GOOD).status_code == 200
    pb_grpc.PoseServiceStub(channel).Predict(pb.PredictRequest(windows=[window_message(real_windows()[0])]))
    text = client.get("/metrics").text
    assert [line for line in text.splitlines() if "internal" in line and not line.startswith("#")] == []
