"""The REST front door: FastAPI app factory, `POST /v1/poses`, model info, metrics, and the gate
(request ids, bearer token, access log, request metrics) in front of every route."""

from __future__ import annotations

import asyncio
import functools
import re

from fastapi import FastAPI, Request
from fastapi.responses import Response
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import Message, Receive, Scope, Send

from pepnet import __version__
from pepnet.server import wire
from pepnet.server.core import RETRY, Call, ServeError, invalid, unauthenticated
from pepnet.server.engine import Engine
from pepnet.server.httputil import BodyReader, json_response, parse_json, unless_disconnected
from pepnet.server.oip import oip_router
from pepnet.server.openapi import PROTOBUF, document
from pepnet.server.schemas import PoseJSON, PoseResponseJSON
from pepnet.server.validation import Limits, Window, describe, require_model, windows_from_json
from pepnet.server.viewer import is_page, viewer_router

PROTOBUF_TYPES = {PROTOBUF, "application/protobuf", "application/vnd.google.protobuf"}
HEALTH_PATHS = {"/v2/health/live", "/v2/health/ready"}
OPEN_MODEL_READY = re.compile(r"/v2/models/[^/]+/ready")  # a health check too (open-health rule)
MILLISECONDS = re.compile(r"[0-9]{1,15}(\.[0-9]{0,6})?")
DOC_PATHS = {"/docs", "/docs/oauth2-redirect", "/openapi.json", "/redoc"}


def timeout_header(request: Request) -> float | None:
    raw = request.headers.get("x-timeout-ms")
    if raw is None:
        return None
    ms = (
        float(raw) if MILLISECONDS.fullmatch(raw) else -1.0
    )  # float() also takes "1_0", "inf" and non-ASCII digits
    if not 0 < ms < float("inf"):
        raise invalid("X-Timeout-Ms", f"must be a positive number of milliseconds, got {raw!r}")
    return ms / 1000


def decode_poses(media: str, body: bytes, limits: Limits, model_name: str) -> list[Window]:
    """A /v1/poses body (JSON or protobuf) to valid windows (off the loop when big: Engine.decode)."""
    if media in PROTOBUF_TYPES:
        message = wire.parse_request(body)
        require_model(message.model, model_name)
        return wire.windows_from_request(message, limits)
    windows, model = windows_from_json(parse_json(body), limits)
    require_model(model, model_name)
    return windows


