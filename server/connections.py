"""The REST door's connection limits, below the ASGI app: a cap on open connections and a time limit
on a request's headers (uvicorn has neither; a silent or slowloris connection would hold its file
descriptor for ever). Keep-alive idle time is uvicorn's own `timeout_keep_alive`; the body's time
limit is the app's (httputil.read_body).

Answers written here (the parser's 400s too) are JSON like every other.
A connection over the cap gets a JSON 503 (`too_many_connections`, Retry-After) and is closed at
once; the refusals are counted, and logged at most once per `LOG_EVERY_S` with their count.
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


def limited_protocol(metrics: Metrics, max_connections: int, header_timeout_s: float) -> type[Any]:
    """uvicorn's httptools protocol with the cap and the header time limit (`Config(http=...)`)."""
    refusals = Refusals(metrics, max_connections)
    full = _answer(
        ServeError(
            "too_many_connections",
            f"server: all {max_connections} REST connections are open; retry later",
        ),
        "retry-after: 1\r\n",
    )
    slow = _answer(ServeError("timeout", f"headers: not received within {header_timeout_s:g} s", "headers"))

    class LimitedProtocol(HttpToolsProtocol):
        _refused = False
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            if len(self.connections) >= max_connections:
                self._refused, self.transport = True, transport
                transport.write(full)
                transport.close()
                refusals.refused()
                return
            super().connection_made(transport)
            self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            self._disarm()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:  # uvicorn's is text/plain
            self.transport.write(_answer(ServeError("malformed", f"request: {msg}", "request")))
            self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()  # a new request on a kept-alive connection: its headers are timed too

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(header_timeout_s, self._too_slow)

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
