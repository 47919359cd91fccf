"""The REST door against a real server on loopback: JSON, protobuf, Open Inference Protocol v2,
OpenAPI, metrics, and a clear 4xx for every kind of bad input (the server goes on serving)."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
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

from pepnet.events import relative_points
from pepnet.export.metadata import OUTPUTS
from pepnet.server.proto_gen import pose_service_pb2 as pb

MAX_EVENTS = 4096
MAX_BODY = 256 * 1024


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_events=MAX_EVENTS, max_body_bytes=MAX_BODY, max_windows=8)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def test_json_window_gives_the_pose_onnxruntime_gives(client):
    windows = real_windows()[:3]
    r = client.post(
        "/v1/poses", json={"windows": [window_json(w, seq=10 + i) for i, w in enumerate(windows)]}
    )
    assert r.status_code == 200, r.text
    poses = r.json()["poses"]
    assert [p["seq"] for p in poses] == [10, 11, 12]
    assert [p["timestamp_us"] for p in poses] == [int(w["t"][-1]) for w in windows]
    np.testing.assert_allclose(np.stack([pose_array(p) for p in poses]), direct(windows), atol=1e-5)
    q = np.array([p["quaternion"] for p in poses])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert all(p["compute_us"] > 0 and p["batch_size"] >= 1 for p in poses)
    assert len(r.headers["x-request-id"]) == 32


def test_one_window_and_a_list_and_longer_windows(client):
    w = real_windows()[0]
    one = client.post("/v1/poses", json=window_json(w)).json()["poses"]
    listed = client.post("/v1/poses", json=[window_json(w), window_json(w)]).json()["poses"]
    assert len(one) == 1 and len(listed) == 2
    np.testing.assert_allclose(pose_array(one[0]), pose_array(listed[1]), atol=1e-5)
    # a window of M > N events is sampled on the server by the shared rule
    ev = {
        k: np.concatenate([a, b[1:]]) for (k, a), b in zip(w.items(), real_windows()[1].values(), strict=True)
    }
    long = client.post("/v1/poses", json=window_json(ev)).json()["poses"]
    np.testing.assert_allclose(pose_array(long[0]), direct([ev])[0], atol=1e-5)


def test_request_id_is_echoed(client):
    r = client.get("/v1/model", headers={"X-Request-Id": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    info = r.json()
    assert info["num_points"] == N and info["sensor_width"] == 240 and info["min_events"] == N
    assert info["max_events"] == MAX_EVENTS and info["variant"] == "pepnet-tiny"
    assert info["scene"] == SCENE  # from the model's metadata


def test_protobuf_body_and_answer(client):
    windows = real_windows()[3:5]
    request = pb.PredictRequest(windows=[window_message(w, seq=i) for i, w in enumerate(windows)])
    r = client.post(
        "/v1/poses", content=request.SerializeToString(), headers={"Content-Type": "application/x-protobuf"}
    )
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-protobuf"
    reply = pb.PredictResponse.FromString(r.content)
    np.testing.assert_allclose(np.stack([pose_array(p) for p in reply.poses]), direct(windows), atol=1e-5)
    as_json = client.post(
        "/v1/poses",
        content=request.SerializeToString(),
        headers={"Content-Type": "application/x-protobuf", "Accept": "application/json"},
    )
    assert [p["seq"] for p in as_json.json()["poses"]] == [0, 1]


def test_open_inference_protocol_with_the_standard_client(server):
    import tritonclient.http as triton

    windows = real_windows()[:2]
    events = np.stack([relative_points(w["t"], w["x"], w["y"], N) for w in windows])
    client = triton.InferenceServerClient(server.url.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("pepnet")
    meta = client.get_model_metadata("pepnet")
    assert meta["inputs"] == [{"name": "events", "datatype": "FP32", "shape": [-1, N, 3]}]
    for binary in (True, False):
        tensor = triton.InferInput("events", list(events.shape), "FP32")
        tensor.set_data_from_numpy(events, binary_data=binary)
        outputs = [
            triton.InferRequestedOutput(k, binary_data=binary) for k in ("translation", "quaternion", "euler")
        ]
        result = client.infer("pepnet", [tensor], outputs=outputs)
        got = np.concatenate([result.as_numpy(k) for k in ("translation", "quaternion", "euler")], axis=1)
        np.testing.assert_allclose(got, direct(windows), atol=1e-5)
    client.close()


def test_v2_server_metadata_and_unknown_model(client):
    assert client.get("/v2").json()["name"] == "pepnet"
    for path in ("/v2/models/other", "/v2/models/other/ready"):
        r = client.get(path)
        assert r.status_code == 404 and "'other'" in r.json()["error"]
    r = client.post("/v2/models/other/infer", json={"inputs": []})
    assert r.status_code == 404


def test_openapi_documents_both_bodies(client):
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/v1/poses"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "application/x-protobuf"}
    assert {"WindowJSON", "PoseRequestJSON", "PoseResponseJSON"} <= set(spec["components"]["schemas"])
    assert "/v2/models/{model}/infer" in spec["paths"]
    assert client.get("/docs").status_code == 200


def test_metrics_count_requests_errors_and_batches(client):
    client.post("/v1/poses", json=window_json(real_windows()[0]))
    client.post("/v1/poses", content=b"{")
    text = client.get("/metrics").text
    assert metric(text, "pepnet_requests_total", door="rest", route="/v1/poses", status="200") >= 1
    assert metric(text, "pepnet_errors_total", door="rest", route="/v1/poses", reason="malformed") >= 1
    assert metric(text, "pepnet_batch_size_count") >= 1
    assert (
        metric(text, "pepnet_compute_seconds_count") >= 1 and metric(text, "pepnet_queue_seconds_count") >= 1
    )
    assert "pepnet_in_flight" in text and metric(text, "pepnet_ready") == 1


def _bad(window=None, **changes):
    w = window_json(window if window is not None else real_windows()[0])
    w.update(changes)
    return w


W = real_windows()[0]
T, X = W["t"].tolist(), W["x"].tolist()
BAD_JSON = {
    "empty window": (_bad(t=[], x=[], y=[], p=[]), 400, "t", "must not be empty"),
    "fewer than the minimum": ({k: v[:100] for k, v in _bad().items()}, 400, "t", f"at least {N} events"),
    "more than the maximum": (
        {k: (v * 5)[: MAX_EVENTS + 1] for k, v in _bad().items()},
        400,
        "t",
        f"at most {MAX_EVENTS} events",
    ),
    "arrays of different lengths": (_bad(x=X[:-1]), 400, "x", "has 1024 elements but t has 1025"),
    "x >= width": (_bad(x=[*X[:-1], 240]), 400, "x", "[0, 240)"),
    "y >= height": (_bad(y=[*W["y"].tolist()[:-1], 180]), 400, "y", "[0, 180)"),
    "negative timestamps": (_bad(t=[-5, *T[1:]]), 400, "t", ">= 0"),
    "decreasing timestamps": (_bad(t=[*T[:-1], T[0] - 1]), 400, "t", "must not decrease"),
    "polarity not 0/1": (_bad(p=[2] * len(T)), 400, "p", "0 or 1"),
    "wrong type (strings)": (_bad(t=[str(v) for v in T]), 400, "t[0]", "valid integer"),
    "wrong type (floats)": (_bad(x=[float(v) for v in X]), 400, "x[0]", "valid integer"),
    "wrong type (not an object)": ("a string", 400, "body", "must be a window object"),
    "unknown field": (_bad(z=[1]), 400, "z", "extra inputs"),
    "missing field": ({"t": T, "x": X}, 400, "y", "field required"),
    "unknown model": ({"windows": [_bad()], "model": "other"}, 404, "model", "no model 'other'"),
    "too many windows": ({"windows": [_bad()] * 9}, 400, "windows", "at most 8 windows"),
    "no windows": ({"windows": []}, 400, "windows", "at least one window"),
}


@pytest.mark.parametrize("case", list(BAD_JSON))
def test_bad_json_input_is_a_clear_4xx(client, case):
    body, status, field, rule = BAD_JSON[case]
    r = client.post("/v1/poses", json=body)
    assert r.status_code == status, r.text
    error = r.json()
    assert error["field"] == field and rule.lower() in error["error"].lower(), error


@pytest.mark.parametrize(
    ("raw", "field", "rule"),
    [
        (b'{"t": [NaN], "x": [1], "y": [1]}', "t[0]", "nan"),
        (b'{"t": [1, Infinity], "x": [1, 1], "y": [1, 1]}', "t[1]", "inf"),
        (b'{"t": [1, 2', "body", "malformed json"),
        (b"\xff\xfe", "body", "malformed json"),
    ],
)
def test_nan_infinity_and_malformed_json(client, raw, field, rule):
    r = client.post("/v1/poses", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 400
    assert r.json()["field"] == field and rule in r.json()["error"].lower()


def _proto(**fields):
    w = window_message(real_windows()[0])
    for k, v in fields.items():
        setattr(w, k, v)
    return pb.PredictRequest(windows=[w]).SerializeToString()


@pytest.mark.parametrize(
    ("body", "field", "rule"),
    [
        (_proto(t=b"\x00" * 13), "windows[0].t", "not a multiple of 8"),
        (_proto(x=b"\x00" * 3), "windows[0].x", "not a multiple of 2"),
        (_proto(num_events=5), "windows[0].num_events", "is 5 but t holds 1025"),
        (b"\x0a\xff\xff", "body", "not a serialized pepnet.v1.predictrequest"),
        (pb.PredictRequest(windows=[window_message(W)], model="x").SerializeToString(), "model", "no model"),
    ],
)
def test_bad_protobuf_is_a_clear_4xx(client, body, field, rule):
    r = client.post("/v1/poses", content=body, headers={"Content-Type": "application/x-protobuf"})
    assert 400 <= r.status_code < 500
    assert r.json()["field"] == field and rule in r.json()["error"].lower(), r.text


def test_body_over_the_limit_and_unknown_media_type(client):
    r = client.post(
        "/v1/poses", content=b"[" + b" " * MAX_BODY + b"]", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413 and "limit" in r.json()["error"]

    def chunks():  # no Content-Length: the limit holds while streaming
        for _ in range(MAX_BODY // 1024 + 2):
            yield b" " * 1024

    r = client.post("/v1/poses", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    r = client.post("/v1/poses", content=b"t,x,y", headers={"Content-Type": "text/csv"})
    assert r.status_code == 415 and r.json()["field"] is None and "text/csv" in r.json()["error"]
    r = client.post("/v1/poses", json=window_json(W), headers={"X-Timeout-Ms": "soon"})
    assert r.status_code == 400 and r.json()["field"] == "X-Timeout-Ms"


@pytest.mark.parametrize(
    ("request_json", "field", "rule"),
    [
        (
            {"inputs": [{"name": "events", "datatype": "INT64", "shape": [1, N, 3], "data": []}]},
            "datatype",
            "fp32",
        ),
        (
            {"inputs": [{"name": "events", "datatype": "FP32", "shape": [1, 5, 3], "data": []}]},
            "shape",
            f"{N}",
        ),
        (
            {"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, N, 3], "data": []}]},
            "inputs",
            "events",
        ),
        (
            {"inputs": [{"name": "events", "datatype": "FP32", "shape": [1, N, 3], "data": [1.0]}]},
            "data",
            "holds 1",
        ),
        ({"inputs": "nope"}, "inputs", "valid list"),
    ],
)
def test_bad_v2_infer_is_a_clear_4xx(client, request_json, field, rule):
    r = client.post("/v2/models/pepnet/infer", json=request_json)
    assert r.status_code == 400, r.text
    assert field in r.json()["field"] and rule in r.json()["error"].lower(), r.text


def test_v2_infer_checks_the_points(client):
    events = relative_points(W["t"], W["x"], W["y"], N)[None]
    bad = events.copy()
    bad[0, 3, 0] = 240
    body = {
        "inputs": [{"name": "events", "datatype": "FP32", "shape": [1, N, 3], "data": bad.ravel().tolist()}]
    }
    r = client.post("/v2/models/pepnet/infer", json=body)
    assert r.status_code == 400 and "[0, 240)" in r.json()["error"]
    body["inputs"][0]["data"] = events.ravel().tolist()
    r = client.post("/v2/models/pepnet/infer", json=body)
    metadata = client.get("/v2/models/pepnet").json()["outputs"]
    # the answer lists the outputs as the model metadata does: the model-file contract's order
    assert r.status_code == 200 and [o["name"] for o in r.json()["outputs"]] == list(OUTPUTS)
    assert [o["name"] for o in metadata] == list(OUTPUTS)


def test_still_serving_after_all_the_bad_input(client):
    r = client.post("/v1/poses", json=window_json(W))
    assert r.status_code == 200 and len(r.json()["poses"]) == 1


def test_polarity_is_optional(client):
    w = window_json(W)
    del w["p"]
    with_p = client.post("/v1/poses", json=window_json(W)).json()["poses"][0]
    without = client.post("/v1/poses", json=w).json()["poses"][0]
    np.testing.assert_allclose(pose_array(with_p), pose_array(without), atol=1e-5)
