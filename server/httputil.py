"""Small HTTP helpers shared by the REST routes: size-limited bodies and fast JSON."""

from __future__ import annotations

import json
from typing import Any

import orjson
from fastapi import Request
from fastapi.responses import Response

from pepnet.server.core import ServeError


def json_response(content: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(orjson.dumps(content), status, headers, media_type="application/json")


async def read_body(request: Request, limit: int) -> bytes:
    """The body, refused as soon as it is known to exceed the limit (Content-Length or streamed)."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ServeError("too_large", f"body: {declared} bytes is over the limit of {limit} bytes", "body")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ServeError("too_large", f"body: over the limit of {limit} bytes", "body")
        chunks.append(chunk)
    return b"".join(chunks)


def parse_json(body: bytes) -> Any:
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError:
        pass
    try:  # the standard parser also reads NaN and Infinity, so that validation can name the field
        return json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ServeError("malformed", f"body: malformed JSON ({err})", "body") from None
