"""KServe v2 over gRPC (server/kserve.py) against a real server on loopback, spoken to by the standard
client, tritonclient.grpc, unchanged; by reflection alone, as grpcurl does; and by raw bytes."""

from __future__ import annotations

import filecmp

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tg
from google.protobuf import message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from server_support import N, ServerThread, direct, metric, real_windows
from tritonclient.grpc import service_pb2, service_pb2_grpc
from tritonclient.utils import InferenceServerException

from pepnet.events import relative_points
from pepnet.export.metadata import OUTPUTS as CONTRACT
from pepnet.server import kserve, kserve_gen

OUTPUTS = ["translation", "quaternion", "euler"]  # the order server_support.direct() gives a pose in
MAX_WINDOWS = 8


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=MAX_WINDOWS)
    yield s
    s.stop()


@pytest.fixture
def client(server):
    c = tg.InferenceServerClient(server.target)
    yield c
    c.close()


def events_of(windows: list[dict[str, np.ndarray]]) -> np.ndarray:
    return np.stack([relative_points(w["t"], w["x"], w["y"], N) for w in windows])


def infer(client: tg.InferenceServerClient, events: np.ndarray, **kwargs) -> np.ndarray:
    tensor = tg.InferInput("events", list(events.shape), "FP32")
    tensor.set_data_from_numpy(events.astype(np.float32))
    result = client.infer("pepnet", [tensor], outputs=[tg.InferRequestedOutput(k) for k in OUTPUTS], **kwargs)
    return np.concatenate([result.as_numpy(k) for k in OUTPUTS], axis=1)


def refusal(call) -> InferenceServerException:
    with pytest.raises(InferenceServerException) as caught:
        call()
    return caught.value


def test_the_committed_messages_are_generated_from_the_proto(tmp_path):
    written = kserve_gen.generate(tmp_path)
    assert {p.name for p in written} == {"kserve_predict_v2_pb2.py", "kserve_predict_v2_pb2.pyi"}
    for path in written:
        assert filecmp.cmp(path, kserve_gen.HERE / path.name, shallow=False), f"{path.name}: run kserve_gen"


def test_tritonclient_grpc_health_metadata_and_infer_equal_onnxruntime(server, client):
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("pepnet") and client.is_model_ready("pepnet", "1")
    meta = client.get_server_metadata(as_json=True)
    assert meta["name"] == "pepnet" and meta["version"]
    model = client.get_model_metadata("pepnet", as_json=True)
    assert model["inputs"] == [{"name": "events", "datatype": "FP32", "shape": ["-1", str(N), "3"]}]
    assert [o["name"] for o in model["outputs"]] == list(CONTRACT) and model["versions"] == ["1"]

    windows = real_windows()[:4]
    before = metric(
        httpx.get(f"{server.url}/metrics").text, "pepnet_windows_total", door="grpc", route="ModelInfer"
    )
    np.testing.assert_allclose(infer(client, events_of(windows)), direct(windows), atol=1e-5)
    after = metric(
        httpx.get(f"{server.url}/metrics").text, "pepnet_windows_total", door="grpc", route="ModelInfer"
    )
    assert after - before == 4  # through the shared batcher and the core's metrics

    tensor = tg.InferInput("events", [1, N, 3], "FP32")
    tensor.set_data_from_numpy(events_of(windows[:1]))
    result = client.infer("pepnet", [tensor], outputs=[tg.InferRequestedOutput("euler")], request_id="q-7")
    assert result.get_response().id == "q-7" and [o.name for o in result.get_response().outputs] == ["euler"]
    np.testing.assert_allclose(result.as_numpy("euler"), direct(windows[:1])[:, 7:], atol=1e-5)


def test_typed_contents_in_typed_contents_out(server):
    """A request with `contents.fp32_contents` instead of raw bytes (what a JSON client sends)."""
    windows = real_windows()[:2]
    events = events_of(windows)
    request = service_pb2.ModelInferRequest(model_name="pepnet")
    tensor = request.inputs.add(name="events", datatype="FP32", shape=list(events.shape))
    tensor.contents.fp32_contents.extend(events.ravel().tolist())
    with grpc.insecure_channel(server.target) as channel:
        reply = service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=30)
    assert not reply.raw_output_contents
    assert [o.name for o in reply.outputs] == list(CONTRACT)  # the order the model metadata lists
    by_name = {o.name: np.array(o.contents.fp32_contents).reshape(list(o.shape)) for o in reply.outputs}
    got = np.concatenate([by_name[k] for k in OUTPUTS], axis=1)
    np.testing.assert_allclose(got, direct(windows), atol=1e-5)


