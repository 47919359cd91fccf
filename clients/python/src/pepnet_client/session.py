"""StreamSession: a gRPC pose stream that survives server drains, crashes and restarts.

Every window pulled from the caller goes into a bounded buffer and stays there
until its answer arrives. When the stream fails (the server drains on SIGTERM,
is killed, restarts, refuses a window with a retryable error such as
queue_full), the session reconnects with jittered exponential backoff, to the
next server of its list, and resends the buffered windows first. The server
answers a stream's windows in the order they were sent, so an answer always
belongs to the oldest unanswered window: each window gets exactly one answer,
in the order the caller gave them. The answer is a `Pose`, a `PoseError` with
the server's rule for a window it refused, or a `PoseError` with
`reason="gave_up"` for a window not answered within `window_timeout_s`.

Backpressure: at most `max_in_flight` windows are unanswered; the caller's
iterator is pulled only when a slot is free (policy "all"). Policy "latest"
pulls the caller's iterator eagerly in a thread (a live camera) and keeps at
most `max_unsent` windows waiting; when the server falls behind the oldest
waiting windows are dropped (`stats.dropped` counts them; they get no answer).
`filter`: a PoseFilter that smooths the poses yielded (refusals pass through).

Threads: the caller's thread runs the session loop and yields the answers;
gRPC's request thread pulls the caller's iterator (policy "all"); one reader
thread per call moves answers to the loop. Only the loop changes the buffer's
head; all state is guarded by one condition variable.
"""

from __future__ import annotations

import queue
import random
import threading
import time
from collections import deque
from collections.abc import Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypedDict, Unpack

import grpc

from pepnet_client.filter import PoseFilter
from pepnet_client.pose import Pose, PoseError
from pepnet_client.proto_gen import pose_service_pb2 as pb
from pepnet_client.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet_client.windower import Window

Policy = Literal["all", "latest"]
Answer = Pose | PoseError

# Window errors and call endings worth another try on a server (maybe another one).
RETRYABLE = {
    grpc.StatusCode.UNAVAILABLE,  # draining, killed, not yet listening, still loading
    grpc.StatusCode.RESOURCE_EXHAUSTED,  # queue_full
    grpc.StatusCode.DEADLINE_EXCEEDED,  # the server's own deadline for a window
    grpc.StatusCode.INTERNAL,  # a connection reset mid-call surfaces as INTERNAL or UNKNOWN
    grpc.StatusCode.UNKNOWN,
    grpc.StatusCode.ABORTED,
    grpc.StatusCode.CANCELLED,  # the server went away mid-call
}
_END = object()
# The server's reasons (WindowError.reason, the pepnet-reason trailer) that no retry can fix.
FINAL_REASONS = {
    "invalid_argument", "malformed", "unsupported_media_type", "unauthenticated", "unknown_model",
    "too_large",
}  # fmt: skip


def retryable(err: PoseError) -> bool:
    """Worth sending again (to this server later, or to another): the server was busy, going away,
    or gone; never a window or request that breaks a rule."""
    return err.grpc_code in RETRYABLE and err.reason not in FINAL_REASONS


@dataclass(frozen=True)
class Backoff:
    """Delay before the k-th consecutive failed attempt: min(max_s, initial_s * multiplier^(k-1)),
    times a uniform factor in [1 - jitter, 1 + jitter]."""

    initial_s: float = 0.05
    max_s: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.2

    def delay(self, failures: int, rng: random.Random) -> float:
        if failures <= 0:
            return 0.0
        base = min(self.max_s, self.initial_s * self.multiplier ** (failures - 1))
        return base * rng.uniform(1 - self.jitter, 1 + self.jitter)


@dataclass
class StreamStats:
    pulled: int = 0  # windows taken from the caller
    sent: int = 0  # window messages handed to gRPC, resends included
    resent: int = 0  # of which resends after a reconnect
    poses: int = 0
    refused: int = 0  # windows the server refused (a PoseError with its rule)
    gave_up: int = 0  # windows not answered in time (a PoseError, reason "gave_up")
    dropped: int = 0  # policy "latest": windows dropped unsent because the server fell behind
    reconnects: int = 0
    max_buffered: int = 0  # the most unanswered windows held at once
    targets: list[str] = field(default_factory=list)  # the target of each connection, in order


@dataclass
class _Entry:
    k: int  # position in pull order
    window: Window
    message: pb.StreamPosesRequest
    deadline: float  # time.monotonic() after which the window is given up
    sends: int = 0


