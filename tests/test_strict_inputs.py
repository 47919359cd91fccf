"""Strict inputs against a real server on loopback: every door refuses what the protocols do not
allow with a 4xx / INVALID_ARGUMENT naming the field, never a 500 and never a reinterpretation
(non-ASCII digits, duplicate JSON keys, OIP types, integers beyond 64 bits, bare lists of windows,
unknown routes and methods, gRPC messages over the limit)."""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.http as th
from server_support import N, ServerThread, real_windows, window_json, window_message
from tritonclient.grpc import service_pb2, service_pb2_grpc
from tritonclient.utils import InferenceServerException

from pepnet.events import relative_points
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

W = real_windows()[0]
MESSAGE_LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=4, grpc_max_message_bytes=MESSAGE_LIMIT)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def refused(r: httpx.Response, field: str, rule: str, status: int = 400) -> None:
    assert r.status_code == status, r.text
    body = r.json()
    assert body["field"] == field and rule in body["error"], body


def events() -> list[float]:
    return relative_points(W["t"], W["x"], W["y"], N).ravel().tolist()


def oip(**tensor) -> dict:
    return {
        "inputs": [{"name": "events", "datatype": "FP32", "shape": [1, N, 3], "data": events(), **tensor}]
    }


def test_digits_that_isdigit_takes_and_int_does_not(client):
    head = b'{"inputs": []}'
    r = client.post(
        "/v2/models/pepnet/infer",
        content=head,
        headers={"Inference-Header-Content-Length": "\u00b2".encode("latin-1")},  # as HTTP reads it
    )
    refused(r, "Inference-Header-Content-Length", "got '\u00b2'")
    for raw in ("\u0661\u0660", "1_0", "inf"):  # Arabic-Indic digits, float()'s underscores, infinity
        r = client.post("/v1/poses", json=window_json(W), headers={"X-Timeout-Ms": raw.encode()})
        refused(r, "X-Timeout-Ms", "positive number of milliseconds")


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        (b'{"t": [1], "t": [2], "x": [1], "y": [1]}', '"t"'),
        (b'{"windows": [], "model": "a", "model": "pepnet"}', '"model"'),
        (b'{"windows": [{"seq": 1, "seq": 2}]}', '"seq"'),
    ],
)
def test_duplicate_json_keys_are_refused(client, raw, key):
    r = client.post("/v1/poses", content=raw, headers={"Content-Type": "application/json"})
    refused(r, "body", f"duplicate key {key}")


def test_duplicate_keys_in_an_inference_request(client):
    raw = b'{"inputs": [], "inputs": [{"name": "events"}]}'
    r = client.post("/v2/models/pepnet/infer", content=raw)
    refused(r, "body", 'duplicate key "inputs"')


@pytest.mark.parametrize(
    ("body", "field", "rule"),
    [
        (oip(data=["7", *events()[1:]]), "inputs[events].data[0]", "valid number"),
        (oip(data=[True, *events()[1:]]), "inputs[events].data[0]", "valid number"),
        (oip(data=[1e39, *events()[1:]]), "inputs[events].data", "FP32 range"),
        (oip(shape=["1", N, 3]), "inputs[0].shape[0]", "valid integer"),
        (oip(shape=[True, N, 3]), "inputs[0].shape[0]", "valid integer"),
        (
            {**oip(), "parameters": {"binary_data_output": "yes"}},
            "parameters.binary_data_output",
            "valid boolean",
        ),
        (
            {**oip(), "outputs": [{"name": "euler", "parameters": {"binary_data": 1}}]},
            "outputs[0].parameters.binary_data",
            "valid boolean",
        ),
        ({"inputs": []}, "inputs", "at least 1 item"),
    ],
)
def test_oip_json_takes_the_protocol_types_only(client, body, field, rule):
    r = client.post("/v2/models/pepnet/infer", json=body)
    refused(r, field, rule)


def test_oip_json_nested_data_is_read_row_major(client):
    nested = np.asarray(events(), dtype=np.float64).reshape(1, N, 3).tolist()
    flat = client.post("/v2/models/pepnet/infer", json=oip()).json()
    r = client.post("/v2/models/pepnet/infer", json=oip(data=nested))
    assert r.status_code == 200 and r.json()["outputs"] == flat["outputs"]


