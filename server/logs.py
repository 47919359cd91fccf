"""Structured logs: one JSON object per line on stderr, with the request id of the request being served."""

from __future__ import annotations

import contextvars
import logging
import sys
import time
import uuid

import orjson

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)

# The attributes every LogRecord has; anything else was passed as `extra=` and goes into the line.
_STANDARD = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "color_message"}


def new_request_id(given: str | None = None) -> str:
    """The client's id when it sent a sane one (X-Request-Id / x-request-id), else a fresh one."""
    if given and len(given) <= 128 and given.isprintable():
        return given
    return uuid.uuid4().hex


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        rid = request_id.get()
        if rid is not None:
            line["request_id"] = rid
        line.update({k: v for k, v in record.__dict__.items() if k not in _STANDARD})
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(line, default=str).decode()


class OncePer(logging.Filter):
    """At most one record per message text every `seconds` (asyncio repeats the same error, e.g.
    `socket.accept() out of system resource`, as fast as the loop turns)."""

    def __init__(self, seconds: float):
        super().__init__()
        self.seconds = seconds
        self._last: dict[str, float] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        key, now = str(record.msg), time.monotonic()
        if now - self._last.get(key, -self.seconds) < self.seconds:
            return False
        self._last[key] = now
        return True


def configure(level: str) -> None:
    """JSON lines for our logger, uvicorn's, grpc's, asyncio's and Python's warnings (grpc core's
    own C++ prints are switched off by `pepnet serve`, GRPC_VERBOSITY=NONE, before grpc loads)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.captureWarnings(True)  # Python's warnings (numpy's RuntimeWarning, ...) as JSON lines too
    for name in ("pepnet", "uvicorn", "uvicorn.error", "grpc", "asyncio", "py.warnings"):
        logger = logging.getLogger(name)
        logger.handlers = [handler]
        logger.propagate = False
        logger.setLevel(level.upper())
    logging.getLogger("asyncio").addFilter(OncePer(10.0))
    logging.getLogger("uvicorn.access").disabled = True  # our access log carries the request id
