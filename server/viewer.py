"""The viewer page at `/` and the pose streams it draws (docs/CLIENTS.md, "The viewer page").

The page's files (`static/`: the page, its 3D view, and `vendor/` with the TypeScript SDK's browser
bundle and onnxruntime-web, written by clients/typescript/scripts/viewer.cjs) hold no data and are
open like the API docs. What carries data is under /v1, behind the REST door's bearer token:

- `POST /v1/viewer/stream`: an events.txt as the body; server-sent events, one `pose` per window
  cut by the shared rule (pepnet/events.py), each batch sent as soon as the engine answers it;
- `GET /v1/viewer/simulate?windows=200&path=SEED`: the same for the start of a path through the
  served model's scene, simulated here as `pepnet demo` does (by default a held-out path, one the
  model never saw), its ground truth first (needs the simulator's scipy, which the `train` extra
  brings);
- `GET /v1/viewer/model.onnx`: the served model file, which the page runs itself in onnxruntime-web.

The stream's events: `info` (windows, events, model), `truth` (simulated only: t_us, translation,
quaternion), `pose` (the /v1/poses pose object), then `end`, or `error` (the error body) if a batch
is refused on the way.
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, Response, StreamingResponse

from pepnet.events import cut_windows
from pepnet.export.metadata import ModelMetadata
from pepnet.model.data.eventtext import parse_events
from pepnet.model.data.types import DataFileError, Events
from pepnet.server.core import ServeError, invalid
from pepnet.server.engine import Engine
from pepnet.server.httputil import BodyReader
from pepnet.server.schemas import PoseJSON
from pepnet.server.validation import Window

STATIC = Path(__file__).resolve().parent / "static"
MEDIA = {".html": "text/html", ".mjs": "text/javascript", ".js": "text/javascript", ".css": "text/css"}
MEDIA |= {".wasm": "application/wasm"}  # WebAssembly.instantiateStreaming needs exactly this type
MAX_SIMULATED = 2000


def is_page(path: str) -> bool:
    """The page's own files: open, like the docs (the page asks for the token itself)."""
    return path == "/" or path.startswith("/viewer/")


def page_files() -> dict[str, Path]:
    """URL path under /viewer/ -> file: a fixed list, so no request names a file outside it."""
    return {p.relative_to(STATIC).as_posix(): p for p in sorted(STATIC.rglob("*")) if p.is_file()}


def sse(event: str, data: Any) -> bytes:
    return b"event: " + event.encode() + b"\ndata: " + orjson.dumps(data) + b"\n\n"


def windows_of(events: Events, n: int) -> list[Window]:
    return [
        Window(events.t[a:b], events.x[a:b], events.y[a:b], seq)
        for seq, (a, b) in enumerate(cut_windows(len(events), n))
    ]


def parse_upload(body: bytes, width: int, height: int, n: int) -> Events:
    try:
        events = parse_events(body, "events.txt", width, height)
    except DataFileError as err:
        raise ServeError("invalid_argument", str(err), "events.txt") from None
    if len(events) <= n:
        raise invalid("events.txt", f"a window needs {n + 1} events, got {len(events)} in the file")
    return events


def simulated(
    metadata: ModelMetadata, path: int | None, windows: int, n: int
) -> tuple[Events, dict[str, Any]]:
    """The start of a path through the model's scene and its ground truth, as `pepnet demo` simulates
    it: by default a held-out path, one the model never saw."""
    try:
        from pepnet.demo import simulate_start, unseen_path

        texture, scene_seed, held_out = unseen_path(metadata)
        seq = simulate_start(texture, scene_seed, held_out if path is None else path, windows, n)
    except ImportError as err:
        raise ServeError(
            "invalid_argument",
            f"model: the simulator needs {err.name}, missing here (pip install 'pepnet[train]')",
            "model",
        ) from None
    except ValueError as err:
        raise ServeError("invalid_argument", str(err), "model") from None
    gt = seq.trajectory
    truth = {"t_us": gt.t.tolist(), "translation": gt.position.tolist(), "quaternion": gt.quaternion.tolist()}
    return seq.events, truth


def integer(field: str, raw: str, low: int, high: int) -> int:
    if not raw.isascii() or not raw.isdigit() or not low <= int(raw) <= high:
        raise invalid(field, f"must be an integer in {low}..{high}, got {raw!r}")
    return int(raw)


def viewer_router(engine: Engine, bodies: BodyReader) -> APIRouter:
    router = APIRouter(include_in_schema=False)
    files = page_files()
    n, limits = engine.metadata.num_points, engine.limits
    simulating = asyncio.Lock()  # one simulation at a time: each is seconds of a core's time

    async def poses(request: Request, windows: list[Window], head: list[bytes]) -> AsyncIterator[bytes]:
        call = request.state.call
        for chunk in head:
            yield chunk
        for a in range(0, len(windows), engine.settings.max_batch):
            batch = windows[a : a + engine.settings.max_batch]
            try:
                results = await engine.predict(batch, engine.deadline(None))
            except Exception as exc:
                yield sse("error", call.fail(exc).to_json())
                return
            call.windows += len(batch)
            for w, r in zip(batch, results, strict=True):
                yield sse("pose", PoseJSON.of(w.seq, w.timestamp_us, r))
        yield sse("end", {"windows": len(windows)})

    def stream(request: Request, events: Events, truth: dict[str, Any] | None = None) -> Response:
        windows = windows_of(events, n)
        info = {"windows": len(windows), "events": len(events), "model": engine.settings.model_name}
        head = [sse("info", info)] + ([sse("truth", truth)] if truth else [])
        return StreamingResponse(
            poses(request, windows, head),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},  # no proxy holds it back
        )

    @router.get("/")
    async def page() -> Response:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @router.get("/viewer/{name:path}")
    async def page_file(name: str) -> Response:
        path = files.get(name)
        if path is None:
            raise HTTPException(404)
        return FileResponse(path, media_type=MEDIA.get(path.suffix, "text/plain"))

    @router.post("/v1/viewer/stream")
    async def stream_upload(request: Request) -> Response:
        async with bodies.read(request) as body:
            job = functools.partial(parse_upload, body, limits.width, limits.height, n)
            events = await engine.decode(len(body), job)
        return stream(request, events)

    @router.get("/v1/viewer/simulate")
    async def stream_simulated(request: Request, windows: str = "200", path: str | None = None) -> Response:
        count = integer("windows", windows, 1, MAX_SIMULATED)
        motion_seed = None if path is None else integer("path", path, 0, 2**31 - 1)
        if simulating.locked():
            raise ServeError("queue_full", "simulate: one simulation at a time, and one is running", "path")
        async with simulating:
            events, truth = await asyncio.to_thread(simulated, engine.metadata, motion_seed, count, n)
        return stream(request, events, truth)

    @router.get("/v1/viewer/model.onnx")
    async def model_file() -> Response:
        return FileResponse(engine.settings.model, media_type="application/octet-stream")

    return router
