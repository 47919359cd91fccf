"""The KServe / Open Inference Protocol v2 over gRPC on the gRPC port: `inference.GRPCInferenceService`
(ServerLive, ServerReady, ModelReady, ServerMetadata, ModelMetadata, ModelInfer), so that standard
clients (tritonclient.grpc, KServe's) work unchanged. The REST half is server/oip.py.

ModelInfer takes the model's own input, `events` FP32 [B, N, 3] (windows already sampled to N by
the shared rule, t relative to each window's first event), either as `raw_input_contents`
(little-endian bytes, what tritonclient sends) or as typed `contents.fp32_contents`, and answers the
three outputs in the same form: raw bytes for a raw request, typed contents for a typed one. It
shares the batcher, the limits (windows per request, memory budget, message size, deadline) and the
core (server/core.py: token, request ids, metrics, access line, error statuses) with every door.
The readiness methods are open like health when PEPNET_AUTH_OPEN_HEALTH is true.

The messages live in a descriptor pool of their own (server/kserve_gen.py); `reflection_pool`
gives reflection one pool with them and the default pool's services.
"""

from __future__ import annotations

import functools
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt
from google.protobuf import descriptor_pb2, descriptor_pool

from pepnet import __version__
from pepnet.export.metadata import INPUT, OUTPUTS
from pepnet.server import kserve_predict_v2_pb2 as kpb
from pepnet.server.core import Call, ServeError, invalid
from pepnet.server.engine import Engine, State, wait_all
from pepnet.server.grpc_calls import lenient, refuse_malformed, unary
from pepnet.server.model import output_tensors
from pepnet.server.validation import Limits, require_model, tensor_events

SERVICE = kpb.DESCRIPTOR.services_by_name["GRPCInferenceService"].full_name  # inference.GRPCInferenceService
VERSION = "1"  # the one version of the served model (as over REST)
HEALTH_METHODS = {f"/{SERVICE}/{m}" for m in ("ServerLive", "ServerReady", "ModelReady")}


def parse_infer(request: kpb.ModelInferRequest, limits: Limits) -> tuple[npt.NDArray[np.float32], bool]:
    """The events [B, N, 3] of a ModelInferRequest, checked like every other door's windows, and
    whether they came as raw bytes."""
    raw = len(request.raw_input_contents) > 0
    tensor = request.inputs[0] if request.inputs else kpb.ModelInferRequest.InferInputTensor()
    where = f"inputs[{INPUT}]"

    def values(count: int) -> npt.NDArray[np.float32]:
        if raw and tensor.HasField("contents"):
            raise invalid(
                f"{where}.contents", "give the tensor as raw_input_contents or as contents, not both"
            )
        if raw:
            if len(request.raw_input_contents) != 1:
                raise invalid(
                    "raw_input_contents",
                    f"must hold one entry per input (1), got {len(request.raw_input_contents)}",
                )
            data = request.raw_input_contents[0]
            if len(data) != count * 4:
                raise invalid("raw_input_contents[0]", f"must be {count * 4} bytes (FP32), got {len(data)}")
            return np.frombuffer(data, dtype="<f4")
        others = [f.name for f, _ in tensor.contents.ListFields() if f.name != "fp32_contents"]
        if others:
            raise invalid(f"{where}.contents.{others[0]}", "an FP32 tensor's values go in fp32_contents only")
        typed = tensor.contents.fp32_contents
        if len(typed) != count:
            raise invalid(
                f"{where}.contents.fp32_contents", f"holds {len(typed)} numbers, the shape needs {count}"
            )
        return np.asarray(typed, dtype=np.float32)

    names = [t.name for t in request.inputs]
    return tensor_events(names, tensor.datatype, list(tensor.shape), limits, values), raw


def infer_response(
    request: kpb.ModelInferRequest, name: str, outputs: dict[str, npt.NDArray[np.float32]], raw: bool
) -> kpb.ModelInferResponse:
    wanted = [o.name for o in request.outputs] or list(outputs)
    response = kpb.ModelInferResponse(model_name=name, model_version=VERSION, id=request.id)
    for want in wanted:
        if want not in outputs:
            raise invalid("outputs", f"no output {want!r}; the outputs are {list(outputs)}")
        value = outputs[want]
        tensor = response.outputs.add(name=want, datatype="FP32", shape=list(value.shape))
        if raw:
            response.raw_output_contents.append(value.astype("<f4").tobytes())
        else:
            tensor.contents.fp32_contents.extend(value.ravel().tolist())
    return response


