"""What every front door does around a call, once: the error type and its status on each door,
bearer-token authorisation, the catch-all for unexpected exceptions, request ids, metrics and the
access log. REST, the Open Inference Protocol and gRPC all go through here, so they agree.

A door uses it like this (one `Core` per engine: `engine.core`):

    call = engine.core.start("grpc", "Predict", metadata.get("x-request-id"))
    try:
        if not engine.core.authorised(authorization_values):
            raise unauthenticated()
        ...                                   # the work; raise ServeError for a refusal
        call.windows = len(windows)           # windows answered with a pose (metrics)
    except Exception as exc:
        err = call.fail(exc)                  # ServeError as it is; anything else is logged
        call.finish(err.grpc_status.name)     # with its traceback and becomes reason "internal"
        ...                                   # answer err on the door's wire (status, message,
    else:                                     # reason, field: err.to_json() / trailers())
        call.finish("OK")

`finish` takes the door's own status label ("200", "OK", "UNAUTHENTICATED") and writes the
request counter and latency, the error counter by reason, and one access line. The reason
names (`KINDS`) are the wire's (`WindowError.reason`, REST's `reason`, the `pepnet-reason`
trailer, the metrics' `reason` label).
"""

from __future__ import annotations

import hmac
import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import grpc

from pepnet.server.logs import new_request_id, request_id
from pepnet.server.metrics import Metrics

if TYPE_CHECKING:
    from pepnet.server.settings import ServerSettings

log = logging.getLogger("pepnet.server")

# reason -> (HTTP status, gRPC status)
KINDS: dict[str, tuple[int, grpc.StatusCode]] = {
    "invalid_argument": (400, grpc.StatusCode.INVALID_ARGUMENT),  # a field breaks a rule
    "malformed": (400, grpc.StatusCode.INVALID_ARGUMENT),  # the body is no valid JSON / protobuf
    "unsupported_media_type": (415, grpc.StatusCode.INVALID_ARGUMENT),
    "unauthenticated": (401, grpc.StatusCode.UNAUTHENTICATED),
    "unknown_model": (404, grpc.StatusCode.NOT_FOUND),
    "not_found": (404, grpc.StatusCode.UNIMPLEMENTED),  # no such REST route (gRPC's own: an unknown method)
    "method_not_allowed": (405, grpc.StatusCode.UNIMPLEMENTED),
    "too_large": (413, grpc.StatusCode.RESOURCE_EXHAUSTED),
    "queue_full": (429, grpc.StatusCode.RESOURCE_EXHAUSTED),
    "over_budget": (429, grpc.StatusCode.RESOURCE_EXHAUSTED),  # the memory budget for windows is spent
    "too_many_connections": (503, grpc.StatusCode.RESOURCE_EXHAUSTED),
    "too_many_streams": (503, grpc.StatusCode.RESOURCE_EXHAUSTED),
    "not_ready": (503, grpc.StatusCode.UNAVAILABLE),  # loading, draining or stopped
    "timeout": (408, grpc.StatusCode.DEADLINE_EXCEEDED),  # the client was too slow sending its request
    "deadline": (504, grpc.StatusCode.DEADLINE_EXCEEDED),
    "cancelled": (499, grpc.StatusCode.CANCELLED),  # the client hung up first (nginx's 499)
    "internal": (500, grpc.StatusCode.INTERNAL),
}
RETRY = {
    "queue_full",
    "over_budget",
    "too_many_connections",
    "too_many_streams",
    "not_ready",
}  # answered with Retry-After


