"""The gRPC front door (grpc.aio): PoseService, grpc.health.v1, reflection, bearer token.

StreamPoses reads a stream's next window only while the stream's answers not yet
written number fewer than `stream_max_in_flight`, hold less than its share of
the memory budget (every window read counts, refused ones too, until its answer
is written), and fewer than READY_MAX of them are ready and waiting to be
written; and while the streams' part of the batcher's queue has room. An answer
waits to be written when the client does not read: its HTTP/2 flow-control
window is full. So a client that stops reading poses stops the server reading
its windows (flow control then pushes back on it), and its windows take no more
of the budget, the queue or the batches; until then it takes its turn in the
batches like any other client (the batcher fills them in turns, one window per
stream). When the server drains, each stream stops reading, answers
every window it has read (those the grace period cuts off with `not_ready`),
and ends with UNAVAILABLE and the count.
"""

from __future__ import annotations

import asyncio
import functools
import logging
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from pepnet.server import kserve, wire
from pepnet.server.core import Call, PortError, ServeError, unauthenticated
from pepnet.server.engine import Engine, State, wait_all
from pepnet.server.grpc_calls import Malformed, lenient, receive_limit, refuse_malformed, start, unary
from pepnet.server.model import Result
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet.server.settings import ServerSettings
from pepnet.server.smoothing import stream_filter
from pepnet.server.validation import require_model

log = logging.getLogger("pepnet.server")
SERVICE = pb.DESCRIPTOR.services_by_name["PoseService"].full_name
READY_MAX = 2  # answers ready and not written at which a stream stops reading: its client is behind
HEALTH_METHODS = {
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
    "/grpc.health.v1.Health/List",
}


# after the grace period, the time streams have to write their last answers and their status
# before grpc cancels what is left (the drain's `server.stop` waits this much longer)
WRITE_MARGIN_S = 1.0


def cutoff_s(settings: ServerSettings) -> float:
    """When, after the drain starts, streams answer their windows still computing with `not_ready`:
    at the end of the grace period."""
    return settings.shutdown_delay_s + settings.grace_period_s