class KServeServicer:
    """The six methods, each one call of the core."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.name = engine.settings.model_name

    def _model(self, name: str, version: str) -> None:
        require_model(name or None, self.name)
        if not name:
            raise invalid("name", f"must name the model ({self.name!r})")
        if version not in ("", VERSION):
            raise ServeError(
                "unknown_model",
                f"model: no version {version!r} of {self.name!r}; versions: [{VERSION!r}]",
                "version",
            )

    def _ready(self) -> bool:
        return self.engine.state is State.READY

    async def ServerLive(self, request: Any, context: grpc.aio.ServicerContext) -> kpb.ServerLiveResponse:
        async def work(call: Call) -> kpb.ServerLiveResponse:
            return kpb.ServerLiveResponse(live=True)

        return await unary(self.engine.core, "ServerLive", context, work)

    async def ServerReady(self, request: Any, context: grpc.aio.ServicerContext) -> kpb.ServerReadyResponse:
        async def work(call: Call) -> kpb.ServerReadyResponse:
            return kpb.ServerReadyResponse(ready=self._ready())

        return await unary(self.engine.core, "ServerReady", context, work)

    async def ModelReady(self, request: Any, context: grpc.aio.ServicerContext) -> kpb.ModelReadyResponse:
        async def work(call: Call) -> kpb.ModelReadyResponse:
            refuse_malformed(request)
            self._model(request.name, request.version)
            return kpb.ModelReadyResponse(ready=self._ready())

        return await unary(self.engine.core, "ModelReady", context, work)

    async def ServerMetadata(
        self, request: Any, context: grpc.aio.ServicerContext
    ) -> kpb.ServerMetadataResponse:
        async def work(call: Call) -> kpb.ServerMetadataResponse:
            return kpb.ServerMetadataResponse(name="pepnet", version=__version__, extensions=[])

        return await unary(self.engine.core, "ServerMetadata", context, work)

    async def ModelMetadata(
        self, request: Any, context: grpc.aio.ServicerContext
    ) -> kpb.ModelMetadataResponse:
        async def work(call: Call) -> kpb.ModelMetadataResponse:
            refuse_malformed(request)
            self._model(request.name, request.version)
            tensor = kpb.ModelMetadataResponse.TensorMetadata
            n = self.engine.limits.num_points
            return kpb.ModelMetadataResponse(
                name=self.name,
                versions=[VERSION],
                platform="onnxruntime_onnx",
                inputs=[tensor(name=INPUT, datatype="FP32", shape=[-1, n, 3])],
                outputs=[tensor(name=k, datatype="FP32", shape=[-1, w]) for k, w in OUTPUTS.items()],
            )

        return await unary(self.engine.core, "ModelMetadata", context, work)

    async def ModelInfer(self, request: Any, context: grpc.aio.ServicerContext) -> kpb.ModelInferResponse:
        engine = self.engine

        async def work(call: Call) -> kpb.ModelInferResponse:
            refuse_malformed(request)
            size = request.ByteSize()
            with engine.budget.holding(size):
                self._model(request.model_name, request.model_version)
                events, raw = await engine.decode(
                    size, functools.partial(parse_infer, request, engine.limits)
                )
                deadline = engine.deadline(context.time_remaining())
                results = await wait_all(engine.submit_points(list(events), deadline), deadline)
            call.windows = len(results)
            outputs = output_tensors(results)
            return infer_response(request, self.name, outputs, raw)

        return await unary(self.engine.core, "ModelInfer", context, work)


def handlers(engine: Engine) -> grpc.GenericRpcHandler:
    """The service's method handlers, from its descriptor, with lenient request parsing."""
    servicer = KServeServicer(engine)
    methods, limit = {}, engine.settings.grpc_max_message_bytes
    for method in kpb.DESCRIPTOR.services_by_name["GRPCInferenceService"].methods:
        response_type = getattr(kpb, method.output_type.name)
        methods[method.name] = grpc.unary_unary_rpc_method_handler(
            getattr(servicer, method.name),
            request_deserializer=lenient(getattr(kpb, method.input_type.name), limit),
            response_serializer=response_type.SerializeToString,
        )
    return grpc.method_handlers_generic_handler(SERVICE, methods)


def reflection_pool(services: list[str]) -> descriptor_pool.DescriptorPool:
    """One pool for reflection: the files of `services` from protobuf's default pool (with their
    imports) and this service's file from its own pool."""
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()

    def add(file: Any) -> None:
        if file.name in added:
            return
        for dependency in file.dependencies:
            add(dependency)
        proto = descriptor_pb2.FileDescriptorProto()
        file.CopyToProto(proto)
        pool.Add(proto)
        added.add(file.name)

    default = descriptor_pool.Default()
    for name in services:
        add(kpb.DESCRIPTOR if name == SERVICE else default.FindServiceByName(name).file)
    return pool
