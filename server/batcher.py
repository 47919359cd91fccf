"""The dynamic batcher: windows from every client, one model call per batch.

A batch closes when it holds `max_batch` windows or when its first window has
waited `max_delay_s`; while one batch computes (in a worker thread: onnxruntime
releases the GIL) the next one fills. The queue is bounded: a submit that does
not fit is refused at once. Windows whose deadline passed, or whose caller gave
up, are dropped before they cost compute.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pepnet.server.core import ServeError
from pepnet.server.metrics import Metrics
from pepnet.server.model import Poses, Result

log = logging.getLogger("pepnet.server")


@dataclass
class _Item:
    points: npt.NDArray[np.float32]  # [N, 3]
    deadline: float  # loop time
    enqueued: float  # loop time
    future: asyncio.Future[Result]


class Batcher:
    def __init__(
        self,
        run: Callable[[npt.NDArray[np.float32]], Poses],
        metrics: Metrics,
        max_batch: int,
        max_delay_s: float,
        queue_size: int,
    ):
        self._run_model = run
        self._metrics = metrics
        self.max_batch, self.max_delay_s, self.queue_size = max_batch, max_delay_s, queue_size
        self._queue: deque[_Item] = deque()
        self._wake = asyncio.Event()
        self._closing = False
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pepnet-onnxruntime")
        self._worker = asyncio.get_running_loop().create_task(self._work(), name="pepnet-batcher")

    def submit(self, points: list[npt.NDArray[np.float32]], deadline: float) -> list[asyncio.Future[Result]]:
        """Queue windows (all or none); their futures resolve in the order given."""
        if self._closing:
            raise ServeError("not_ready", "server: shutting down, no new windows are accepted")
        if len(self._queue) + len(points) > self.queue_size:
            raise ServeError(
                "queue_full",
                f"server: the queue holds {len(self._queue)} of {self.queue_size} windows; retry later",
            )
        loop = asyncio.get_running_loop()
        now = loop.time()
        futures = []
        for p in points:
            item = _Item(p, deadline, now, loop.create_future())
            self._queue.append(item)
            futures.append(item.future)
        self._metrics.queue_depth.set(len(self._queue))
        self._wake.set()
        return futures

    async def close(self) -> None:
        """Refuse new windows, answer the queued ones, stop the worker."""
        self._closing = True
        self._wake.set()
        await self._worker
        self._executor.shutdown(wait=True)

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not self._queue:
                if self._closing:
                    return
                self._wake.clear()
                await self._wake.wait()
            close_at = self._queue[0].enqueued + self.max_delay_s
            while len(self._queue) < self.max_batch and not self._closing:
                remaining = close_at - loop.time()
                if remaining <= 0:
                    break
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), remaining)
                except TimeoutError:
                    break
            batch = self._take(loop.time())
            if batch:
                await self._compute(batch)

    def _take(self, now: float) -> list[_Item]:
        batch: list[_Item] = []
        while self._queue and len(batch) < self.max_batch:
            item = self._queue.popleft()
            if item.future.done():  # the caller gave up
                continue
            if item.deadline <= now:
                item.future.set_exception(ServeError("deadline", "server: the deadline passed while queued"))
                continue
            batch.append(item)
        self._metrics.queue_depth.set(len(self._queue))
        return batch

    async def _compute(self, batch: list[_Item]) -> None:
        loop = asyncio.get_running_loop()
        started = loop.time()
        events = np.stack([item.points for item in batch])  # [B, N, 3]
        t0 = time.perf_counter()
        try:
            poses = await loop.run_in_executor(self._executor, self._run_model, events)
        except Exception as err:
            log.exception("model run failed", extra={"batch_size": len(batch)})
            for item in batch:
                if not item.future.done():
                    item.future.set_exception(ServeError("internal", f"server: the model failed ({err})"))
            return
        compute_s = time.perf_counter() - t0
        m = self._metrics
        m.compute_seconds.observe(compute_s)
        m.batch_size.observe(len(batch))
        for i, item in enumerate(batch):
            m.queue_seconds.observe(started - item.enqueued)
            if not item.future.done():
                item.future.set_result(
                    Result(
                        poses.translation[i],
                        poses.quaternion[i],
                        poses.euler[i],
                        started - item.enqueued,
                        compute_s,
                        len(batch),
                    )
                )
