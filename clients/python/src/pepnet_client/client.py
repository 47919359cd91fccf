"""PoseClient: windows to the pepnet server's REST door (JSON or protobuf bodies) or gRPC door."""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Iterable, Sequence
from types import ModuleType
from typing import Any, Generic, Literal, TypeVar

import grpc
import httpx
from google.protobuf import json_format

from pepnet_client.pose import Pose, PoseError, retry_after
from pepnet_client.proto_gen import pose_service_pb2 as pb
from pepnet_client.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet_client.session import Backoff, StreamSession
from pepnet_client.windower import Window

PROTOBUF = "application/x-protobuf"
Transport = Literal["grpc", "protobuf", "json"]
# Refusals worth another try (the server's reasons it answers with Retry-After, server/core.py RETRY),
# and gRPC's own names for a server that is busy or unreachable.
BUSY = {
    "queue_full", "over_budget", "too_many_connections", "too_many_streams", "not_ready",
    "resource_exhausted", "unavailable",
}  # fmt: skip
Http = TypeVar("Http", httpx.Client, httpx.AsyncClient)


class Base(Generic[Http]):
    """What PoseClient and AsyncPoseClient share: the arguments (see PoseClient), the connections
    (made by the subclass's `_http_type` and `_channels`: grpc or grpc.aio), the requests and how
    their answers and refusals read, and when to try again."""

    _http_type: Callable[..., Http]
    _channels: ModuleType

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
        if retries < 0:
            raise ValueError(f"retries: must be >= 0, got {retries}")
        self.timeout_s, self.retries, self.wait_for_ready = timeout_s, retries, wait_for_ready
        self._grpc_target, self._grpc_credentials = grpc_target, grpc_credentials
        self._rng = random.Random()
        self._auth = (("authorization", f"Bearer {token}"),) if token else ()
        self._http: Http | None = (
            self._http_type(base_url=url, headers=dict(self._auth), timeout=timeout_s, verify=verify)
            if url
            else None
        )
        self._channel: Any = None
        self._stub: Any = None
        if grpc_target is not None:
            self._channel = (
                self._channels.secure_channel(grpc_target, grpc_credentials)
                if grpc_credentials
                else self._channels.insecure_channel(grpc_target)
            )
            self._stub = pb_grpc.PoseServiceStub(self._channel)

    def _route(
        self, windows: Window | Sequence[Window], via: Transport | None
    ) -> tuple[list[Window], Transport]:
        """The windows as a list, and the transport: by default gRPC when a target was given, else
        REST protobuf."""
        batch = [windows] if isinstance(windows, Window) else list(windows)
        via = via or ("grpc" if self._stub is not None else "protobuf")
        if via not in ("grpc", "protobuf", "json"):
            raise ValueError(f"via: must be 'grpc', 'protobuf' or 'json', got {via!r}")
        if via == "grpc" and self._stub is None:
            raise ValueError("grpc_target: this client was made without a gRPC target")
        return batch, via

    def _grpc_call(self, method: str, request: Any) -> Callable[[float], Any]:
        """`call(seconds left)`: one try of a unary gRPC method."""
        rpc = getattr(self._stub, method)
        return lambda left: rpc(
            request, timeout=left, metadata=self._auth, wait_for_ready=self.wait_for_ready
        )

    @staticmethod
    def _rest_request(batch: list[Window], via: Transport) -> dict[str, Any]:
        """The arguments of the POST /v1/poses of a batch: a protobuf or a JSON body."""
        if via == "protobuf":
            body = pb.PredictRequest(windows=[w.encode() for w in batch]).SerializeToString()
            return {"content": body, "headers": {"Content-Type": PROTOBUF, "Accept": PROTOBUF}}
        return {"json": {"windows": [w.to_json() for w in batch]}}

    @staticmethod
    def _rest_poses(r: httpx.Response, via: Transport) -> list[Pose]:
        if via == "protobuf":
            return [Pose.from_message(p) for p in pb.PredictResponse.FromString(r.content).poses]
        return [Pose.from_json(p) for p in r.json()["poses"]]

    @staticmethod
    def _model_info(r: httpx.Response) -> pb.ModelInfo:
        return json_format.ParseDict(r.json(), pb.ModelInfo(), ignore_unknown_fields=True)

    def _stream_options(
        self, fallback_targets: Sequence[str], window_timeout_s: float | Literal["client"] | None
    ) -> dict[str, Any]:
        if self._grpc_target is None:
            raise ValueError("grpc_target: this client was made without a gRPC target")
        return {
            "targets": [self._grpc_target, *fallback_targets],
            "metadata": self._auth,
            "credentials": self._grpc_credentials,
            "window_timeout_s": self.timeout_s if window_timeout_s == "client" else window_timeout_s,
        }

    def _pause(self, err: PoseError, attempt: int) -> float | None:
        """Seconds to wait before trying again, or None: do not retry this error."""
        busy = err.reason in BUSY or err.http_status in (429, 503)
        if not busy or attempt >= self.retries:
            return None
        return max(
            Backoff().delay(attempt + 1, self._rng), (err.retry_after_s or 0.0) * self._rng.uniform(1.0, 1.2)
        )

    def _http_client(self) -> Http:
        if self._http is None:
            raise ValueError("url: this client was made without a REST URL")
        return self._http

    @staticmethod
    def _headers(method: str, extra: dict[str, str], left: float) -> dict[str, str]:
        """A REST try's headers: a POST tells the server its deadline (X-Timeout-Ms)."""
        headers = dict(extra)
        if method == "POST":
            headers["X-Timeout-Ms"] = str(max(1, round(left * 1000)))
        return headers

    @staticmethod
    def _unreachable(err: httpx.TransportError) -> PoseError:
        return PoseError(f"server: {type(err).__name__}: {err}", reason="unavailable")

    @staticmethod
    def _checked(r: httpx.Response) -> httpx.Response:
        if r.is_success:
            return r
        try:
            body = r.json()
        except ValueError:
            body = {}
        if not isinstance(body, dict):
            body = {}
        raise PoseError(
            body.get("error") or f"HTTP {r.status_code}: {r.text[:200]}",
            field=body.get("field"),
            reason=body.get("reason"),
            http_status=r.status_code,
            retry_after_s=retry_after(r.headers.get("retry-after")),
        )