class PoseServicer(pb_grpc.PoseServiceServicer):
    def __init__(self, engine: Engine):
        self.engine = engine
        self.streams: set[_Stream] = set()  # StreamPoses calls open
        engine.watchers.append(self._follow)

    async def _follow(self, state: State) -> None:
        if state is State.DRAINING:
            asyncio.get_running_loop().call_later(cutoff_s(self.engine.settings), self._cut_off)

    def _cut_off(self) -> None:
        for stream in self.streams:
            stream.cut_off()

    async def Predict(
        self, request: pb.PredictRequest, context: grpc.aio.ServicerContext
    ) -> pb.PredictResponse:
        engine = self.engine

        async def work(call: Call) -> pb.PredictResponse:
            refuse_malformed(request)
            with engine.budget.holding(request.ByteSize()):
                require_model(request.model, engine.settings.model_name)
                windows = wire.windows_from_request(request, engine.limits)
                results = await engine.predict(windows, engine.deadline(context.time_remaining()))
            call.windows = len(windows)
            return wire.predict_response(windows, results, engine.settings.model_name)

        return await unary(engine.core, "Predict", context, work)

    async def GetModelInfo(
        self, request: pb.GetModelInfoRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelInfo:
        async def work(call: Call) -> pb.ModelInfo:
            refuse_malformed(request)
            return pb.ModelInfo(**self.engine.info())

        return await unary(self.engine.core, "GetModelInfo", context, work)

    async def StreamPoses(
        self, request_iterator: AsyncIterator[pb.StreamPosesRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamPosesResponse]:
        call = await start(self.engine.core, "StreamPoses", context)
        s, m = self.engine.settings, self.engine.metrics
        if len(self.streams) >= s.grpc_max_streams:
            err = call.fail(
                ServeError(
                    "too_many_streams", f"server: all {s.grpc_max_streams} streams are open; retry later"
                )
            )
            call.finish(err.grpc_status.name)
            await context.abort(err.grpc_status, err.message, err.trailers())
        try:  # the poses smoothed over time, when the metadata asks (pepnet.server.smoothing)
            smooth = stream_filter(context.invocation_metadata())
        except ServeError as exc:
            err = call.fail(exc)
            call.finish(err.grpc_status.name)
            await context.abort(err.grpc_status, err.message, err.trailers())
        stream = _Stream(self.engine, call, request_iterator, context)
        self.streams.add(stream)
        m.open_streams.inc()
        failed: ServeError | None = None
        status = "OK"
        try:
            async for response in stream.responses():
                yield smooth(response)
            if stream.drained:
                status = "UNAVAILABLE"
                context.set_code(grpc.StatusCode.UNAVAILABLE)
                context.set_details(stream.drain_details())
        except asyncio.CancelledError:
            status = "CANCELLED"
            raise
        except Exception as exc:
            failed = call.fail(exc)
            status = failed.grpc_status.name
        finally:
            self.streams.discard(stream)
            m.open_streams.dec()
            await stream.close()
            call.finish(status, windows_read=stream.read)
        if failed is not None:
            await context.abort(failed.grpc_status, failed.message, failed.trailers())


@dataclass
class _Read:
    """A window a stream has read: what its answer needs (not its events: they are sampled to N and
    dropped at once), its bytes in the memory budget (0 when refused), and the bytes it counts
    against the stream's share until its answer is written (what was read, refused or not)."""

    seq: int
    size: int
    held: int
    timestamp_us: int = 0
    future: asyncio.Future[Result] | None = None
    deadline: float = 0.0
    error: ServeError | None = None
    ready: bool = False  # its answer is ready to be written
    released: bool = False  # its answer is written, or the call is over


async def _first(*waits: Awaitable[Any]) -> None:
    """Returns when the first of the waits is done; the others are cancelled."""
    tasks = [asyncio.ensure_future(w) for w in waits]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()


class _Stream:
    """One StreamPoses call: a reader task that validates and queues windows, answers in order."""

    def __init__(
        self,
        engine: Engine,
        call: Call,
        requests: AsyncIterator[pb.StreamPosesRequest],
        context: grpc.aio.ServicerContext,
    ):
        self.engine, self.call, self.context = engine, call, context
        # the bytes it may hold: all streams together, the whole budget
        self.share = engine.settings.memory_budget_bytes // engine.settings.grpc_max_streams
        self.requests = requests.__aiter__()
        self.pending: deque[_Read] = deque()  # read, not yet being answered
        self.answering: _Read | None = None  # its answer is awaited or being written
        self.unanswered = 0  # windows read whose answers are not written
        self.ready = 0  # of those, the answers ready (a pose or an error) and waiting to be written
        self.held = 0  # their bytes
        self.freed = asyncio.Event()  # an answer was written
        self.changed = asyncio.Event()
        self.reading = False  # the reader waits for the next window (none of it is ours yet)
        self.finished = False  # the client closed its side, or the reader stopped
        self.drained = False
        self.read = 0
        self.cut = 0  # windows answered `not_ready` because the grace period ended
        self.place = False  # a place in the batcher's queue is taken for the next window
        self.reader = asyncio.get_running_loop().create_task(self._read())

    async def _read(self) -> None:
        engine = self.engine
        try:
            while True:
                await self._room()
                if engine.stopping.is_set():
                    self.drained = True
                    return
                self.reading = True
                try:
                    request = await self.requests.__anext__()
                except StopAsyncIteration:
                    return
                finally:
                    self.reading = False
                # From here to the append nothing awaits: a window read is a window answered.
                self.read += 1
                read = self._take(request)
                self.unanswered += 1
                self.held += read.held
                if read.future is None:
                    self._mark_ready(read)
                else:
                    read.future.add_done_callback(functools.partial(self._when_done, read))
                self.pending.append(read)
                engine.metrics.stream_in_flight.inc()
                self.changed.set()
        finally:
            self._give_place()
            self.finished = True
            self.changed.set()

    async def _room(self) -> None:
        """Returns when this stream may read another window (with a place in the batcher's queue
        taken for it), or when the server stops."""
        engine, limit = self.engine, self.engine.settings.stream_max_in_flight
        stopping = engine.stopping
        while not stopping.is_set():
            if self.unanswered >= limit or self.held >= self.share or self.ready >= READY_MAX:
                self.freed.clear()
                await _first(self.freed.wait(), stopping.wait())
            elif engine.batcher is None or self.place:  # not ready: the window is refused anyway
                return
            else:
                place = asyncio.ensure_future(engine.batcher.stream_place())
                await _first(place, stopping.wait())
                self.place = place.done() and not place.cancelled()

    def _give_place(self) -> None:
        if self.place and self.engine.batcher is not None:
            self.engine.batcher.give_place()
        self.place = False

    def _take(self, request: pb.StreamPosesRequest | Malformed) -> _Read:
        engine = self.engine
        if isinstance(request, Malformed):
            return _Read(0, 0, request.size, error=request.error)
        w = request.window
        read = _Read(w.seq, 0, request.ByteSize())
        try:
            size = len(w.t) + len(w.x) + len(w.y) + len(w.p)
            engine.budget.take(size)
            read.size = size
            window = wire.window_from_message(w, engine.limits)
            read.timestamp_us, read.deadline = (
                window.timestamp_us,
                engine.deadline(self.context.time_remaining()),
            )
            (read.future,) = engine.submit([window], read.deadline, stream=self)
            self.place = False  # the window has it until it leaves the queue
        except ServeError as err:
            # without its traceback: its frames hold the message, and the error lives on in `read`
            read.error = err.with_traceback(None)
        return read

    def cut_off(self) -> None:
        """The grace period is ending: windows still computing are answered `not_ready`."""
        for read in (self.answering, *self.pending):
            if read is not None and read.future is not None and not read.future.done():
                read.future.set_exception(
                    ServeError("not_ready", "server: shutting down; the grace period ended first")
                )
                self.cut += 1

    def drain_details(self) -> str:
        cut = f" ({self.cut} of them not_ready: the grace period ended first)" if self.cut else ""
        return (
            f"server: shutting down; all {self.read} windows read were answered{cut}, "
            "send later windows to another server"
        )

    async def responses(self) -> AsyncIterator[pb.StreamPosesResponse]:
        stopping = asyncio.get_running_loop().create_task(self.engine.stopping.wait())
        try:
            while True:
                if self.pending:
                    read = self.answering = self.pending.popleft()
                    try:
                        yield await self._answer(read)
                    finally:  # written (or the call is over): the window's memory is free again
                        self.answering = None
                        self._release(read)
                    continue
                if self.finished:
                    error = self.reader.exception() if not self.reader.cancelled() else None
                    if error is not None:  # not a window's fault: the stream ends INTERNAL, logged
                        raise error
                    return
                if self.engine.stopping.is_set() and self.reading:
                    self.drained = True  # nothing read is unanswered; the window being received is not ours
                    return
                self.changed.clear()
                changed = asyncio.ensure_future(self.changed.wait())
                await asyncio.wait([changed, stopping], return_when=asyncio.FIRST_COMPLETED)
                changed.cancel()
        finally:
            stopping.cancel()

    async def _answer(self, read: _Read) -> pb.StreamPosesResponse:
        """A pose, or the error that this one window got (the stream goes on)."""
        err = read.error
        if read.future is not None:
            try:
                (result,) = await wait_all([read.future], read.deadline)
                self.call.windows += 1
                return pb.StreamPosesResponse(pose=wire.pose_message(read.seq, read.timestamp_us, result))
            except ServeError as failed:
                err = failed
        assert err is not None
        self.call.refused(err)
        code = err.grpc_status.value[0]
        return pb.StreamPosesResponse(
            error=pb.WindowError(
                seq=read.seq, code=code, field=err.field or "", message=err.message, reason=err.reason
            )
        )

    def _when_done(self, read: _Read, _: asyncio.Future) -> None:
        self._mark_ready(read)

    def _mark_ready(self, read: _Read) -> None:
        if not read.released:
            read.ready = True
            self.ready += 1

    def _release(self, read: _Read) -> None:
        self.engine.budget.give(read.size)
        self.engine.metrics.stream_in_flight.dec()
        read.released = True
        self.unanswered -= 1
        self.ready -= read.ready
        self.held -= read.held
        self.freed.set()

    async def close(self) -> None:
        self.reader.cancel()
        await asyncio.gather(self.reader, return_exceptions=True)
        for read in self.pending:  # only when the call was cancelled: nobody left to answer
            if read.future is not None and not read.future.cancel() and not read.future.cancelled():
                read.future.exception()  # done: an error (the grace period's) is not lost in the log
            self._release(read)
        self.pending.clear()


def pose_handlers(servicer: PoseServicer) -> grpc.GenericRpcHandler:
    """PoseService's method handlers, built from its descriptor, with lenient request parsing."""
    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    handlers, limit = {}, servicer.engine.settings.grpc_max_message_bytes
    for method in pb.DESCRIPTOR.services_by_name["PoseService"].methods:
        response_type = getattr(pb, method.output_type.name)
        make = kinds[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = make(
            getattr(servicer, method.name),
            request_deserializer=lenient(getattr(pb, method.input_type.name), limit),
            response_serializer=response_type.SerializeToString,
        )
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


class TokenInterceptor(grpc.aio.ServerInterceptor):
    """The core's bearer-token check on every method but the open ones; a refusal is logged and
    counted like any other call."""

    def __init__(self, engine: Engine, open_methods: set[str]):
        self.core, self.open_methods = engine.core, open_methods

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler[Any, Any] | None]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler[Any, Any] | None:
        handler = await continuation(details)
        method = details.method
        if handler is None or method in self.open_methods or method.startswith("/grpc.reflection."):
            return handler
        metadata = {k: v for k, v in details.invocation_metadata or () if isinstance(v, str)}
        given = [v for k, v in details.invocation_metadata or () if k == "authorization"]
        if self.core.authorised([v if isinstance(v, str) else "" for v in given]):
            return handler
        return self._deny(handler, method.rsplit("/", 1)[-1], metadata.get("x-request-id"))

    def _deny(
        self, handler: grpc.RpcMethodHandler[Any, Any], method: str, rid: str | None
    ) -> grpc.RpcMethodHandler[Any, Any]:
        async def deny(request: Any, context: grpc.aio.ServicerContext) -> Any:
            call = self.core.start("grpc", method, rid)
            err = call.fail(unauthenticated(" (metadata 'authorization: Bearer <token>')"))
            call.finish(err.grpc_status.name)
            await context.abort(err.grpc_status, err.message, err.trailers())

        kinds = {
            (False, False): grpc.unary_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler,
        }
        make = kinds[(handler.request_streaming, handler.response_streaming)]
        return make(
            deny,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )


def grpc_options(engine: Engine) -> list[tuple[str, Any]]:
    s = engine.settings
    options: list[tuple[str, Any]] = [
        ("grpc.max_receive_message_length", receive_limit(s.grpc_max_message_bytes)),
        ("grpc.max_send_message_length", s.grpc_max_message_bytes),
        ("grpc.max_concurrent_streams", s.grpc_max_concurrent_streams),
        ("grpc.keepalive_time_ms", int(s.grpc_keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(s.grpc_keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", int(s.grpc_min_client_ping_interval_s * 1000)),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.so_reuseport", 0),  # a second server on the same port fails instead of sharing it
        # a fixed 64 KiB flow-control window per stream: with BDP probing grpc grows it to megabytes,
        # buffered for every stream whose windows the server is not reading (tested: +420 MiB)
        ("grpc.http2.bdp_probe", 0),
        ("grpc.max_allowed_incoming_connections", s.grpc_max_connections),
        ("grpc.server_handshake_timeout_ms", int(s.header_timeout_s * 1000)),  # silent connections go
    ]
    if s.grpc_max_connection_idle_s is not None:
        options.append(("grpc.max_connection_idle_ms", int(s.grpc_max_connection_idle_s * 1000)))
    if s.grpc_max_connection_age_s is not None:
        options.append(("grpc.max_connection_age_ms", int(s.grpc_max_connection_age_s * 1000)))
    return options


async def create_grpc_server(engine: Engine) -> tuple[grpc.aio.Server, int]:
    """The server (not started; health NOT_SERVING until the engine is ready) and its bound port."""
    s = engine.settings
    open_methods = HEALTH_METHODS | kserve.HEALTH_METHODS if s.auth_open_health else set()
    interceptors = [TokenInterceptor(engine, open_methods)] if s.auth_token else []
    server = grpc.aio.server(interceptors=interceptors, options=grpc_options(engine))
    server.add_generic_rpc_handlers((pose_handlers(PoseServicer(engine)), kserve.handlers(engine)))

    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)

    async def follow(state: State) -> None:
        serving = (
            health_pb2.HealthCheckResponse.SERVING
            if state is State.READY
            else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        if state is State.DRAINING:
            await health_servicer.enter_graceful_shutdown()  # NOT_SERVING for every service, for good
        for name in ("", SERVICE):
            await health_servicer.set(name, serving)

    await follow(engine.state)
    engine.watchers.append(follow)
    names = [SERVICE, kserve.SERVICE, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name]
    names.append(reflection.SERVICE_NAME)
    reflection.enable_server_reflection(names, server, pool=kserve.reflection_pool(names))
    address = f"[{s.host}]:{s.grpc_port}" if ":" in s.host else f"{s.host}:{s.grpc_port}"  # IPv6: [::1]:port
    try:
        if s.tls:
            assert s.tls_cert is not None and s.tls_key is not None
            credentials = grpc.ssl_server_credentials([(s.tls_key.read_bytes(), s.tls_cert.read_bytes())])
            port = server.add_secure_port(address, credentials)
        else:
            port = server.add_insecure_port(address)
    except RuntimeError:  # grpc's "Failed to bind"
        port = 0
    if port == 0:
        raise PortError(
            f"grpc: cannot listen on {address} (the port is in use, or the address is not this host's)"
        )
    return server, port
