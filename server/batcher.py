"""The dynamic batcher: windows from every client, one model call per batch.

A batch closes when it holds `max_batch` windows or when its first window has
waited `max_delay_s`; while one batch computes (in a worker thread: onnxruntime
releases the GIL) the next one fills. The queue is bounded: a submit that does
not fit is refused at once. Windows whose deadline passed, or whose caller gave
up, are dropped before they cost compute.

Batches are filled fairly: each source (a unary request, or one stream) has its
own queue; a batch takes turns from unary requests and from streams by
alternation, and within each kind source after source (a request's turn: as
many of its windows as fit; a stream's: one window). A request therefore waits
for at most the batch computing, whatever the other clients have queued. Streams
may fill at most `stream_share` of the queue, so unary calls always find room:
a stream takes a place (`stream_place`) before it reads a window, and the place
is free again when the window leaves the queue.

While unary callers are around (a request queued, or one arrived in the last
UNARY_RECENT_S), batches are short, so that a request waits for at most one
short batch before its own, whatever the streams send: a batch takes the queued
requests' windows and as many stream windows as compute in STREAM_EXTRA of an
idle batch's time (a batch of one window), estimated from the recent batches
(fixed cost and cost per window, fitted on the last COST_HISTORY batches' sizes
and compute times). On a CPU, where a window costs most of a batch, a batch with
requests then takes no stream window and a batch of stream windows alone takes
one; on a GPU, where the fixed cost dominates, several. After a batch that held
requests, a batch of stream windows alone first waits GRACE_SHARE of an idle
batch for a request (a caller that sends its next request as soon as its answer
came then finds no batch just started). So that requests arriving without a gap
cannot starve the streams, a batch takes at least one stream window after
STREAM_TURN batches in a row that took none while streams waited. Without unary
callers streams get full batches.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pepnet.server.core import ServeError
from pepnet.server.metrics import Metrics
from pepnet.server.model import Poses, Result

log = logging.getLogger("pepnet.server")
UNARY_RECENT_S = 60.0  # a unary request this recent keeps the streams' batches short
GRACE_SHARE = 0.5  # of an idle batch: how long a batch of stream windows alone waits for a request
COST_HISTORY = 64  # batches whose sizes and compute times give the cost estimate
STREAM_EXTRA = 0.5  # of an idle batch: the compute stream windows may add to a batch, unary callers around
STREAM_TURN = 2  # batches in a row without the waiting streams' windows, after which one takes one


@dataclass
class _Item:
    points: npt.NDArray[np.float32]  # [N, 3]
    deadline: float  # loop time
    enqueued: float  # loop time
    future: asyncio.Future[Result]
    from_stream: bool


class Batcher:
    def __init__(
        self,
        run: Callable[[npt.NDArray[np.float32]], Poses],
        metrics: Metrics,
        max_batch: int,
        max_delay_s: float,
        queue_size: int,
        stream_share: float = 0.5,
    ):
        self._run_model = run
        self._metrics = metrics
        self.max_batch, self.max_delay_s, self.queue_size = max_batch, max_delay_s, queue_size
        self.stream_places = max(1, int(queue_size * stream_share))  # windows streams may queue
        self._places = asyncio.Semaphore(self.stream_places)
        # the sources with windows queued, in turn order: unary requests, and streams
        self._requests: dict[Hashable, deque[_Item]] = {}
        self._streams: dict[Hashable, deque[_Item]] = {}
        self._queued = 0
        self._unary_at = -UNARY_RECENT_S  # loop time of the last unary request's arrival
        self._costs: deque[tuple[int, float]] = deque(maxlen=COST_HISTORY)  # (windows, compute s)
        self._fixed_s = self._per_window_s = 0.0  # a batch's cost fitted on _costs (0 before any)
        self._passed_over = 0  # batches in a row that took no stream window while streams waited
        self._wake = asyncio.Event()
        self._closing = False
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pepnet-onnxruntime")
        self._worker = asyncio.get_running_loop().create_task(self._work(), name="pepnet-batcher")

    def submit(
        self, points: list[npt.NDArray[np.float32]], deadline: float, stream: Hashable | None = None
    ) -> list[asyncio.Future[Result]]:
        """Queue windows (all or none); their futures resolve in the order given. `stream`: the
        stream they come from (its windows share one turn; each one uses a place the stream took);
        None: a request of its own."""
        if self._closing:
            raise ServeError("not_ready", "server: shutting down, no new windows are accepted")
        if self._queued + len(points) > self.queue_size:
            raise ServeError(
                "queue_full",
                f"server: the queue holds {self._queued} of {self.queue_size} windows; retry later",
            )
        loop = asyncio.get_running_loop()
        now = loop.time()
        if stream is None:
            self._unary_at = now
            queue = self._requests.setdefault(object(), deque())
        else:
            queue = self._streams.setdefault(stream, deque())
        futures = []
        for p in points:
            item = _Item(p, deadline, now, loop.create_future(), stream is not None)
            queue.append(item)
            futures.append(item.future)
        self._count(len(points))
        self._wake.set()
        return futures

    async def stream_place(self) -> None:
        """A place in the streams' part of the queue, for the window a stream reads next."""
        await self._places.acquire()

    def give_place(self) -> None:
        """A place a stream took and does not use (its window was refused, or never came)."""
        self._places.release()

    def _count(self, queued: int) -> None:
        self._queued += queued
        self._metrics.queue_depth.set(self._queued)

    async def close(self) -> None:
        """Refuse new windows, answer the queued ones, stop the worker."""
        self._closing = True
        self._wake.set()
        await self._worker
        self._executor.shutdown(wait=True)

    async def _work(self) -> None:
        loop = asyncio.get_running_loop()
        answered_requests = False  # the last batch held request windows
        while True:
            while not self._queued:
                if self._closing:
                    return
                self._wake.clear()
                await self._wake.wait()
            sources = (*self._requests.values(), *self._streams.values())
            close_at = min(q[0].enqueued for q in sources) + self.max_delay_s
            await self._wait_until(lambda: self._queued >= self.max_batch, close_at)
            if answered_requests and self._streams and not self._requests:
                # a unary caller who sends its next request as soon as its answer came finds no
                # batch of stream windows just started
                idle_s = self._fixed_s + self._per_window_s
                await self._wait_until(lambda: bool(self._requests), loop.time() + GRACE_SHARE * idle_s)
            batch = self._take(loop.time())
            answered_requests = any(not item.from_stream for item in batch)
            if batch:
                await self._compute(batch)

    async def _wait_until(self, done: Callable[[], bool], until: float) -> None:
        """Returns when `done()` holds, at loop time `until`, or when the batcher closes."""
        loop = asyncio.get_running_loop()
        while not done() and not self._closing:
            remaining = until - loop.time()
            if remaining <= 0:
                return
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), remaining)
            except TimeoutError:
                return

    def _take(self, now: float) -> list[_Item]:
        """Up to max_batch windows, in turns: a request's, a stream's, a request's... (one kind alone
        when the other has none queued, or the streams' room in this batch is used); a source's next
        turn comes after the others' of its kind."""
        batch: list[_Item] = []
        taken = streamed = 0
        room = self._stream_room(now, sum(len(q) for q in self._requests.values()))
        streams_waited = bool(self._streams)
        requests_turn = True
        while len(batch) < self.max_batch:
            streams = bool(self._streams) and streamed < room
            if not (self._requests or streams):
                break
            requests_turn = (requests_turn and bool(self._requests)) or not streams
            ring = self._requests if requests_turn else self._streams
            requests_turn = not requests_turn
            source, queue = next(iter(ring.items()))
            del ring[source]
            while queue and len(batch) < self.max_batch:
                item = queue.popleft()
                taken += 1
                if item.future.done():  # the caller gave up
                    pass
                elif item.deadline <= now:
                    passed = ServeError("deadline", "server: the deadline passed while queued")
                    item.future.set_exception(passed)
                else:
                    batch.append(item)
                    streamed += item.from_stream
                if item.from_stream:
                    self._places.release()
                    break
            if queue:
                ring[source] = queue  # to the back of the turn order
        self._count(-taken)
        if streams_waited:
            self._passed_over = 0 if streamed else self._passed_over + 1
        return batch

    def _unary_around(self, now: float) -> bool:
        return bool(self._requests) or now - self._unary_at <= UNARY_RECENT_S

    def _stream_room(self, now: float, unary: int) -> int:
        """The stream windows the next batch may take, with `unary` request windows queued: all of
        max_batch without unary callers around; else as many as compute in STREAM_EXTRA of an idle
        batch's time, and at least one without requests queued or when the streams were passed
        over STREAM_TURN times."""
        if not self._unary_around(now):
            return self.max_batch
        fixed, per_window = self._fixed_s, self._per_window_s
        room = int(STREAM_EXTRA * (fixed + per_window) / per_window + 1e-9) if per_window > 0 else 0
        least = 0 if unary and self._passed_over < STREAM_TURN else 1
        return min(self.max_batch, max(room, least))

    def _fit_cost(self) -> None:
        """A batch's compute seconds, fixed and per window, fitted on the recent batches (per window
        only, when they all had one size)."""
        sizes, seconds = (np.array(c, dtype=np.float64) for c in zip(*self._costs, strict=True))
        mean = float(np.mean(seconds / sizes))
        if sizes.min() == sizes.max():
            self._fixed_s, self._per_window_s = 0.0, mean
            return
        per_window, fixed = np.polyfit(sizes, seconds, 1)
        # a noisy fit: the cost per window at least 1% of the mean, the fixed cost not negative
        self._fixed_s, self._per_window_s = max(float(fixed), 0.0), max(float(per_window), 0.01 * mean)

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
        self._costs.append((len(batch), compute_s))
        self._fit_cost()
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
