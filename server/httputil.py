"""Small HTTP helpers shared by the REST routes: size- and time-limited bodies, fast JSON."""

from __future__ import annotations

import asyncio
import re
from collections.abc import AsyncIterator, Awaitable
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any, TypeVar

import jiter
import orjson
from fastapi import Request
from fastapi.responses import Response
from starlette.requests import ClientDisconnect

from pepnet.server.core import ServeError

if TYPE_CHECKING:
    from pepnet.server.engine import Budget

T = TypeVar("T")


def json_response(content: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(orjson.dumps(content), status, headers, media_type="application/json")


class BodyReader:
    """Reads REST bodies within the size limit (Content-Length, or counted while streaming) and the
    time limit; `stop()` (the drain) ends the reads still in progress with 503, so that a body that
    trickles in neither holds the drain nor gets a bare 500 when the grace period ends."""

    def __init__(self, budget: Budget, limit: int, timeout_s: float):
        self.budget, self.limit, self.timeout_s = budget, limit, timeout_s
        self.stopped = False
        self._reading: set[asyncio.Timeout] = set()

    @asynccontextmanager
    async def read(self, request: Request) -> AsyncIterator[bytes]:
        """The body, its bytes held in the memory budget until the block ends (the answer is ready)."""
        declared, limit = request.headers.get("content-length"), self.limit
        length = None if declared is None else byte_count(declared)
        if length is not None and length > limit:
            raise ServeError(
                "too_large", f"body: {declared} bytes is over the limit of {limit} bytes", "body"
            )
        if self.stopped:
            raise _shutting_down()
        chunks: list[bytes] = []
        size = 0
        try:
            async with asyncio.timeout(self.timeout_s) as timer:
                self._reading.add(timer)
                try:
                    async for chunk in request.stream():
                        if size + len(chunk) > limit:
                            raise ServeError("too_large", f"body: over the limit of {limit} bytes", "body")
                        self.budget.take(len(chunk))
                        size += len(chunk)
                        chunks.append(chunk)
                finally:
                    self._reading.discard(timer)
        except BaseException as err:
            self.budget.give(size)
            if isinstance(err, ClientDisconnect):
                raise ServeError("cancelled", "client: disconnected while sending the body") from None
            if not isinstance(err, TimeoutError):
                raise
            if self.stopped:
                raise _shutting_down() from None
            raise ServeError("timeout", f"body: not received within {self.timeout_s:g} s", "body") from None
        body = b"".join(chunks)
        try:
            yield body
        finally:
            self.budget.give(len(body))

    def stop(self) -> None:
        self.stopped = True
        now = asyncio.get_running_loop().time()
        for timer in self._reading:
            timer.reschedule(now)


async def unless_disconnected(request: Request, work: Awaitable[T]) -> T:
    """The work's result; when the client hangs up first, the work is cancelled, so that its windows
    are dropped before they cost compute."""
    task = asyncio.ensure_future(work)
    gone = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait([task, gone], return_when=asyncio.FIRST_COMPLETED)
    finally:
        gone.cancel()
    if not task.done():
        task.cancel()
        raise ServeError("cancelled", "client: disconnected before the answer was ready")
    return task.result()


async def _disconnected(request: Request) -> None:
    while (await request.receive())["type"] != "http.disconnect":
        pass


def _shutting_down() -> ServeError:
    return ServeError("not_ready", "server: shutting down while the body was arriving; send it elsewhere")


def parse_json(body: bytes) -> Any:
    """A JSON body, read as the client wrote it: a key twice in one object is refused (a proxy that
    reads the first one would see another request than the server), integers stay exact however
    big (validation then names the one out of range), and NaN and Infinity are read, so that
    validation can name their field too. Nesting too deep, bad UTF-8 or no JSON: malformed."""
    try:
        return jiter.from_json(body, allow_inf_nan=True, catch_duplicate_keys=True)
    except ValueError as err:
        text = str(err)
        if text.startswith("Detected duplicate key"):
            message = f"body: {text[9:]} (each key of an object once)"
        else:
            message = f"body: malformed JSON ({_short(err)})"
        raise ServeError("malformed", message, "body") from None


DIGITS = re.compile(r"[0-9]{1,18}")  # ASCII digits only: str.isdigit and int() take others too


def byte_count(text: str) -> int | None:
    """A header's byte count (Content-Length, Inference-Header-Content-Length), or None when it is
    not one."""
    return int(text) if DIGITS.fullmatch(text) else None


def _short(err: Exception) -> str:
    text = str(err) or type(err).__name__
    return text if len(text) <= 120 else text[:120] + "..."
