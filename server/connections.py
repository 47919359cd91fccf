"""The REST door's connection limits, below the ASGI app: a cap on open connections, a cap per client
address, a time limit on a request's headers (uvicorn has none of them; a silent or slowloris
connection would hold its file descriptor for ever), and a few connections kept for health checks and
metrics. Keep-alive idle time is uvicorn's own `timeout_keep_alive`; the body's time limit is the
app's (httputil.read_body).

Answers written here (the parser's 400s too) are JSON like every other.
A connection over a cap gets a JSON 503 (`too_many_connections`, Retry-After) and is closed at
once; the refusals are counted, and logged at most once per `LOG_EVERY_S` with their count.
While the door is full, `probe_connections` more are taken for the probe paths only (health,
readiness, metrics) with a short header time limit, so that an orchestrator never kills a server
that is only busy. A request answered before its body has arrived (408, 413, 401, ...) ends its
connection: the client is told (end of stream) at once; what it still sends is read and dropped (so
that it can finish sending and read the answer: closing on unread data would reset the connection
and lose the answer), and the connection closes once the client is quiet for `LINGER_S`, and at the
latest `LINGER_MAX_S` after the answer, so a trickled body cannot keep its place.

This subclasses uvicorn's httptools protocol (internals: pyproject.toml bounds uvicorn's version).
"""

from __future__ import annotations

import asyncio
import logging
import time
from http import HTTPStatus
from typing import Any

import orjson
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from pepnet.server.core import ServeError
from pepnet.server.metrics import Metrics

log = logging.getLogger("pepnet.server")
LOG_EVERY_S = 10.0
PROBE_HEADER_TIMEOUT_S = 1.0  # a probe sends its request at once; an idle socket in its place goes soon
LINGER_S = 1.0  # after an answer that ends the connection: the client quiet this long, it is closed
LINGER_MAX_S = 5.0  # and at the latest this long after the answer, whatever the client still sends
PROBE_PATHS = {b"/v2/health/live", b"/v2/health/ready", b"/metrics"}


def _answer(err: ServeError, headers: str = "") -> bytes:
    body = orjson.dumps(err.to_json())
    status = f"{err.http_status} {HTTPStatus(err.http_status).phrase}"
    return (
        f"HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n"
        f"connection: close\r\n{headers}\r\n"
    ).encode() + body


class Refusals:
    """Connections refused for the cap: counted in metrics, one log line per LOG_EVERY_S."""

    def __init__(self, metrics: Metrics, cap: int):
        self.metrics, self.cap = metrics, cap
        self.unlogged = 0
        self.logged_at = -LOG_EVERY_S

    def refused(self) -> None:
        self.metrics.errors.labels("rest", "connection", "too_many_connections").inc()
        self.unlogged += 1
        now = time.monotonic()
        if now - self.logged_at >= LOG_EVERY_S:
            log.warning(
                "connections full",
                extra={"door": "rest", "max_connections": self.cap, "refused": self.unlogged},
            )
            self.unlogged, self.logged_at = 0, now


class _EarlyAnswers:
    """A request's view of its connection's transport: closing it while the request's body is still
    arriving ends the connection gently (LimitedProtocol.end_early) instead of at once."""

    def __init__(self, protocol: Any) -> None:
        self._protocol = protocol

    def write(self, data: bytes) -> None:
        self._protocol.transport.write(data)

    def is_closing(self) -> bool:
        return bool(self._protocol.transport.is_closing())

    def close(self) -> None:
        cycle = self._protocol.cycle
        if cycle is not None and cycle.more_body and not self._protocol.transport.is_closing():
            self._protocol.end_early()
        else:
            self._protocol.transport.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._protocol.transport, name)