def create_app(engine: Engine) -> Gate:
    """The REST app of one engine behind its gate (no global state: tests run several)."""
    settings = engine.settings
    app = FastAPI(
        title="pepnet pose server",
        version=__version__,
        description="Event windows in, 6-DOF camera poses out (PEPNet on onnxruntime). See docs/SERVER.md.",
    )
    app.state.engine = engine
    bodies = BodyReader(engine.budget, settings.max_body_bytes, settings.http_body_timeout_s)

    @app.exception_handler(ServeError)
    @app.exception_handler(Exception)
    async def failed(request: Request, exc: Exception) -> Response:
        call: Call = request.state.call
        call.route = route_of(request.scope)
        return error_response(call.fail(exc))

    @app.exception_handler(StarletteHTTPException)
    async def no_route(request: Request, exc: StarletteHTTPException) -> Response:
        """Starlette's own refusals (no such route, a method the route does not take) in the error
        body of every other answer, which is also what inference-protocol clients decode."""
        call: Call = request.state.call
        call.route = route_of(request.scope)
        path, method = request.url.path, request.method
        if exc.status_code == 405:
            allowed = (exc.headers or {}).get("Allow", "")
            err = ServeError(
                "method_not_allowed",
                f"method: {method} is not allowed on {path}; allowed: {allowed}",
                "method",
            )
        else:
            err = ServeError("not_found", f"path: no route {describe(path)} here (the routes: /docs)", "path")
        response = error_response(call.fail(err))
        response.headers.update(exc.headers or {})
        return response

    @app.post(
        "/v1/poses",
        response_model=PoseResponseJSON,
        summary="Poses of one or more event windows",
        description=(
            "JSON: one window `{t, x, y, p}`, `{windows: [...]}` or a list of windows. Binary: "
            f"`Content-Type: {PROTOBUF}` with a serialized `pepnet.v1.PredictRequest` (the answer is a "
            "`PredictResponse`, unless `Accept: application/json`). Optional header `X-Timeout-Ms`."
        ),
    )
    async def poses(request: Request) -> Response:
        timeout = timeout_header(request)
        media = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
        if media not in PROTOBUF_TYPES and media != "application/json" and not media.endswith("+json"):
            raise ServeError(
                "unsupported_media_type",
                f"Content-Type: must be application/json or {PROTOBUF}, got {media!r}",
            )
        async with bodies.read(request) as body:
            job = functools.partial(decode_poses, media, body, engine.limits, settings.model_name)
            windows = await engine.decode(len(body), job, json_body=media not in PROTOBUF_TYPES)
            results = await unless_disconnected(request, engine.predict(windows, engine.deadline(timeout)))
        request.state.call.windows = len(windows)
        accept = request.headers.get("accept", "")
        if PROTOBUF in accept or (media in PROTOBUF_TYPES and "json" not in accept):
            reply = wire.predict_response(windows, results, settings.model_name)
            return Response(reply.SerializeToString(), media_type=PROTOBUF)
        poses = [PoseJSON.of(w.seq, w.timestamp_us, r) for w, r in zip(windows, results, strict=True)]
        return json_response({"poses": poses, "model": settings.model_name})

    @app.get("/v1/model", summary="The served model and the input limits")
    async def model_info() -> Response:
        return json_response(engine.info())

    @app.get("/metrics", summary="Prometheus metrics", include_in_schema=False)
    async def metrics() -> Response:
        return Response(engine.metrics.render(), media_type="text/plain; version=0.0.4")

    app.include_router(oip_router(engine, bodies))
    app.include_router(viewer_router(engine, bodies))
    gate = Gate(app, engine, bodies)
    document(app, engine, gate.is_open)
    return gate


def route_of(scope: Scope) -> str:
    """The route's template (bounded label values), or 'unmatched'."""
    route = scope.get("route")
    return getattr(route, "path", "unmatched")


class Gate:
    """Pure ASGI (no per-request task) in front of every route: the core's call for each request
    (request id, bearer token, metrics, access line) and a JSON answer for any error."""

    def __init__(self, app: FastAPI, engine: Engine, bodies: BodyReader):
        self.app, self.core, self.bodies = app, engine.core, bodies
        self.stopping = engine.stopping
        s = engine.settings
        self.open_paths = DOC_PATHS | (HEALTH_PATHS if s.auth_open_health else set())
        self.open_paths |= {"/metrics"} if s.auth_open_metrics else set()
        self.open_health = s.auth_open_health

    def is_open(self, path: str) -> bool:
        return (
            path in self.open_paths
            or is_page(path)
            or (self.open_health and OPEN_MODEL_READY.fullmatch(path) is not None)
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        call = self.core.start("rest", "unmatched", headers.get("x-request-id"))
        scope.setdefault("state", {})["call"] = call
        status = 0

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [
                    *message.get("headers", []),
                    (b"x-request-id", call.request_id.encode()),
                ]
            await send(message)

        try:
            given = headers.getlist("authorization")
            if not self.is_open(scope["path"]) and not self.core.authorised(given):
                raise unauthenticated()
            await self.app(scope, receive, send_with_id)
        except Exception as exc:
            # Starlette re-raises what its 500 handler already answered and logged: drop it here
            if not status:
                await error_response(call.fail(exc))(scope, receive, send_with_id)
        except asyncio.CancelledError:
            if status or not self.stopping.is_set():
                raise
            # uvicorn cancels what the grace period did not finish: a JSON 503, not its text 500
            err = ServeError("not_ready", "server: shutting down; the grace period ended before the answer")
            await error_response(call.fail(err))(scope, receive, send_with_id)
        finally:
            call.route = route_of(scope)
            call.finish(str(status or 500), method=scope["method"], path=scope["path"])


def error_response(err: ServeError) -> Response:
    headers = {"Retry-After": "1"} if err.reason in RETRY else {}
    if err.reason == "unauthenticated":
        headers["WWW-Authenticate"] = 'Bearer realm="pepnet"'
    return json_response(err.to_json(), err.http_status, headers)
