"""The KServe / Triton Open Inference Protocol v2 over REST, so that standard inference clients
(tritonclient.http, KServe's) work unchanged.

`POST /v2/models/{name}/infer` takes the model's own input, `events` FP32 [B, N, 3]
(windows already sampled to N by the shared rule, t relative to each window's
first event), as JSON `data` or in the binary tensor extension, and answers the
three outputs. It shares the batcher with every other route.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError

from pepnet import __version__
from pepnet.export.metadata import INPUT, OUTPUTS
from pepnet.server.batcher import output_tensors
from pepnet.server.core import ServeError, invalid
from pepnet.server.engine import Engine, State, wait_all
from pepnet.server.httputil import BodyReader, json_response, unless_disconnected
from pepnet.server.schemas import InferRequest, OutputWanted
from pepnet.server.validation import Limits, check_count, check_points, require_model

VERSION = "1"
BINARY_HEADER = "inference-header-content-length"


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    """The binary tensor extension: a JSON header of the declared length, then raw tensor bytes."""
    if header_length is None:
        return body, b""
    if not header_length.isdigit() or int(header_length) > len(body):
        raise invalid("Inference-Header-Content-Length", f"must be a byte count <= the body's {len(body)}")
    n = int(header_length)
    return body[:n], body[n:]


def parse_infer(body: bytes, header_length: str | None, limits: Limits) -> tuple[InferRequest, np.ndarray]:
    head, binary = _split_body(body, header_length)
    try:
        request = InferRequest.model_validate_json(head)
    except ValidationError as err:
        first = err.errors()[0]
        kind = "malformed" if first["type"] == "json_invalid" else "invalid_argument"
        field = ".".join(str(p) for p in first["loc"]) or "body"
        raise ServeError(kind, f"{field}: {first['msg']}", field) from None
    if [t.name for t in request.inputs] != [INPUT]:
        raise invalid(
            "inputs", f"must be exactly one tensor named {INPUT!r}, got {[t.name for t in request.inputs]}"
        )
    tensor = request.inputs[0]
    if tensor.datatype != "FP32":
        raise invalid(f"inputs[{INPUT}].datatype", f"must be FP32, got {tensor.datatype!r}")
    shape, n = tensor.shape, limits.num_points
    if len(shape) != 3 or shape[1:] != [n, 3] or shape[0] < 0:
        raise invalid(f"inputs[{INPUT}].shape", f"must be [B, {n}, 3], got {shape}")
    check_count(shape[0], limits, f"inputs[{INPUT}].shape[0]")
    count = math.prod(shape)
    size = tensor.parameters.get("binary_data_size")
    if size is not None:
        if size != count * 4 or len(binary) != size:
            raise invalid(
                f"inputs[{INPUT}].parameters.binary_data_size",
                f"must be {count * 4} bytes (FP32 {shape}) and match the bytes sent ({len(binary)})",
            )
        events = np.frombuffer(binary, dtype="<f4").reshape(shape)
    else:
        try:
            events = np.asarray(tensor.data, dtype=np.float32)
        except (ValueError, TypeError):
            raise invalid(f"inputs[{INPUT}].data", "must be a (nested) list of numbers") from None
        if events.size != count:
            raise invalid(
                f"inputs[{INPUT}].data", f"holds {events.size} numbers, shape {shape} needs {count}"
            )
        events = events.reshape(shape)
    check_points(events, limits)
    # the request without its data (now `events`): what a parser process sends back stays small
    return request.model_copy(update={"inputs": []}), np.ascontiguousarray(events)


def infer_response(request: InferRequest, name: str, outputs: dict[str, np.ndarray]) -> Response:
    wanted = request.outputs or [OutputWanted(name=k) for k in outputs]
    binary_default = bool(request.parameters.get("binary_data_output", False))
    header: dict[str, Any] = {"model_name": name, "model_version": VERSION, "outputs": []}
    if request.id is not None:
        header["id"] = request.id
    chunks = []
    for want in wanted:
        if want.name not in outputs:
            raise invalid("outputs", f"no output {want.name!r}; the outputs are {list(outputs)}")
        value = outputs[want.name]
        out: dict[str, Any] = {"name": want.name, "datatype": "FP32", "shape": list(value.shape)}
        if want.parameters.get("binary_data", binary_default):
            raw = value.astype("<f4").tobytes()
            out["parameters"] = {"binary_data_size": len(raw)}
            chunks.append(raw)
        else:
            out["data"] = value.ravel().tolist()
        header["outputs"].append(out)
    head = orjson.dumps(header)
    if not chunks:
        return Response(head, media_type="application/json")
    return Response(
        head + b"".join(chunks),
        media_type="application/octet-stream",
        headers={"Inference-Header-Content-Length": str(len(head))},
    )


def oip_router(engine: Engine, bodies: BodyReader) -> APIRouter:
    router = APIRouter(prefix="/v2", tags=["Open Inference Protocol v2"])
    settings = engine.settings
    name = settings.model_name

    def ready() -> Response:
        ok = engine.state is State.READY
        return json_response({"ready": ok}, 200 if ok else 503)

    @router.get("", summary="Server metadata")
    async def server_metadata() -> Response:
        return json_response({"name": "pepnet", "version": __version__, "extensions": ["binary_tensor_data"]})

    @router.get("/health/live", summary="200 while the process runs")
    async def live() -> Response:
        return json_response({"live": True})

    @router.get(
        "/health/ready", summary="200 when the model is loaded and warm and the server is not draining"
    )
    async def server_ready() -> Response:
        return ready()

    @router.get("/models/{model}", summary="Model metadata")
    async def model_metadata(model: str) -> Response:
        require_model(model, name)
        n = engine.limits.num_points
        return json_response(
            {
                "name": name,
                "versions": [VERSION],
                "platform": "onnxruntime_onnx",
                "inputs": [{"name": INPUT, "datatype": "FP32", "shape": [-1, n, 3]}],
                "outputs": [{"name": k, "datatype": "FP32", "shape": [-1, w]} for k, w in OUTPUTS.items()],
            }
        )

    @router.get("/models/{model}/ready", summary="200 when the model can answer")
    async def model_ready(model: str) -> Response:
        require_model(model, name)
        return ready()

    @router.post("/models/{model}/infer", summary="Inference on `events` FP32 [B, N, 3]")
    async def infer(model: str, request: Request) -> Response:
        require_model(model, name)
        async with bodies.read(request) as body:
            header = request.headers.get(BINARY_HEADER)
            job = functools.partial(parse_infer, body, header, engine.limits)
            parsed, events = await engine.decode(len(body), job, json_body=header is None)
            deadline = engine.deadline(None)
            waiting = wait_all(engine.submit_points(list(events), deadline), deadline)
            results = await unless_disconnected(request, waiting)
        request.state.call.windows = len(results)
        outputs = output_tensors(results)
        return infer_response(parsed, name, outputs)

    return router
