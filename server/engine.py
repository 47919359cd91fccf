"""What both front doors share: the model's life cycle, the batcher, the limits and the metrics."""

from __future__ import annotations

import asyncio
import enum
import json
import logging
from collections.abc import Awaitable, Callable, Hashable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from pepnet.events import relative_points
from pepnet.server.batcher import Batcher
from pepnet.server.core import Core, ServeError
from pepnet.server.metrics import Metrics
from pepnet.server.model import PoseModel, Result, inspect
from pepnet.server.parsing import ParsePool
from pepnet.server.settings import ServerSettings
from pepnet.server.validation import Limits, Window

log = logging.getLogger("pepnet.server")


def _parse_pool(workers: int) -> ParsePool | None:
    """Parser processes, or None (big bodies parsed in the server's own thread) where there can be none."""
    if not workers:
        return None
    try:
        return ParsePool(workers)
    except OSError as err:  # no /dev/shm for the pool's semaphores (minimal sandboxes), no processes
        log.warning(
            "parser processes unavailable: big JSON bodies are parsed in the server process",
            extra={"error": str(err)},
        )
        return None


T = TypeVar("T")


class State(enum.Enum):
    LOADING = "loading"  # listening, model not loaded or not warm yet
    READY = "ready"
    DRAINING = "draining"  # SIGTERM received: readiness false, in-flight work finishing
    STOPPED = "stopped"


class Budget:
    """The server-wide memory budget: bytes of requests read and not yet answered (REST bodies,
    gRPC messages, stream windows until their answer is written), at most `limit`."""

    def __init__(self, limit: int, metrics: Metrics):
        self.limit, self.used, self._gauge = limit, 0, metrics.budget_used

    def take(self, size: int) -> None:
        if self.used + size > self.limit:
            raise ServeError(
                "over_budget",
                f"server: {self.used} of the {self.limit} bytes for requests in flight are taken, "
                f"{size} more do not fit; retry later",
            )
        self.used += size
        self._gauge.set(self.used)

    def give(self, size: int) -> None:
        self.used -= size
        self._gauge.set(self.used)

    @contextmanager
    def holding(self, size: int) -> Iterator[None]:
        self.take(size)
        try:
            yield
        finally:
            self.give(size)


