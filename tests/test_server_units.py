"""The batcher, a stream and validation on their own, without sockets: a fake model for the batcher,
a real engine (the tiny model in onnxruntime) with an in-memory request iterator for the stream."""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import numpy as np
import pytest
from server_support import N, real_windows, settings, window_message

from pepnet.server.batcher import Batcher
from pepnet.server.core import ServeError
from pepnet.server.engine import Engine, wait_all
from pepnet.server.grpc_door import _Stream
from pepnet.server.httputil import parse_json
from pepnet.server.metrics import Metrics
from pepnet.server.model import Poses
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.validation import Limits, check_window, windows_from_json

LIMITS = Limits(min_events=4, max_events=8, max_windows=2, width=240, height=180, num_points=4)


class FakeModel:
    """Poses whose translation is the first point's x, so each answer can be traced to its window."""

    def __init__(self, gate: threading.Event | None = None):
        self.batches: list[int] = []
        self.gate = gate

    def __call__(self, events: np.ndarray) -> Poses:
        if self.gate is not None:
            self.gate.wait(10)
        self.batches.append(len(events))
        b = len(events)
        t = np.repeat(events[:, :1, 0], 3, axis=1)
        return Poses(t, np.zeros((b, 4), np.float32), np.zeros((b, 3), np.float32))


def _points(i: int) -> np.ndarray:
    return np.full((N, 3), i, np.float32)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_batches_fill_up_to_max_batch_and_answers_keep_their_windows():
    async def main() -> None:
        model = FakeModel()
        b = Batcher(model, Metrics(), max_batch=4, max_delay_s=0.05, queue_size=16)
        loop = asyncio.get_running_loop()
        futures = b.submit([_points(i) for i in range(10)], loop.time() + 5)
        results = await wait_all(futures, loop.time() + 5)
        await b.close()
        assert [float(r.translation[0]) for r in results] == list(range(10))
        assert model.batches == [4, 4, 2] and [r.batch_size for r in results] == [4] * 8 + [2] * 2

    run(main())


def test_a_submit_that_does_not_fit_is_refused_whole():
    async def main() -> None:
        gate = threading.Event()
        b = Batcher(FakeModel(gate), Metrics(), max_batch=1, max_delay_s=0, queue_size=3)
        loop = asyncio.get_running_loop()
        first = b.submit([_points(0)] * 3, loop.time() + 5)
        with pytest.raises(ServeError) as info:
            b.submit([_points(1)] * 2, loop.time() + 5)
        assert info.value.reason == "queue_full" and "holds 3 of 3" in info.value.message
        gate.set()
        await wait_all(first, loop.time() + 5)
        await b.close()
        with pytest.raises(ServeError, match="shutting down"):
            b.submit([_points(2)], loop.time() + 5)

    run(main())


def test_expired_and_abandoned_windows_cost_no_compute():
    async def main() -> None:
        gate = threading.Event()
        model = FakeModel(gate)
        b = Batcher(model, Metrics(), max_batch=1, max_delay_s=0, queue_size=8)
        loop = asyncio.get_running_loop()
        busy = b.submit([_points(0)], loop.time() + 5)  # holds the model until the gate opens
        await asyncio.sleep(0.05)
        expired = b.submit([_points(1)], loop.time() + 0.01)
        abandoned = b.submit([_points(2)], loop.time() + 5)
        abandoned[0].cancel()
        await asyncio.sleep(0.05)
        gate.set()
        await wait_all(busy, loop.time() + 5)
        with pytest.raises(ServeError) as info:
            await wait_all(expired, loop.time() + 5)
        assert info.value.reason == "deadline"
        await b.close()
        assert model.batches == [1]  # only the first window was computed

    run(main())


class CostModel(FakeModel):
    """A model whose batch costs `fixed` + `per_window` x its windows, in seconds."""

    def __init__(self, fixed: float, per_window: float):
        super().__init__()
        self.fixed, self.per_window = fixed, per_window

    def __call__(self, events: np.ndarray) -> Poses:
        time.sleep(self.fixed + self.per_window * len(events))
        return super().__call__(events)


@pytest.mark.parametrize(
    "fixed, per_window, most",
    # CPU-like: a window costs most of a batch (a request alone, or with 1 stream window when the
    # streams' turn came); GPU-like: half an idle batch's time holds 20 stream windows by the true
    # costs, and the fit on slept times moves that (28 on a loaded machine), but well short of 32
    [(0.002, 0.01, {2}), (0.02, 0.0005, set(range(12, 32)))],
    ids=["per-window-cost", "fixed-cost"],
)
def test_while_a_unary_caller_is_around_batches_take_stream_windows_for_one_idle_batch(
    fixed, per_window, most
):
    async def main() -> None:
        model = CostModel(fixed, per_window)
        b = Batcher(model, Metrics(), max_batch=32, max_delay_s=0, queue_size=256, stream_share=1.0)
        loop = asyncio.get_running_loop()
        streams = [b.submit([_points(s)] * 24, loop.time() + 30, stream=s) for s in range(8)]
        await streams[0][0]  # no unary caller yet: a full batch of stream windows
        assert model.batches == [32]
        sizes = []
        for i in range(9):  # one after the other, as soon as the answer came
            (result,) = await wait_all(b.submit([_points(100 + i)], loop.time() + 30), loop.time() + 30)
            sizes.append(result.batch_size)
        for future in (f for futures in streams for f in futures):
            future.cancel()
        await b.close()
        # the first request waits for the full batch computing (no unary caller was around), alone in
        # its batch (one batch size seen: the cost looks all per window); then the cost is fitted
        assert sizes[0] == 1 and max(sizes[2:]) in most, (sizes, model.batches)
        if most == {2}:  # requests without a gap: every third batch still takes a stream window
            assert sizes[1:].count(2) >= 2, sizes
        assert max(model.batches[2:]) in most, model.batches

    run(main())