class PoseClient(Base[httpx.Client]):
    """A client of one pepnet server: REST at `url` (e.g. "http://127.0.0.1:8000"), gRPC at
    `grpc_target` (e.g. "127.0.0.1:50051"), or both.

    `token`: the server's bearer token, if it requires one. `timeout_s`: the
    deadline of each call, retries included (gRPC deadline, or the REST timeout
    and the server's `X-Timeout-Ms`); in a stream, the time each window has to
    be answered. `grpc_credentials`: for a TLS server
    (`grpc.ssl_channel_credentials(root_certificates=...)`). `verify`: REST TLS,
    a CA bundle path (or an `ssl.SSLContext`, or False). `retries`: how often a
    call refused with 429 / RESOURCE_EXHAUSTED or 503 / UNAVAILABLE is tried
    again, after the server's Retry-After or a jittered exponential backoff.
    `wait_for_ready`: gRPC calls wait for the channel to connect (within their
    deadline) instead of failing at once.
    """

    _http_type = httpx.Client
    _channels = grpc

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
        if self._channel is not None:
            self._channel.close()

    # --- one call, one or more windows --------------------------------------------------------

    def predict(self, windows: Window | Sequence[Window], *, via: Transport | None = None) -> list[Pose]:
        """One pose per window, in order. `via`: "grpc", "protobuf" (REST binary) or "json" (REST JSON);
        by default gRPC when a target was given, else REST protobuf."""
        batch, via = self._route(windows, via)
        if not batch:
            return []  # a push that completed no window
        if via == "grpc":
            request = pb.PredictRequest(windows=[w.encode() for w in batch])
            reply = self._retrying(self._grpc_call("Predict", request))
            return [Pose.from_message(p) for p in reply.poses]
        return self._rest_poses(self._request("POST", "/v1/poses", **self._rest_request(batch, via)), via)

    def model_info(self) -> pb.ModelInfo:
        """The served model and the server's limits (N, sensor size, min/max events, ...)."""
        if self._stub is not None:
            return self._retrying(self._grpc_call("GetModelInfo", pb.GetModelInfoRequest()))
        return self._model_info(self._request("GET", "/v1/model"))

    # --- a stream of windows ------------------------------------------------------------------

    def stream(
        self,
        windows: Iterable[Window],
        *,
        fallback_targets: Sequence[str] = (),
        window_timeout_s: float | Literal["client"] | None = "client",
        **options: Any,
    ) -> StreamSession:
        """gRPC StreamPoses as a resumable session: one answer per window, in order, exactly once.

        A window the server refuses yields a PoseError (its `seq` says which)
        and the stream goes on. When the server drains, dies or restarts, the
        session reconnects (to this client's target, then `fallback_targets` in
        turn) and resends the unanswered windows; a window not answered within
        `window_timeout_s` (by default this client's `timeout_s`) yields
        PoseError(reason="gave_up"). Windows are pulled from `windows` lazily,
        at most `max_in_flight` unanswered. `options`: see StreamSession
        (max_in_flight, policy="latest", timeout_s for the whole stream, backoff,
        max_failures). Use it in a `with` block, or just break out of the loop:
        either cancels the call at once.
        """
        return StreamSession(windows, **self._stream_options(fallback_targets, window_timeout_s), **options)

    def wait_until_ready(self, timeout_s: float = 60.0, *, poll_s: float = 0.1) -> None:
        """Block until the server says it is ready (gRPC health SERVING, else REST
        /v2/health/ready 200), or raise PoseError(reason="not_ready") after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        last = "no answer"
        while True:
            try:
                if self._channel is not None:
                    check: Any = self._channel.unary_unary(
                        "/grpc.health.v1.Health/Check",
                        request_serializer=lambda _: b"",  # HealthCheckRequest{service: ""}
                        response_deserializer=lambda b: b,
                    )
                    reply = check(None, timeout=max(0.05, min(1.0, deadline - time.monotonic())))
                    if reply == b"\x08\x01":  # HealthCheckResponse{status: SERVING}
                        return
                    last = "gRPC health: not SERVING"
                else:
                    assert self._http is not None
                    r = self._http.get("/v2/health/ready", timeout=1.0)
                    if r.status_code == 200:
                        return
                    last = f"HTTP {r.status_code}"
            except grpc.RpcError as err:
                last = f"gRPC {err.code().name}"  # type: ignore[attr-defined]
            except httpx.TransportError as err:
                last = f"{type(err).__name__}"
            if time.monotonic() + poll_s > deadline:
                raise PoseError(f"server: not ready within {timeout_s} s (last: {last})", reason="not_ready")
            time.sleep(poll_s)

    # --- plumbing -----------------------------------------------------------------------------

    def _retrying(self, call: Callable[[float], Any]) -> Any:
        """`call(seconds left)`, again after a busy or not-ready answer while retries and time remain."""
        deadline = time.monotonic() + self.timeout_s
        attempt = 0
        while True:
            left = deadline - time.monotonic()
            try:
                try:
                    return call(max(0.001, left))
                except grpc.RpcError as err:
                    raise PoseError.from_rpc(err) from None
            except PoseError as err:
                pause = self._pause(err, attempt)
                if pause is None or time.monotonic() + pause >= deadline:
                    raise
            time.sleep(pause)
            attempt += 1

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        http, extra = self._http_client(), kwargs.pop("headers", {})

        def attempt(left: float) -> httpx.Response:
            try:
                r = http.request(
                    method, path, headers=self._headers(method, extra, left), timeout=left, **kwargs
                )
            except httpx.TransportError as err:
                raise self._unreachable(err) from None
            return self._checked(r)

        return self._retrying(attempt)