class Engine:
    def __init__(self, settings: ServerSettings):
        self.settings = settings
        self.metadata, self.sha256 = inspect(settings.model)  # fails fast, before any port opens
        md = self.metadata
        if settings.min_events is not None and settings.min_events < md.num_points:
            raise ServeError(
                "invalid_argument",
                f"min_events: must be >= the model's N = {md.num_points}, got {settings.min_events}",
                "min_events",
            )
        self.limits = Limits(
            min_events=settings.min_events or md.num_points,
            max_events=settings.max_events,
            max_windows=settings.max_windows,
            width=md.sensor_width,
            height=md.sensor_height,
            num_points=md.num_points,
        )
        self.metrics = Metrics()
        self.core = Core(settings, self.metrics)
        self.budget = Budget(settings.memory_budget_bytes, self.metrics)
        # one thread: big bodies are parsed one at a time, and the loop waits for the GIL behind one
        self._parser = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pepnet-parse")
        self.parsers = _parse_pool(settings.parse_workers)
        self.state = State.LOADING
        self.watchers: list[Callable[[State], Awaitable[None]]] = []  # e.g. the gRPC health service
        self.stopping = asyncio.Event()  # set when the doors stop taking new work; open streams end
        self.batcher: Batcher | None = None

    async def set_state(self, state: State) -> None:
        self.state = state
        self.metrics.ready.set(state is State.READY)
        log.info("state", extra={"state": state.value})
        for watch in self.watchers:
            await watch(state)

    async def load(self) -> None:
        """Create the onnxruntime session and warm it up (in a thread: health answers meanwhile)."""
        s = self.settings

        def build() -> PoseModel:
            model = PoseModel(s.model, self.metadata, s.intra_op_threads, s.inter_op_threads, s.providers)
            model.warm_up(s.max_batch)
            return model

        parsers = self.parsers.start() if self.parsers else asyncio.sleep(0)
        model, _ = await asyncio.gather(asyncio.to_thread(build), parsers)
        self.batcher = Batcher(
            model.run, self.metrics, s.max_batch, s.max_queue_delay_us * 1e-6, s.queue_size
        )
        await self.set_state(State.READY)

    async def close(self) -> None:
        """After the doors have closed: answer what is still queued, stop the batcher."""
        if self.batcher is not None:
            await self.batcher.close()
        self._parser.shutdown(wait=False)
        if self.parsers is not None:
            self.parsers.close()
        await self.set_state(State.STOPPED)

    async def decode(self, size: int, job: Callable[[], T], *, json_body: bool = False) -> T:
        """job() parses and validates a body of `size` bytes: a small one here; a big one off the
        loop, so that health checks and every other client are served meanwhile. Big JSON goes to a
        parser process (orjson and pydantic hold the GIL for a whole body, in a thread too); big
        protobuf to the parse thread (its byte fields are copied at memory speed)."""
        if size < self.settings.parse_offload_bytes:
            self.metrics.parses.labels("loop").inc()
            return job()
        if json_body and self.parsers is not None:
            self.metrics.parses.labels("process").inc()
            return await self.parsers.run(job)
        self.metrics.parses.labels("thread").inc()
        return await asyncio.get_running_loop().run_in_executor(self._parser, job)

    def deadline(self, timeout_s: float | None) -> float:
        """When a request must be answered (loop time); request_timeout_s is the default and the longest."""
        longest = self.settings.request_timeout_s
        return asyncio.get_running_loop().time() + (longest if timeout_s is None else min(timeout_s, longest))

    def submit(
        self, windows: Sequence[Window], deadline: float, stream: Hashable | None = None
    ) -> list[asyncio.Future[Result]]:
        """Sample the windows to N by the shared rule and queue them (all or none); `stream`: the
        stream they come from (Batcher.submit)."""
        points = [relative_points(w.t, w.x, w.y, self.limits.num_points) for w in windows]
        return self.submit_points(points, deadline, stream)

    def submit_points(
        self, points: list[npt.NDArray[np.float32]], deadline: float, stream: Hashable | None = None
    ) -> list[asyncio.Future[Result]]:
        if self.batcher is None or self.state is State.STOPPED:
            raise ServeError("not_ready", f"server: the model is not ready ({self.state.value})")
        return self.batcher.submit(points, deadline, stream)

    async def predict(self, windows: Sequence[Window], deadline: float) -> list[Result]:
        return await wait_all(self.submit(windows, deadline), deadline)

    def info(self) -> dict:
        md, s, lim = self.metadata, self.settings, self.limits
        return {
            "name": s.model_name,
            "variant": md.variant,
            "sensor_width": md.sensor_width,
            "sensor_height": md.sensor_height,
            "num_points": md.num_points,
            "version": md.package_version,
            "sha256": self.sha256,
            "min_events": lim.min_events,
            "max_events": lim.max_events,
            "max_windows": lim.max_windows,
            "max_batch": s.max_batch,
            "max_message_bytes": s.grpc_max_message_bytes,
            "git_commit": md.git_commit,
            "training_data_json": json.dumps(md.training_data),
            "scene": md.scene,
        }


async def wait_all(futures: list[asyncio.Future[Result]], deadline: float) -> list[Result]:
    """The results in order, or the first error; past the deadline the windows are given up.

    The futures are awaited one by one, not gathered: a gather cancelled with its caller (a client
    that hung up) would leave an exception nobody retrieves, and asyncio would log it."""
    try:
        async with asyncio.timeout_at(deadline):
            for f in futures:
                await f
        return [f.result() for f in futures]
    except TimeoutError:
        raise ServeError(
            "deadline", "server: the request's deadline passed before its poses were ready"
        ) from None
    finally:
        for f in futures:
            if not f.done():
                f.cancel()  # the batcher skips it
            elif not f.cancelled():
                f.exception()  # read: the first error is the answer, the others are not lost in the log
