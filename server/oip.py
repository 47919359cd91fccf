"""The KServe / Triton Open Inference Protocol v2 over REST, so that standard inference clients
(tritonclient.http, KServe's) work unchanged.

`POST /v2/models/{name}/infer` takes the model's own input, `events` FP32 [B, N, 3]
(windows already sampled to N by the shared rule, t relative to each window's
first event), as JSON `data` or in the binary tensor extension, and answers the
three outputs. It shares the batcher with every other route.
"""

from __future__ import annotations

import functools
import itertools
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import Strict, TypeAdapter, ValidationError

from pepnet import __version__
from pepnet.export.metadata import INPUT, OUTPUTS
from pepnet.server.core import invalid
from pepnet.server.engine import Engine, State, wait_all
from pepnet.server.httputil import BodyReader, byte_count, json_response, parse_json, unless_disconnected
from pepnet.server.model import output_tensors
from pepnet.server.schemas import InferRequest, OutputWanted
from pepnet.server.validation import Limits, describe, require_model, tensor_events, validation_error

VERSION = "1"
BINARY_HEADER = "inference-header-content-length"


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    """The binary tensor extension: a JSON header of the declared length, then raw tensor bytes."""
    if header_length is None:
        return body, b""
    n = byte_count(header_length)
    if n is None or n > len(body):
        raise invalid(
            "Inference-Header-Content-Length",
            f"must be a byte count <= the body's {len(body)}, got {describe(header_length)}",
        )
    return body[:n], body[n:]


FP32_MAX = float(np.finfo(np.float32).max)
NUMBERS = TypeAdapter(list[Annotated[float, Strict()]])  # JSON numbers; not strings or booleans


def json_values(data: list[Any] | None, count: int) -> npt.NDArray[np.float32]:
    """An FP32 tensor's JSON `data`, flat or nested, as `count` float32 numbers."""
    field = f"inputs[{INPUT}].data"
    if data is None:
        raise invalid(field, "required (or binary_data_size with the binary tensor extension)")
    while data and all(isinstance(v, list) for v in data):  # nested: row-major, flattened
        data = list(itertools.chain.from_iterable(data))
    try:
        values = np.asarray(NUMBERS.validate_python(data), dtype=np.float64)
    except ValidationError as err:
        raise validation_error(err, field) from None
    if values.size != count:
        raise invalid(field, f"holds {values.size} numbers, the shape needs {count}")
    big = np.abs(values) > FP32_MAX  # would be infinities as float32 (NaN is caught by check_points)
    if big.any():
        i = int(np.argmax(big))
        raise invalid(
            field, f"must be within the FP32 range (+-{FP32_MAX:.7g}), got {values[i]:g} at index {i}"
        )
    return values.astype(np.float32)


def parse_infer(body: bytes, header_length: str | None, limits: Limits) -> tuple[InferRequest, np.ndarray]:
    head, binary = _split_body(body, header_length)
    try:
        request = InferRequest.model_validate(parse_json(head))
    except ValidationError as err:
        raise validation_error(err) from None
    tensor = request.inputs[0]
    size = tensor.parameters.binary_data_size

    def values(count: int) -> npt.NDArray[np.float32]:
        if size is None:
            return json_values(tensor.data, count)
        if size != count * 4 or len(binary) != size:
            raise invalid(
                f"inputs[{INPUT}].parameters.binary_data_size",
                f"must be {count * 4} bytes (FP32 {tensor.shape}) and match the bytes sent ({len(binary)})",
            )
        return np.frombuffer(binary, dtype="<f4")

    events = tensor_events([t.name for t in request.inputs], tensor.datatype, tensor.shape, limits, values)
    # the request without its data (now `events`): what a parser process sends back stays small
    return request.model_copy(update={"inputs": []}), events


def infer_response(request: InferRequest, name: str, outputs: dict[str, np.ndarray]) -> Response:
    wanted = request.outputs or [OutputWanted(name=k) for k in outputs]
    binary_default = bool(request.parameters.binary_data_output)
    header: dict[str, Any] = {"model_name": name, "model_version": VERSION, "outputs": []}
    if request.id is not None:
        header["id"] = request.id
    chunks = []
    for want in wanted:
        if want.name not in outputs:
            raise invalid("outputs", f"no output {want.name!r}; the outputs are {list(outputs)}")
        value = outputs[want.name]
        out: dict[str, Any] = {"name": want.name, "datatype": "FP32", "shape": list(value.shape)}
        binary = want.parameters.binary_data
        if binary_default if binary is None else binary:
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

    @router.api_route("/health/live", methods=["GET", "HEAD"], summary="200 while the process runs")
    async def live() -> Response:
        return json_response({"live": True})

    @router.api_route(
        "/health/ready",
        methods=["GET", "HEAD"],
        summary="200 when the model is loaded and warm and the server is not draining",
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

    @router.api_route(
        "/models/{model}/ready", methods=["GET", "HEAD"], summary="200 when the model can answer"
    )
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
