"""AsyncPoseClient: the PoseClient for asyncio programs (grpc.aio and httpx.AsyncClient).

`predict` and `model_info` are native coroutines with the same retries as
PoseClient. `stream` is the same resumable StreamSession (exactly once, in
order, backpressure, deadlines; docs/CLIENTS.md), fed from an async iterator
and read with `async for`: the session runs in its own threads and this class
bridges it to the event loop, so one implementation of the session serves both.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterator, Sequence
from typing import Any, Literal, TypeVar

import grpc.aio
import httpx

from pepnet_client.client import Base, Transport
from pepnet_client.pose import Pose, PoseError
from pepnet_client.proto_gen import pose_service_pb2 as pb
from pepnet_client.session import Answer, StreamSession
from pepnet_client.windower import Window

T = TypeVar("T")


class AsyncPoseClient(Base[httpx.AsyncClient]):
    """As PoseClient (same arguments), with coroutines; use `async with`."""

    _http_type = httpx.AsyncClient
    _channels = grpc.aio

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._http is not None:
            await self._http.aclose()
        if self._channel is not None:
            await self._channel.close()

    async def predict(
        self, windows: Window | Sequence[Window], *, via: Transport | None = None
    ) -> list[Pose]:
        """One pose per window, in order (as PoseClient.predict)."""
        batch, via = self._route(windows, via)
        if not batch:
            return []
        if via == "grpc":
            request = pb.PredictRequest(windows=[w.encode() for w in batch])
            reply = await self._retrying(self._grpc_call("Predict", request))
            return [Pose.from_message(p) for p in reply.poses]
        r = await self._request("POST", "/v1/poses", **self._rest_request(batch, via))
        return self._rest_poses(r, via)

    async def model_info(self) -> pb.ModelInfo:
        if self._stub is not None:
            return await self._retrying(self._grpc_call("GetModelInfo", pb.GetModelInfoRequest()))
        return self._model_info(await self._request("GET", "/v1/model"))

    def stream(
        self,
        windows: AsyncIterable[Window],
        *,
        fallback_targets: Sequence[str] = (),
        window_timeout_s: float | Literal["client"] | None = "client",
        **options: Any,
    ) -> AsyncStream:
        """The resumable StreamSession of PoseClient.stream, for `async for`."""
        return AsyncStream(windows, **self._stream_options(fallback_targets, window_timeout_s), **options)

    async def _retrying(self, call: Callable[[float], Awaitable[T]]) -> T:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        attempt = 0
        while True:
            try:
                try:
                    return await call(max(0.001, deadline - loop.time()))
                except grpc.aio.AioRpcError as err:
                    raise PoseError.from_rpc(err) from None  # type: ignore[arg-type]
            except PoseError as err:
                pause = self._pause(err, attempt)
                if pause is None or loop.time() + pause >= deadline:
                    raise
            await asyncio.sleep(pause)
            attempt += 1

    async def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        http, extra = self._http_client(), kwargs.pop("headers", {})

        async def attempt(left: float) -> httpx.Response:
            headers = self._headers(method, extra, left)
            try:
                r = await http.request(method, path, headers=headers, timeout=left, **kwargs)
            except httpx.TransportError as err:
                raise self._unreachable(err) from None
            return self._checked(r)

        return await self._retrying(attempt)


_DONE = object()


async def _next(source: AsyncIterator[Window]) -> Window:
    return await source.__anext__()


class AsyncStream:
    """A StreamSession fed from an async iterator, read with `async for`; `stats` as the session's.
    Leaving the loop (or `await aclose()`) cancels the call at once."""

    def __init__(self, windows: AsyncIterable[Window], *, targets: Sequence[str], **options: Any):
        self._source = windows.__aiter__()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._options, self._targets = options, list(targets)
        self._session: StreamSession | None = None

    @property
    def stats(self) -> Any:
        return None if self._session is None else self._session.stats

    def _pull(self) -> Iterator[Window]:
        """The session's view of the async source: runs in gRPC's request thread."""
        assert self._loop is not None
        while True:
            try:
                yield asyncio.run_coroutine_threadsafe(_next(self._source), self._loop).result()
            except StopAsyncIteration:
                return

    def __aiter__(self) -> AsyncIterator[Answer]:
        return self._answers()

    async def _answers(self) -> AsyncIterator[Answer]:
        self._loop = asyncio.get_running_loop()
        self._session = StreamSession(self._pull(), self._targets, **self._options)
        try:
            while True:
                answer = await asyncio.to_thread(next, self._session, _DONE)
                if answer is _DONE:
                    return
                yield answer  # type: ignore[misc]
        finally:
            await self.aclose()

    async def aclose(self) -> None:
        if self._session is not None:
            await asyncio.to_thread(self._session.close)
