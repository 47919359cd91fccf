"""AsyncPoseClient: the PoseClient for asyncio programs (grpc.aio and httpx.AsyncClient).

`predict` and `model_info` are native coroutines with the same retries as
PoseClient. `stream` is the same resumable StreamSession (exactly once, in
order, backpressure, deadlines; docs/CLIENTS.md), fed from an async iterator
and read with `async for`: the session runs in its own threads and this class
bridges it to the event loop, so one implementation of the session serves both.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterator, Sequence
from typing import Any, Literal, TypeVar

import grpc
import grpc.aio
import httpx
from google.protobuf import json_format

from pepnet_client.client import BUSY, PROTOBUF, Transport
from pepnet_client.pose import Pose, PoseError, retry_after
from pepnet_client.proto_gen import pose_service_pb2 as pb
from pepnet_client.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet_client.session import Answer, StreamSession
from pepnet_client.windower import Window

T = TypeVar("T")


class AsyncPoseClient:
    """As PoseClient (same arguments), with coroutines; use `async with`."""

    def __init__(
        self,
        url: str | None = None,
        *,
        grpc_target: str | None = None,
        token: str | None = None,
        timeout_s: float = 10.0,
        grpc_credentials: grpc.ChannelCredentials | None = None,
        verify: Any = True,
        retries: int = 2,
        wait_for_ready: bool = False,
    ):
        if url is None and grpc_target is None:
            raise ValueError("url, grpc_target: give the server's REST URL, its gRPC target, or both")
        self.timeout_s, self.retries, self.wait_for_ready = timeout_s, retries, wait_for_ready
        self._grpc_target, self._grpc_credentials = grpc_target, grpc_credentials
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()
        self._rng = random.Random()
        self._http = (
            httpx.AsyncClient(base_url=url, headers=dict(self._auth), timeout=timeout_s, verify=verify)
            if url
            else None
        )
        self._channel: grpc.aio.Channel | None = None
        self._stub: Any = None
        if grpc_target is not None:
            self._channel = (
                grpc.aio.secure_channel(grpc_target, grpc_credentials)
                if grpc_credentials
                else grpc.aio.insecure_channel(grpc_target)
            )
            self._stub = pb_grpc.PoseServiceStub(self._channel)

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
        batch = [windows] if isinstance(windows, Window) else list(windows)
        if not batch:
            return []
        via = via or ("grpc" if self._stub is not None else "protobuf")
        if via == "grpc":
            if self._stub is None:
                raise ValueError("grpc_target: this client was made without a gRPC target")
            request = pb.PredictRequest(windows=[w.encode() for w in batch])
            stub = self._stub
            reply = await self._retrying(
                lambda left: stub.Predict(
                    request, timeout=left, metadata=self._auth, wait_for_ready=self.wait_for_ready
                )
            )
            return [Pose.from_message(p) for p in reply.poses]
        if via == "protobuf":
            body = pb.PredictRequest(windows=[w.encode() for w in batch]).SerializeToString()
            headers = {"Content-Type": PROTOBUF, "Accept": PROTOBUF}
            r = await self._request("POST", "/v1/poses", content=body, headers=headers)
            return [Pose.from_message(p) for p in pb.PredictResponse.FromString(r.content).poses]
        if via == "json":
            r = await self._request("POST", "/v1/poses", json={"windows": [w.to_json() for w in batch]})
            return [Pose.from_json(p) for p in r.json()["poses"]]
        raise ValueError(f"via: must be 'grpc', 'protobuf' or 'json', got {via!r}")

    async def model_info(self) -> pb.ModelInfo:
        if self._stub is not None:
            stub = self._stub
            return await self._retrying(  # type: ignore[no-any-return]
                lambda left: stub.GetModelInfo(
                    pb.GetModelInfoRequest(),
                    timeout=left,
                    metadata=self._auth,
                    wait_for_ready=self.wait_for_ready,
                )
            )
        r = await self._request("GET", "/v1/model")
        return json_format.ParseDict(r.json(), pb.ModelInfo(), ignore_unknown_fields=True)

    def stream(
        self,
        windows: AsyncIterable[Window],
        *,
        fallback_targets: Sequence[str] = (),
        window_timeout_s: float | Literal["client"] | None = "client",
        **options: Any,
    ) -> AsyncStream:
        """The resumable StreamSession of PoseClient.stream, for `async for`."""
        if self._grpc_target is None:
            raise ValueError("grpc_target: this client was made without a gRPC target")
        return AsyncStream(
            windows,
            [self._grpc_target, *fallback_targets],
            metadata=self._auth,
            credentials=self._grpc_credentials,
            window_timeout_s=self.timeout_s if window_timeout_s == "client" else window_timeout_s,
            **options,
        )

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
                busy = err.reason in BUSY or err.http_status in (429, 503)
                if not busy or attempt >= self.retries:
                    raise
                backoff = min(2.0, 0.05 * 2**attempt) * self._rng.uniform(0.8, 1.2)
                pause = max(backoff, (err.retry_after_s or 0.0) * self._rng.uniform(1.0, 1.2))
                if loop.time() + pause >= deadline:
                    raise
            await asyncio.sleep(pause)
            attempt += 1

    async def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        if self._http is None:
            raise ValueError("url: this client was made without a REST URL")
        http = self._http
        extra = kwargs.pop("headers", {})

        async def attempt(left: float) -> httpx.Response:
            headers = dict(extra)
            if method == "POST":
                headers["X-Timeout-Ms"] = str(max(1, round(left * 1000)))
            try:
                r = await http.request(method, path, headers=headers, timeout=left, **kwargs)
            except httpx.TransportError as err:
                raise PoseError(f"server: {type(err).__name__}: {err}", reason="unavailable") from None
            if r.is_success:
                return r
            try:
                body = r.json()
            except ValueError:
                body = {}
            body = body if isinstance(body, dict) else {}
            raise PoseError(
                body.get("error") or f"HTTP {r.status_code}: {r.text[:200]}",
                field=body.get("field"),
                reason=body.get("reason"),
                http_status=r.status_code,
                retry_after_s=retry_after(r.headers.get("retry-after")),
            )

        return await self._retrying(attempt)


_DONE = object()


async def _next(source: AsyncIterator[Window]) -> Window:
    return await source.__anext__()


class AsyncStream:
    """A StreamSession fed from an async iterator, read with `async for`; `stats` as the session's.
    Leaving the loop (or `await aclose()`) cancels the call at once."""

    def __init__(self, windows: AsyncIterable[Window], targets: Sequence[str], **options: Any):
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