class ServeError(Exception):
    """A request the server does not answer with poses; `message` names the field and the rule."""

    def __init__(self, reason: str, message: str, field: str | None = None):
        if reason not in KINDS:
            raise ValueError(f"reason: unknown {reason!r}")
        super().__init__(message)
        self.reason, self.message, self.field = reason, message, field

    def __reduce__(self) -> tuple[type[ServeError], tuple[str, str, str | None]]:
        return ServeError, (self.reason, self.message, self.field)  # from a parser process, whole

    @property
    def http_status(self) -> int:
        return KINDS[self.reason][0]

    @property
    def grpc_status(self) -> grpc.StatusCode:
        return KINDS[self.reason][1]

    def to_json(self) -> dict[str, str | None]:
        # {"error": message} is the Open Inference Protocol's error body; the rest is ours.
        return {"error": self.message, "reason": self.reason, "field": self.field}

    def trailers(self) -> tuple[tuple[str, str], ...]:
        """gRPC trailing metadata: the reason, and the field when there is one."""
        return (("pepnet-reason", self.reason),) + ((("pepnet-field", self.field),) if self.field else ())


class PortError(OSError):
    """A door cannot listen: its port is taken, or the address is not this host's."""


def invalid(field: str, rule: str) -> ServeError:
    """An invalid field: the message reads `field: rule`."""
    return ServeError("invalid_argument", f"{field}: {rule}", field)


def unauthenticated(how: str = "") -> ServeError:
    return ServeError(
        "unauthenticated", f"authorization: a valid bearer token is required{how}", "authorization"
    )


class Core:
    """One server's authorisation, metrics and access log; `start` a Call for every request."""

    def __init__(self, settings: ServerSettings, metrics: Metrics):
        self.metrics = metrics
        self.access_log = settings.access_log
        self._token = settings.auth_token.get_secret_value().encode() if settings.auth_token else None

    def authorised(self, authorization: Sequence[str]) -> bool:
        """The request's `Authorization` values (headers, or metadata entries): exactly one,
        `Bearer <token>`, the token compared in constant time. Two are refused, whatever they say
        (a proxy could read the one the server does not). The scheme's case and the spaces around
        the token do not matter (RFC 9110: the scheme is case-insensitive)."""
        if self._token is None:
            return True
        if len(authorization) != 1:
            return False
        scheme, _, given = authorization[0].partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), self._token)

    def start(self, door: str, route: str, given_request_id: str | None = None) -> Call:
        return Call(self, door, route, new_request_id(given_request_id))


class Call:
    """One request at one door, from its arrival to its access line."""

    def __init__(self, core: Core, door: str, route: str, rid: str):
        self.core, self.door, self.route, self.request_id = core, door, route, rid
        self.windows = 0  # answered with a pose
        self.reason: str | None = None
        self._start = time.perf_counter()
        self._reset = request_id.set(rid)  # each call runs in its own task (or ASGI scope)
        core.metrics.in_flight.labels(door).inc()

    def fail(self, exc: BaseException) -> ServeError:
        """The ServeError to answer: the refusal itself, or `internal` for anything unexpected."""
        if isinstance(exc, ServeError):
            err = exc
        else:
            log.error(
                "unexpected error",
                exc_info=(type(exc), exc, exc.__traceback__),
                extra={"door": self.door, "route": self.route},
            )
            err = ServeError("internal", f"server: internal error ({type(exc).__name__})")
        self.reason = err.reason
        self.core.metrics.errors.labels(self.door, self.route, err.reason).inc()
        return err

    def refused(self, err: ServeError) -> None:
        """One window of a stream refused while the stream goes on: counted by its reason."""
        self.core.metrics.errors.labels(self.door, self.route, err.reason).inc()

    def finish(self, status: str, **extra: object) -> None:
        """Count the call and write its access line; `status` is the door's own ("200", "OK")."""
        m, elapsed = self.core.metrics, time.perf_counter() - self._start
        m.in_flight.labels(self.door).dec()
        m.requests.labels(self.door, self.route, status).inc()
        m.request_seconds.labels(self.door, self.route).observe(elapsed)
        if self.windows:
            m.windows.labels(self.door, self.route).inc(self.windows)
        if self.core.access_log:
            line = {"door": self.door, "route": self.route, "status": status, "windows": self.windows}
            if self.reason is not None:
                line["reason"] = self.reason
            log.info("request", extra={**line, **extra, "ms": round(elapsed * 1e3, 3)})
        try:
            request_id.reset(self._reset)
        except ValueError:  # finished in another context than it started (a gRPC stream's last step)
            request_id.set(None)