def test_reflection_describes_the_service_as_grpcurl_sees_it(server):
    """Only what reflection tells: the service, its methods, and a request built from that alone."""
    with grpc.insecure_channel(server.target) as channel:
        db = ProtoReflectionDescriptorDatabase(channel)
        assert {"inference.GRPCInferenceService", "pepnet.v1.PoseService", "grpc.health.v1.Health"} <= set(
            db.get_services()
        )
        from google.protobuf.descriptor_pool import DescriptorPool

        pool = DescriptorPool(db)
        service = pool.FindServiceByName("inference.GRPCInferenceService")
        assert [m.name for m in service.methods] == [
            "ServerLive", "ServerReady", "ModelReady", "ServerMetadata", "ModelMetadata", "ModelInfer",
        ]  # fmt: skip
        ready_type = message_factory.GetMessageClass(
            pool.FindMessageTypeByName("inference.ModelReadyRequest")
        )
        answer_type = message_factory.GetMessageClass(
            pool.FindMessageTypeByName("inference.ModelReadyResponse")
        )
        call = channel.unary_unary(
            "/inference.GRPCInferenceService/ModelReady",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=answer_type.FromString,
        )
        assert call(ready_type(name="pepnet"), timeout=10).ready


def test_errors_name_the_field_and_the_rule(server, client):
    events = events_of(real_windows()[:1])

    err = refusal(lambda: client.is_model_ready("other"))
    assert err.status() == "StatusCode.NOT_FOUND" and "'other'" in err.message()
    err = refusal(lambda: client.get_model_metadata("pepnet", "7"))
    assert err.status() == "StatusCode.NOT_FOUND" and "version '7'" in err.message()

    tensor = tg.InferInput("events", [1, N, 2], "FP32")
    tensor.set_data_from_numpy(events[..., :2].copy())
    err = refusal(lambda: client.infer("pepnet", [tensor]))
    assert err.status() == "StatusCode.INVALID_ARGUMENT" and "inputs[events].shape" in err.message()

    tensor = tg.InferInput("events", [1, N, 3], "FP64")
    tensor.set_data_from_numpy(events.astype(np.float64))
    err = refusal(lambda: client.infer("pepnet", [tensor]))
    assert err.status() == "StatusCode.INVALID_ARGUMENT" and "must be FP32" in err.message()

    bad = events.copy()
    bad[0, 5, 0] = 1000.0  # x outside the sensor
    err = refusal(lambda: infer(client, bad))
    assert err.status() == "StatusCode.INVALID_ARGUMENT" and "x (column 0)" in err.message()

    many = np.repeat(events, MAX_WINDOWS + 1, axis=0)
    err = refusal(lambda: infer(client, many))
    assert err.status() == "StatusCode.INVALID_ARGUMENT" and f"at most {MAX_WINDOWS} windows" in err.message()

    tensor = tg.InferInput("events", [1, N, 3], "FP32")
    tensor.set_data_from_numpy(events)
    err = refusal(lambda: client.infer("pepnet", [tensor], outputs=[tg.InferRequestedOutput("pose")]))
    assert err.status() == "StatusCode.INVALID_ARGUMENT" and "no output 'pose'" in err.message()

    request = service_pb2.ModelInferRequest(model_name="pepnet", raw_input_contents=[events.tobytes()])
    both = request.inputs.add(name="events", datatype="FP32", shape=[1, N, 3])
    both.contents.fp32_contents.append(1.0)
    with grpc.insecure_channel(server.target) as channel:
        stub = service_pb2_grpc.GRPCInferenceServiceStub(channel)
        with pytest.raises(grpc.RpcError) as caught:
            stub.ModelInfer(request, timeout=10)
        assert (
            caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "not both" in caught.value.details()
        )
        trailers = dict(caught.value.trailing_metadata())
        assert (
            trailers["pepnet-reason"] == "invalid_argument"
            and trailers["pepnet-field"] == "inputs[events].contents"
        )

        raw = channel.unary_unary("/inference.GRPCInferenceService/ModelInfer")
        with pytest.raises(grpc.RpcError) as caught:
            raw(b"\xff\xff\xff", timeout=10)
        assert caught.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "not a serialized inference.ModelInferRequest" in caught.value.details()
    assert client.is_server_ready()  # and it keeps serving


def test_token_guards_inference_and_leaves_readiness_open():
    s = ServerThread(auth_token="kserve-token")
    try:
        client = tg.InferenceServerClient(s.target)
        assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("pepnet")
        err = refusal(lambda: client.get_model_metadata("pepnet"))
        assert err.status() == "StatusCode.UNAUTHENTICATED"
        events = events_of(real_windows()[:1])
        err = refusal(lambda: infer(client, events))
        assert err.status() == "StatusCode.UNAUTHENTICATED"
        got = infer(client, events, headers={"authorization": "Bearer kserve-token"})
        np.testing.assert_allclose(got, direct(real_windows()[:1]), atol=1e-5)
        client.close()
    finally:
        s.stop()


def test_not_ready_while_loading():
    s = ServerThread(load=False)
    try:
        client = tg.InferenceServerClient(s.target)
        assert (
            client.is_server_live() and not client.is_server_ready() and not client.is_model_ready("pepnet")
        )
        err = refusal(lambda: infer(client, events_of(real_windows()[:1])))
        assert err.status() == "StatusCode.UNAVAILABLE"
        client.close()
    finally:
        s.stop()


def test_the_door_is_on_the_grpc_port_beside_pose_service():
    assert kserve.SERVICE == "inference.GRPCInferenceService"
    assert "/inference.GRPCInferenceService/ModelInfer" not in kserve.HEALTH_METHODS