class _Context:
    """What _Stream reads of a grpc.aio context."""

    def time_remaining(self) -> float | None:
        return None


async def _requests(items: list[Any]) -> Any:
    for item in items:
        yield item


def test_a_stream_answers_in_order_with_errors_in_place_and_frees_its_budget():
    async def main() -> None:
        engine = Engine(settings())
        await engine.load()
        good = [window_message(w, seq=i) for i, w in enumerate(real_windows()[:3])]
        bad = window_message(real_windows()[3], seq=99)
        bad.x = bad.x[:-1]
        messages = [pb.StreamPosesRequest(window=w) for w in (good[0], bad, good[1], good[2])]
        call = engine.core.start("grpc", "StreamPoses")
        stream = _Stream(engine, call, _requests(messages), _Context())  # type: ignore[arg-type]
        answers = [a async for a in stream.responses()]
        await stream.close()
        assert [a.WhichOneof("result") for a in answers] == ["pose", "error", "pose", "pose"]
        assert [a.pose.seq if a.HasField("pose") else a.error.seq for a in answers] == [0, 99, 1, 2]
        assert answers[1].error.reason == "invalid_argument" and answers[1].error.field == "x"
        assert call.windows == 3 and stream.read == 4
        assert engine.budget.used == 0
        await engine.close()

    run(main())


def test_a_stream_whose_reader_fails_raises_instead_of_ending_ok():
    async def broken() -> Any:
        yield pb.StreamPosesRequest(window=window_message(real_windows()[0]))
        raise RuntimeError("transport gone")

    async def main() -> None:
        engine = Engine(settings())
        await engine.load()
        stream = _Stream(engine, engine.core.start("grpc", "StreamPoses"), broken(), _Context())  # type: ignore[arg-type]
        with pytest.raises(RuntimeError, match="transport gone"):
            [a async for a in stream.responses()]
        await stream.close()
        await engine.close()

    run(main())


def _arrays(**changes: Any) -> dict[str, np.ndarray]:
    base = {"t": np.arange(5) * 10, "x": np.arange(5), "y": np.arange(5), "p": np.array([0, 1, 0, 1, 1])}
    return {**base, **{k: np.asarray(v) for k, v in changes.items()}}


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"t": [], "x": [], "y": [], "p": []}, "t: a window must not be empty"),
        ({"x": [1, 2, 3, 4]}, "x: has 4 elements but t has 5"),
        (
            {"t": [0, 1, 2], "x": [0, 1, 2], "y": [0, 1, 2], "p": [0, 0, 0]},
            "t: a window needs at least 4 events, got 3",
        ),
        ({"t": [-1, 0, 1, 2, 3]}, "t: timestamps must be >= 0 microseconds, got -1 at index 0"),
        ({"t": [0, 5, 4, 6, 7]}, "t: timestamps must not decrease (time order), t[2] = 4 < t[1] = 5"),
        ({"x": [0, 1, 240, 3, 4]}, "x: must be in [0, 240) (sensor width), got 240 at index 2"),
        ({"y": [0, 1, 2, 3, 180]}, "y: must be in [0, 180) (sensor height), got 180 at index 4"),
        ({"p": [0, 1, 2, 1, 0]}, "p: polarity must be 0 or 1, got 2 at index 2"),
    ],
)
def test_each_window_rule_names_its_field(changes, message):
    with pytest.raises(ServeError) as info:
        check_window(_arrays(**changes), 0, LIMITS)
    assert info.value.message.startswith(message) and info.value.reason == "invalid_argument"


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({"windows": [{"t": [0] * 5, "x": [0] * 5, "y": [0] * 5, "q": 1}]}, "windows[0].q: extra inputs"),
        (
            {"windows": [{"t": [0] * 5, "x": [0.5] * 5, "y": [0] * 5}]},
            "windows[0].x[0]: input should be a valid integer, got 0.5",
        ),
        (
            {"windows": [{"t": [0] * 5, "x": [0] * 5, "y": [0] * 5}] * 3},
            "windows: a request may carry at most 2 windows, got 3",
        ),
        (
            {"t": [2**64] * 5, "x": [0] * 5, "y": [0] * 5},
            "t: integer out of range: must fit in 64 bits (int64), got 18446744073709551616 at index 0",
        ),
        (
            {"t": [0] * 5, "x": [0] * 5, "y": [0] * 5, "seq": 2**64},
            "seq: input should be less than or equal to",
        ),
        ([1, 2], "windows[0]: input should be a valid dictionary"),
        ("a window", "body: must be a window object"),
    ],
)
def test_json_errors_name_the_field(body, message):
    with pytest.raises(ServeError) as info:
        windows_from_json(body, LIMITS)
    assert info.value.message.startswith(message), info.value.message


@pytest.mark.parametrize(
    "body", [b"[" * 100_000 + b"]" * 100_000, b"[" + b"9" * 5000 + b"]", b"\xff\xfe", b"", b"{'a': 1}"]
)
def test_malformed_json_is_a_clean_refusal(body):
    with pytest.raises(ServeError) as info:
        parse_json(body)
    assert info.value.reason == "malformed" and info.value.message.startswith("body: malformed JSON")
    assert len(info.value.message) < 200
