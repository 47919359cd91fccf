"""What every gRPC service of the server (pepnet.v1.PoseService, KServe's GRPCInferenceService)
shares around the core: starting a call from its metadata, a unary call with the core's catch-all
and status mapping, and lenient request parsing.

    async def Predict(self, request, context):
        async def work(call: Call) -> pb.PredictResponse:
            refuse_malformed(request)
            ...
        return await unary(engine.core, "Predict", context, work)

    grpc.unary_unary_rpc_method_handler(method, request_deserializer=lenient(pb.PredictRequest, limit), ...)
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import grpc
from google.protobuf.message import DecodeError

from pepnet.server.core import Call, Core, ServeError

Reply = TypeVar("Reply")


async def start(core: Core, method: str, context: grpc.aio.ServicerContext) -> Call:
    """The core's call for this RPC, its request id sent back in the initial metadata."""
    metadata = {k: v for k, v in context.invocation_metadata() or () if isinstance(v, str)}
    call = core.start("grpc", method, metadata.get("x-request-id"))
    await context.send_initial_metadata((("x-request-id", call.request_id),))
    return call


async def unary(
    core: Core, method: str, context: grpc.aio.ServicerContext, work: Callable[[Call], Awaitable[Reply]]
) -> Reply:
    """Run `work` as one call: a ServeError or any other exception ends it with its status, its
    message and the reason (and field) in the trailers; every outcome is counted and logged."""
    call = await start(core, method, context)
    try:
        reply = await work(call)
    except asyncio.CancelledError:
        call.finish("CANCELLED")
        raise
    except Exception as exc:
        err = call.fail(exc)
        call.finish(err.grpc_status.name)
        await context.abort(err.grpc_status, err.message, err.trailers())
    call.finish("OK")
    return reply


class Malformed:
    """What a message that does not parse, or is over the limit, becomes, so that the handler
    answers with our status and reason (gRPC itself would answer INTERNAL without a reason)."""

    def __init__(self, error: ServeError, size: int):
        self.error, self.size = error, size  # size: the bytes read, which its error answer stands for


def receive_limit(limit: int) -> int:
    """grpc's own limit on a received message: twice ours, so that a message a little over ours is
    refused here, with our reason. grpc refuses bigger ones from their length prefix, without
    reading them (RESOURCE_EXHAUSTED, no pepnet-reason)."""
    return 2 * limit


def lenient(request_type: Any, limit: int) -> Callable[[bytes], Any]:
    """A request deserializer that turns a message over `limit` bytes, or one that does not parse,
    into a Malformed."""
    name = request_type.DESCRIPTOR.full_name

    def parse(raw: bytes) -> Any:
        if len(raw) > limit:
            return Malformed(
                ServeError(
                    "too_large", f"message: {len(raw)} bytes is over the limit of {limit} bytes", "message"
                ),
                len(raw),
            )
        try:
            return request_type.FromString(raw)
        except DecodeError as err:
            error = ServeError("malformed", f"message: not a serialized {name} ({err})", "message")
            return Malformed(error, len(raw))

    return parse


def refuse_malformed(request: object) -> None:
    if isinstance(request, Malformed):
        raise request.error