class StreamOptions(TypedDict, total=False):
    """StreamSession's keyword arguments (their defaults are _Core's)."""

    metadata: Sequence[tuple[str, str]]
    credentials: grpc.ChannelCredentials | None
    max_in_flight: int
    policy: Policy
    max_unsent: int
    window_timeout_s: float | None
    timeout_s: float | None
    backoff: Backoff
    max_failures: int | None
    seed: int | None
    channel_options: Sequence[tuple[str, Any]]
    filter: PoseFilter | None


class StreamSession:
    """Iterate it for one answer per window (a `Pose` or a `PoseError`), in the caller's order.

    `targets`: gRPC targets ("host:port"), tried in turn. `max_in_flight`:
    unanswered windows at most. `window_timeout_s`: a window not answered this
    long after it was pulled is given up (None: never). `timeout_s`: the whole
    stream's deadline; when it passes, every unanswered window is given up and
    PoseError(reason="deadline_exceeded") is raised. `max_failures`: consecutive
    failed connections (no answer in between) before PoseError(reason="unavailable")
    is raised (None: no limit; deadlines still apply). An exception raised by the
    caller's iterator is raised here unchanged, after the windows already taken
    have been answered. Leaving the loop early (break, `close()`, the end of a
    `with` block) cancels the call at once.
    """

    def __init__(self, windows: Iterable[Window], targets: Sequence[str], **options: Unpack[StreamOptions]):
        self._core = _Core(windows, targets, **options)
        self._answers = self._core.run()

    @property
    def stats(self) -> StreamStats:
        return self._core.stats

    @property
    def buffered(self) -> int:
        """Windows pulled and not yet answered."""
        return len(self._core.buffer)

    def __iter__(self) -> Iterator[Answer]:
        return self

    def __next__(self) -> Answer:
        return next(self._answers)

    def __enter__(self) -> StreamSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # The session's threads hold the core, never this wrapper: a caller that breaks out of
        # `for answer in client.stream(...)` drops the last reference, and the call ends here.
        if hasattr(self, "_answers"):
            self.close()

    def close(self) -> None:
        """Cancel the call and stop pulling windows (idempotent)."""
        self._answers.close()
        self._core.shutdown()