def test_kserve_grpc_takes_fp32_contents_only(server):
    request = service_pb2.ModelInferRequest(model_name="pepnet")
    tensor = request.inputs.add(name="events", datatype="FP32", shape=[1, N, 3])
    tensor.contents.fp32_contents.extend(events())
    tensor.contents.int64_contents.append(7)
    with grpc.insecure_channel(server.target) as channel:
        stub = service_pb2_grpc.GRPCInferenceServiceStub(channel)
        with pytest.raises(grpc.RpcError) as caught:
            stub.ModelInfer(request, timeout=30)
        assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        trailers = dict(caught.value.trailing_metadata())
        assert trailers["pepnet-field"] == "inputs[events].contents.int64_contents"
        del tensor.contents.int64_contents[:]
        assert len(stub.ModelInfer(request, timeout=30).outputs) == 3


def test_integers_beyond_64_bits_are_out_of_range_with_their_index(client):
    big = window_json(W)
    big["t"][7] = 2**64
    r = client.post("/v1/poses", json=big)
    refused(r, "t", f"integer out of range: must fit in 64 bits (int64), got {2**64} at index 7")
    r = client.post("/v1/poses", json={"windows": [window_json(W, seq=2**70)]})
    refused(r, "windows[0].seq", "less than or equal to 18446744073709551615")


def test_a_bare_list_of_windows_names_the_element_and_the_field(client):
    r = client.post("/v1/poses", json=[window_json(W), {**window_json(W), "x": "nope"}])
    refused(r, "windows[1].x", "valid list")
    backwards = window_json(W)
    backwards["t"][3] = 0
    refused(client.post("/v1/poses", json=[window_json(W), backwards]), "windows[1].t", "must not decrease")
    refused(client.post("/v1/poses", json=[window_json(W), 5]), "windows[1]", "valid dictionary")
    refused(client.post("/v1/poses", json={"windows": [7]}), "windows[0]", "valid dictionary")


def test_unknown_routes_and_methods_answer_in_our_error_body(server, client):
    r = client.get("/v3/nothing")
    assert r.status_code == 404 and r.json()["reason"] == "not_found" and r.json()["field"] == "path"
    r = client.post("/v2/health/live")
    assert r.status_code == 405 and r.json()["reason"] == "method_not_allowed"
    assert "GET" in r.headers["allow"] and "POST is not allowed" in r.json()["error"]
    r = client.options("/v2/health/ready")
    assert r.status_code == 405 and r.json()["field"] == "method"
    for path in ("/v2/health/live", "/v2/health/ready", "/v2/models/pepnet/ready"):
        head, get = client.head(path), client.get(path)
        assert head.status_code == get.status_code == 200 and head.content == b""
    triton = th.InferenceServerClient(server.url.removeprefix("http://"))
    with pytest.raises(InferenceServerException) as caught:
        triton.get_model_config("pepnet")  # no such route here: the error decodes as KServe's
    assert "no route '/v2/models/pepnet/config'" in caught.value.message()


def test_grpc_messages_over_the_limit_carry_our_reason(server):
    with grpc.insecure_channel(server.target) as channel:
        stub = pb_grpc.PoseServiceStub(channel)
        over = pb.PredictRequest(windows=[window_message(W)], model="m" * MESSAGE_LIMIT)
        with pytest.raises(grpc.RpcError) as caught:
            stub.Predict(over, timeout=30)
        assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        trailers = dict(caught.value.trailing_metadata())
        assert (
            trailers["pepnet-reason"] == "too_large"
            and f"limit of {MESSAGE_LIMIT} bytes" in caught.value.details()
        )
        assert len(stub.Predict(pb.PredictRequest(windows=[window_message(W)]), timeout=30).poses) == 1


def test_the_openapi_document_says_what_the_server_takes(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    assert schemas["InferRequest"]["properties"]["inputs"]["minItems"] == 1
    assert schemas["TensorIn"]["properties"]["shape"]["items"]["type"] == "integer"
    seq = schemas["WindowJSON"]["properties"]["seq"]["anyOf"][0]
    assert seq["type"] == "integer" and "1.0" in schemas["WindowJSON"]["properties"]["seq"]["description"]
    p = schemas["WindowJSON"]["properties"]["p"]
    assert "as many as t" in p["description"]