def limited_protocol(
    metrics: Metrics,
    max_connections: int,
    per_client: int,
    probe_connections: int,
    header_timeout_s: float,
) -> type[Any]:
    """uvicorn's httptools protocol with the caps and the header time limit (`Config(http=...)`)."""
    refusals = Refusals(metrics, max_connections)
    retry = "retry-after: 1\r\n"
    full = _answer(
        ServeError(
            "too_many_connections",
            f"server: all {max_connections} REST connections are open; retry later",
        ),
        retry,
    )
    only_probes = _answer(
        ServeError(
            "too_many_connections",
            f"server: all {max_connections} REST connections are open (the ones kept for health "
            "checks answer only health, readiness and metrics); retry later",
        ),
        retry,
    )
    slow = _answer(ServeError("timeout", f"headers: not received within {header_timeout_s:g} s", "headers"))
    clients: dict[str, int] = {}  # open connections per client address

    def refuse(transport: asyncio.Transport, answer: bytes) -> None:
        transport.write(answer)
        transport.close()
        refusals.refused()

    class LimitedProtocol(HttpToolsProtocol):
        _refused = False
        _probe_only = False  # taken over the cap: for the probe paths only
        _turned_away = False  # a probe-only connection that asked for another path
        _lingering = False
        _address = ""
        _header_timer: asyncio.TimerHandle | None = None
        _linger_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            peer = transport.get_extra_info("peername")
            address = str(peer[0]) if isinstance(peer, tuple) else ""
            open_ = len(self.connections)
            if open_ >= max_connections + probe_connections or clients.get(address, 0) >= per_client:
                self._refused, self.transport = True, transport
                many = (
                    full
                    if open_ >= max_connections
                    else _answer(
                        ServeError(
                            "too_many_connections",
                            f"server: all {per_client} REST connections a client address may open "
                            f"are open from {address}; retry later",
                        ),
                        retry,
                    )
                )
                refuse(transport, many)
                return
            self._address, self._probe_only = address, open_ >= max_connections
            clients[address] = clients.get(address, 0) + 1
            super().connection_made(transport)
            self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            left = clients.pop(self._address) - 1
            if left:
                clients[self._address] = left
            self._disarm()
            if self._linger_timer is not None:
                self._linger_timer.cancel()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if not self._lingering:
                super().data_received(data)
            else:  # after an early answer: what the client still sends is dropped
                self._linger(LINGER_S)

        def send_400_response(self, msg: str) -> None:  # uvicorn's is text/plain
            self.transport.write(_answer(ServeError("malformed", f"request: {msg}", "request")))
            self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()  # a new request on a kept-alive connection: its headers are timed too

        def on_headers_complete(self) -> None:
            self._disarm()
            if self._probe_only and self.url.partition(b"?")[0] not in PROBE_PATHS:
                self._turned_away = True
                refuse(self.transport, only_probes)
                return
            super().on_headers_complete()
            cycle = self.cycle
            if cycle is not None and not cycle.response_started:
                cycle.transport = _EarlyAnswers(self)  # type: ignore[assignment]
                send = cycle.send

                async def send_telling(message: Any) -> None:
                    if message["type"] == "http.response.start" and cycle.more_body:
                        cycle.keep_alive = False  # answered before the body arrived: `connection: close`
                    await send(message)

                cycle.send = send_telling  # type: ignore[method-assign]

        def on_body(self, body: bytes) -> None:
            if not self._turned_away:
                super().on_body(body)

        def on_message_complete(self) -> None:
            if not self._turned_away:
                super().on_message_complete()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if self.cycle is not None and self.cycle.more_body and not self.transport.is_closing():
                self.end_early()  # the rest of the body would be read as the next request

        def end_early(self) -> None:
            """An answer sent before its body arrived: end of stream to the client, and what it still
            sends read and dropped until it is quiet (closing on unread data would reset the
            connection, and the client would lose the answer)."""
            if self._lingering:
                return
            self._lingering = True
            if self.transport.can_write_eof():
                self.transport.write_eof()
            self.transport.resume_reading()  # uvicorn pauses reading while a body waits for the app
            self.loop.call_later(LINGER_MAX_S, self.transport.close)
            self._linger(LINGER_S)

        def _linger(self, quiet_s: float) -> None:
            if self._linger_timer is not None:
                self._linger_timer.cancel()
            self._linger_timer = self.loop.call_later(quiet_s, self.transport.close)

        def _arm(self) -> None:
            self._disarm()
            limit = min(header_timeout_s, PROBE_HEADER_TIMEOUT_S) if self._probe_only else header_timeout_s
            self._header_timer = self.loop.call_later(limit, self._too_slow)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _too_slow(self) -> None:
            self._header_timer = None
            if not self.transport.is_closing():
                self.transport.write(slow)
                self.transport.close()

    return LimitedProtocol