class _Core:
    """The session's state and loop (see the module's docstring)."""

    def __init__(
        self,
        windows: Iterable[Window],
        targets: Sequence[str],
        *,
        metadata: Sequence[tuple[str, str]] = (),
        credentials: grpc.ChannelCredentials | None = None,
        max_in_flight: int = 32,
        policy: Policy = "all",
        max_unsent: int = 1,
        window_timeout_s: float | None = 10.0,
        timeout_s: float | None = None,
        backoff: Backoff = Backoff(),
        max_failures: int | None = None,
        seed: int | None = None,
        channel_options: Sequence[tuple[str, Any]] = (),
        filter: PoseFilter | None = None,
    ):
        if not targets:
            raise ValueError("targets: give at least one gRPC target")
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight: must be at least 1, got {max_in_flight}")
        if policy not in ("all", "latest"):
            raise ValueError(f"policy: must be 'all' or 'latest', got {policy!r}")
        if max_unsent < 1:
            raise ValueError(f"max_unsent: must be at least 1, got {max_unsent}")
        self.targets = list(targets)
        self.metadata = tuple(metadata)
        self.credentials = credentials
        self.max_in_flight, self.policy, self.max_unsent = max_in_flight, policy, max_unsent
        self.window_timeout_s, self.backoff, self.max_failures = window_timeout_s, backoff, max_failures
        self.channel_options = list(channel_options)
        self.filter = filter
        self.stats = StreamStats()
        self._rng = random.Random(seed)
        self._deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self._source = iter(windows)
        self._source_lock = threading.Lock()
        self._cv = threading.Condition()
        self.buffer: deque[_Entry] = deque()  # pulled, unanswered; buffer[0] has k == self._head
        self._head = self._tail = 0
        self._unsent: deque[Window] = deque()  # policy "latest": pulled, waiting for a slot
        self._source_done = False
        self._source_error: BaseException | None = None
        self._gen = 0  # the current call's number; older request iterators and readers stop
        self._sent: deque[int] = deque()  # k of each window sent on the current call, in order
        self._answers: queue.Queue[tuple[int, Any, Any]] = queue.Queue()
        self._call: Any = None
        self._channel: grpc.Channel | None = None
        self._target_index = 0
        self._closed = False
        if policy == "latest":
            threading.Thread(target=self._pump, name="pepnet-stream-pump", daemon=True).start()

    # --- the loop -------------------------------------------------------------------------------

    def run(self) -> Generator[Answer, None, None]:
        failures = 0  # consecutive connections that ended without an answer
        progress = False  # an answer arrived on the current connection
        retry_at = 0.0  # no connection before this time (backoff)
        try:
            while True:
                now = time.monotonic()
                if self._deadline is not None and now >= self._deadline:
                    self._drop_call()
                    yield from self._give_up(everything=True)
                    raise PoseError(
                        "stream: the stream's deadline passed; every unanswered window was given up",
                        reason="deadline_exceeded",
                        grpc_code=grpc.StatusCode.DEADLINE_EXCEEDED,
                    )
                yield from self._give_up()
                if self._finished():
                    if self._source_error is not None:
                        raise self._source_error
                    return
                if self._call is None and now >= retry_at:
                    self._connect()
                    progress = False
                try:
                    g, answer, error = self._answers.get(timeout=self._wait_s(retry_at))
                except queue.Empty:
                    continue
                if g != self._gen:
                    continue  # from a call given up on
                if answer is _END:
                    self._call = None
                    if error is None and self._finished():
                        continue
                    failed = None if error is None else PoseError.from_rpc(error)
                    if failed is not None and not retryable(failed):
                        raise failed
                    self._next_target()
                else:
                    out = self._take(answer)
                    if out is None:
                        continue
                    if not (isinstance(out, PoseError) and retryable(out)):
                        progress = True
                        failures = 0
                        yield self._answered(out)
                        continue
                    # e.g. queue_full: this window and the ones behind it go again, after a pause
                    self._drop_call()
                    failed = out
                # one schedule for both: the call ended early, or the server was busy for now
                failures = 0 if progress else failures + 1
                if self.max_failures is not None and failures >= self.max_failures:
                    self._drop_call()
                    yield from self._give_up(everything=True)
                    code = None if failed is None else failed.grpc_code
                    raise PoseError(
                        f"stream: {failures} connections failed in a row, the last with "
                        f"{code.name if code else 'an early end'}; every unanswered window was given up",
                        reason="unavailable",
                        grpc_code=code,
                    )
                hint = 0.0 if failed is None else failed.retry_after_s or 0.0
                retry_at = time.monotonic() + max(hint, self.backoff.delay(max(failures, 1), self._rng))
        finally:
            self.shutdown()

    def _answered(self, out: Answer) -> Answer:
        """The oldest window's answer, final: off the buffer, counted."""
        with self._cv:
            self.buffer.popleft()
            self._head += 1
            self._cv.notify_all()
        if isinstance(out, Pose):
            self.stats.poses += 1
            if self.filter is not None:
                out = self.filter.apply(out)
        else:
            self.stats.refused += 1
        return out

    def shutdown(self) -> None:
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._gen += 1
            self._cv.notify_all()
        self._drop_call()
        if self._channel is not None:
            self._channel.close()
            self._channel = None

    def _finished(self) -> bool:
        with self._cv:
            return self._source_done and not self.buffer and not self._unsent

    def _wait_s(self, retry_at: float) -> float:
        """How long the loop may block for an answer: until the next deadline or reconnect."""
        now = time.monotonic()
        until = [now + 0.5]  # the source may finish while no call is open
        if self._call is None:
            until.append(retry_at)
        if self.buffer:
            until.append(self.buffer[0].deadline)
        if self._deadline is not None:
            until.append(self._deadline)
        return max(0.0, min(until) - now)

    def _take(self, answer: pb.StreamPosesResponse) -> Answer | None:
        """The answer for the oldest window sent on this call; None for a window given up already."""
        with self._cv:
            k = self._sent.popleft()
            if k < self._head:
                return None
            entry = self.buffer[0]
        if answer.HasField("pose"):
            if answer.pose.seq != entry.window.seq:
                raise PoseError(
                    f"stream: the server answered seq {answer.pose.seq} where seq {entry.window.seq} "
                    "was due (answers must come in the order sent)",
                    reason="internal",
                )
            return Pose.from_message(answer.pose)
        return PoseError.from_window_error(answer.error)

    def _give_up(self, everything: bool = False) -> Iterator[PoseError]:
        """Report the oldest windows whose time ran out (or all unanswered ones)."""
        out = []
        with self._cv:
            now = time.monotonic()
            while self.buffer and (everything or self.buffer[0].deadline <= now):
                entry = self.buffer.popleft()
                self._head += 1
                out.append(entry)
            if out:
                self._cv.notify_all()
        for entry in out:
            self.stats.gave_up += 1
            waited = "" if everything else f" within {self.window_timeout_s} s"
            yield PoseError(
                f"window {entry.window.seq}: not answered{waited}; given up",
                reason="gave_up",
                seq=entry.window.seq,
            )

    # --- connections ----------------------------------------------------------------------------

    def _connect(self) -> None:
        target = self.targets[self._target_index]
        if self._channel is None:
            options = [("grpc.initial_reconnect_backoff_ms", 100), ("grpc.max_reconnect_backoff_ms", 1000)]
            options += self.channel_options
            self._channel = (
                grpc.secure_channel(target, self.credentials, options)
                if self.credentials
                else grpc.insecure_channel(target, options)
            )
        stub = pb_grpc.PoseServiceStub(self._channel)
        with self._cv:
            self._gen += 1
            g = self._gen
            self._sent = deque()
            self._cv.notify_all()
        if self.stats.targets:
            self.stats.reconnects += 1
        self.stats.targets.append(target)
        timeout = None if self._deadline is None else max(0.001, self._deadline - time.monotonic())
        call = stub.StreamPoses(self._requests(g), metadata=self.metadata, timeout=timeout)
        self._call = call
        threading.Thread(target=self._read, args=(g, call), name="pepnet-stream-reader", daemon=True).start()

    def _read(self, g: int, call: Any) -> None:
        try:
            for answer in call:
                self._answers.put((g, answer, None))
        except grpc.RpcError as err:
            self._answers.put((g, _END, err))
            return
        self._answers.put((g, _END, None))

    def _drop_call(self) -> None:
        """Give up the current call: its request iterator and reader stop, later answers are ignored."""
        with self._cv:
            self._gen += 1
            self._cv.notify_all()
        call, self._call = self._call, None
        if call is not None:
            call.cancel()

    def _next_target(self) -> None:
        """After a failure: a fresh channel to the next target (gRPC's own reconnect backoff is
        slower than ours, and a dead server's channel would keep failing fast)."""
        if self._channel is not None:
            self._channel.close()
            self._channel = None
        self._target_index = (self._target_index + 1) % len(self.targets)

    def _requests(self, g: int) -> Iterator[pb.StreamPosesRequest]:
        """The windows of call `g`: the buffered ones again, then new ones while slots are free.
        Runs in gRPC's request thread; never raises (the caller's exception is kept for the loop)."""
        with self._cv:
            cursor = self._head
        while True:
            pull = False
            with self._cv:
                while True:
                    if self._gen != g or self._closed:
                        return
                    cursor = max(cursor, self._head)
                    if cursor < self._tail:
                        entry = self.buffer[cursor - self._head]
                        break
                    if self._tail - self._head >= self.max_in_flight:
                        self._cv.wait()
                        continue
                    if self._unsent:
                        self._admit(self._unsent.popleft())
                        continue
                    if self._source_done:
                        return  # half-close: the server answers the rest and ends the call
                    if self.policy == "latest":
                        self._cv.wait()
                        continue
                    pull = True
                    break
            if pull:
                self._pull(g)
                continue
            with self._cv:
                if self._gen != g:
                    return
                self._sent.append(cursor)
                entry.sends += 1
                self.stats.sent += 1
                self.stats.resent += entry.sends > 1
            cursor += 1
            yield entry.message

    def _admit(self, window: Window) -> None:
        """Into the buffer (under the lock): from now on the window is answered or given up."""
        deadline = float("inf") if self.window_timeout_s is None else time.monotonic() + self.window_timeout_s
        message = pb.StreamPosesRequest(window=window.encode())
        self.buffer.append(_Entry(self._tail, window, message, deadline))
        self._tail += 1
        self.stats.max_buffered = max(self.stats.max_buffered, len(self.buffer))
        self._cv.notify_all()

    def _pull(self, g: int) -> None:
        """One window from the caller's iterator (policy "all"), one puller at a time."""
        with self._source_lock:
            with self._cv:
                if self._gen != g or self._source_done or self._closed:
                    return
            try:
                window = next(self._source)
            except StopIteration:
                self._end_source(None)
                return
            except Exception as err:  # the caller's own error: raised unchanged by the loop
                self._end_source(err)
                return
            with self._cv:
                self.stats.pulled += 1
                self._admit(window)

    def _pump(self) -> None:
        """Policy "latest": pull the caller's iterator as fast as it yields; keep the newest windows."""
        while True:
            try:
                window = next(self._source)
            except StopIteration:
                self._end_source(None)
                return
            except Exception as err:
                self._end_source(err)
                return
            with self._cv:
                if self._closed:
                    return
                self.stats.pulled += 1
                if len(self._unsent) >= self.max_unsent:
                    self._unsent.popleft()
                    self.stats.dropped += 1
                self._unsent.append(window)
                self._cv.notify_all()

    def _end_source(self, err: BaseException | None) -> None:
        with self._cv:
            self._source_done = True
            self._source_error = err
            self._cv.notify_all()
        self._answers.put((-1, None, None))  # wake the loop
