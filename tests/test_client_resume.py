"""The Python SDK's resumable streams against real `pepnet serve` processes: a server drained by SIGTERM
and another killed by SIGKILL in the middle of one stream of 300 windows, the first restarted on its
port; every window answered exactly once, in order, with onnxruntime's pose. Then backpressure, the
"latest" policy, deadlines and given-up windows, the caller's exceptions, and leaving a stream early."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from client_support import CLIENTS, Server, stream_windows
from pepnet_client import Backoff, Pose, PoseClient, PoseError, StreamSession, Window
from server_support import ServerThread, metric, real_windows

# Each server's part of the stream is more than a session's 32 windows in flight: A's drain answers
# what A had read, B has a full window in flight when it dies (the resends), and what is left after
# the restart (100) holds the resends and windows that only the restarted A sees.
TERM_AT, KILL_AT, COUNT = 100, 200, 300
NODE = shutil.which("node")
DRIVER = CLIENTS / "typescript" / "dist" / "test" / "resume-driver.js"


def as_windows(events: list[dict[str, np.ndarray]]) -> list[Window]:
    return [Window.of(w["t"], w["x"], w["y"], w["p"], seq=i) for i, w in enumerate(events)]


def pose_row(p: Pose) -> list[float]:
    return [*p.translation, *p.quaternion, *p.euler]


class KillAndRestart:
    """The choreography of the SDKs' tests: two servers A and B; after TERM_AT answers A gets SIGTERM
    (it drains: answers what it read, ends the stream); after KILL_AT (B is serving the stream now)
    B gets SIGKILL and A is started again on its ports."""

    def __init__(self) -> None:
        self.a, self.b = Server().start(wait=False), Server().start(wait=False)
        for s in (self.a, self.b):
            assert s.process is not None
            s.process.wait_for("ready")

    def on_answer(self, answered: int) -> None:
        a, b = self.a.process, self.b.process
        assert a is not None and b is not None
        if answered == TERM_AT:
            a.proc.send_signal(signal.SIGTERM)
        if answered == KILL_AT:
            assert a.proc.wait(30) == 0  # the drained server exited cleanly
            b.proc.kill()
            self.a.start(wait=False)

    def check(self, targets: list[str]) -> None:
        assert targets[:2] == [self.a.target, self.b.target] and targets[-1] == self.a.target
        assert self.a.process is not None and any(self.a.process.logs("ready"))  # the restarted A served

    def close(self) -> None:
        self.a.close()
        self.b.close()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_and_sigkill_mid_stream_every_window_answered_exactly_once():
    events, expected = stream_windows(COUNT)
    windows = as_windows(events)
    pulled = []

    def source():
        for w in windows:
            pulled.append(w.seq)
            yield w

    answers: list[Pose | PoseError] = []
    servers = KillAndRestart()
    try:
        with PoseClient(grpc_target=servers.a.target) as client:
            session = client.stream(
                source(), fallback_targets=[servers.b.target], window_timeout_s=120, max_in_flight=32,
                backoff=Backoff(initial_s=0.05, max_s=0.5),
            )  # fmt: skip
            with session:
                for answer in session:
                    answers.append(answer)
                    servers.on_answer(len(answers))
                stats = session.stats
        servers.check(stats.targets)
    finally:
        servers.close()
    assert all(isinstance(x, Pose) for x in answers), [x for x in answers if not isinstance(x, Pose)][:3]
    assert [x.seq for x in answers] == list(range(COUNT))  # each window once, in order, none lost
    assert [x.timestamp_us for x in answers] == [w.timestamp_us for w in windows]
    np.testing.assert_allclose([pose_row(x) for x in answers], expected, atol=1e-5)
    assert pulled == list(range(COUNT))  # each window taken from the caller once
    assert stats.gave_up == 0 and stats.poses == COUNT
    assert stats.resent > 0  # the windows B had taken when it died went again to the restarted A
    assert stats.max_buffered <= 32


@pytest.mark.skipif(
    NODE is None or not DRIVER.is_file(), reason="node or the built TypeScript SDK is missing"
)
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_typescript_session_sigterm_and_sigkill_mid_stream(tmp_path: Path):
    from server_support import real_windows as distinct

    (tmp_path / "windows.json").write_text(
        json.dumps([{k: v.tolist() for k, v in w.items()} for w in distinct()])
    )
    env = {"PATH": str(Path(NODE).parent)}  # type: ignore[arg-type]
    last = drive_external_session([str(NODE), str(DRIVER)], tmp_path / "windows.json", env)
    stats = last["stats"]
    assert stats["gaveUp"] == 0 and stats["poses"] == COUNT
    assert stats["resent"] > 0 and stats["maxBuffered"] <= 32


def drive_external_session(argv: list[str], windows: Path, env: dict[str, str] | None = None) -> dict:
    """Run another SDK's resume driver (TypeScript, C++) through a kill and a restart; check its poses.

    The driver streams COUNT windows to the targets in PEPNET_RESUME_TARGETS and prints one JSON line
    per answer ({"seq", "t", "pose"}), then a last line with its session's "stats" and "pulled".
    Returns that last line for the SDK's own stats names.
    """
    events, expected = stream_windows(COUNT)
    servers = KillAndRestart()
    lines = []
    try:
        env = {
            **(env or {}),
            "PEPNET_RESUME_TARGETS": f"{servers.a.target},{servers.b.target}",
            "PEPNET_RESUME_WINDOWS": str(windows),
            "PEPNET_RESUME_COUNT": str(COUNT),
        }
        with subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env=env) as driver:
            assert driver.stdout is not None
            for line in driver.stdout:
                lines.append(json.loads(line))
                servers.on_answer(len(lines))
            assert driver.wait(60) == 0
        *answers, last = lines
        servers.check(last["stats"]["targets"])
    finally:
        servers.close()
    assert all("pose" in a for a in answers), [a for a in answers if "pose" not in a][:3]
    assert [a["seq"] for a in answers] == list(range(COUNT))  # each window once, in order, none lost
    assert [a["t"] for a in answers] == [int(w["t"][-1]) for w in events]
    np.testing.assert_allclose([a["pose"] for a in answers], expected, atol=1e-5)
    assert last["pulled"] == list(range(COUNT))  # each window taken from the source once
    return last


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=8, stream_max_in_flight=4)
    yield s
    s.stop()


def test_backpressure_pulls_lazily_and_bounds_the_buffer(server):
    windows = as_windows(real_windows())[:10]
    pulled = []
    peak = 0

    def source():
        for w in windows * 6:
            pulled.append(w.seq)
            yield w

    with PoseClient(grpc_target=server.target) as client:
        session = client.stream(source(), max_in_flight=3)
        got = 0
        for answer in session:
            assert isinstance(answer, Pose)
            got += 1
            peak = max(peak, len(pulled) - got)
            if got == 20:
                time.sleep(0.3)  # a slow consumer: nothing more is pulled meanwhile
                assert len(pulled) - got <= 3
        assert got == 60 and session.stats.max_buffered <= 3 and peak <= 3


def test_latest_policy_drops_stale_windows_and_counts_them(server):
    windows = as_windows(real_windows())
    total = 300

    def camera():  # produces far faster than the server answers
        for i in range(total):
            w = windows[i % len(windows)]
            yield Window(w.t, w.x, w.y, w.p, seq=i)
            time.sleep(0.0005)

    with PoseClient(grpc_target=server.target) as client:
        session = client.stream(camera(), policy="latest", max_in_flight=2, max_unsent=1)
        seqs = [a.seq for a in session if isinstance(a, Pose)]
    stats = session.stats
    assert stats.dropped > 0 and len(seqs) + stats.dropped == total
    assert stats.pulled == total  # every window taken from the caller, dropped ones too
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[-1] == total - 1  # the newest window is never dropped


def test_windows_given_up_after_their_deadline_are_reported_by_seq():
    windows = as_windows(real_windows())[:5]
    gone = Server()  # ports nobody listens on
    with PoseClient(grpc_target=gone.target) as client:
        t0 = time.monotonic()
        # retried quickly: the bound below times the give-ups, not the reconnect pace
        fast = Backoff(max_s=0.1)
        session = client.stream(iter(windows), window_timeout_s=0.5, max_in_flight=8, backoff=fast)
        answers = list(session)
    assert time.monotonic() - t0 < 10
    assert [(type(a), a.seq) for a in answers] == [(PoseError, w.seq) for w in windows]
    assert all(isinstance(a, PoseError) and a.reason == "gave_up" for a in answers)
    stats = session.stats  # a connection that never came up got at most one window, pulled for it
    assert stats.sent <= len(stats.targets) and stats.pulled == stats.gave_up == len(windows)


def test_stream_deadline_and_max_failures():
    windows = as_windows(real_windows())[:3]
    gone = Server()
    with PoseClient(grpc_target=gone.target) as client:
        session = client.stream(iter(windows), window_timeout_s=None, timeout_s=0.8)
        got: list[Pose | PoseError] = []
        with pytest.raises(PoseError) as caught:
            for a in session:
                got.append(a)
        assert caught.value.reason == "deadline_exceeded"
        assert [a.seq for a in got] == [w.seq for w in windows][: len(got)]
        assert all(isinstance(a, PoseError) and a.reason == "gave_up" for a in got)
        with pytest.raises(PoseError, match="connections failed in a row") as caught:
            list(client.stream(iter(windows), window_timeout_s=None, max_failures=3))
        assert caught.value.reason == "unavailable"


def test_the_callers_exception_comes_through_unchanged_after_the_answers(server):
    windows = as_windows(real_windows())[:4]

    class CameraUnplugged(RuntimeError):
        pass

    def source():
        yield from windows
        raise CameraUnplugged("usb: device 3 went away")

    answers = []
    with PoseClient(grpc_target=server.target) as client, pytest.raises(CameraUnplugged, match="device 3"):
        for a in client.stream(source()):
            answers.append(a)
    assert [a.seq for a in answers] == [w.seq for w in windows]  # what was taken was still answered


def test_breaking_out_of_a_stream_cancels_it_at_once(server):
    windows = as_windows(real_windows())
    stop = threading.Event()

    def endless():
        i = 0
        while not stop.is_set():
            w = windows[i % len(windows)]
            yield Window(w.t, w.x, w.y, w.p, seq=i)
            i += 1

    def open_streams() -> float:
        return metric(server.engine.metrics.render().decode(), "pepnet_open_streams")

    try:
        with PoseClient(grpc_target=server.target) as client:
            for n, _ in enumerate(client.stream(endless())):
                if n == 3:
                    break
            deadline = time.monotonic() + 5
            while open_streams() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert open_streams() == 0
    finally:
        stop.set()


def test_refused_windows_keep_their_place_and_are_not_retried(server):
    good = as_windows(real_windows())[:3]
    bad = Window.of(good[0].t, np.full(len(good[0]), 300), good[0].y, seq=7)
    with PoseClient(grpc_target=server.target) as client:
        session = client.stream(iter([good[0], bad, good[1]]))
        answers = list(session)
    assert [type(a) for a in answers] == [Pose, PoseError, Pose]
    err = answers[1]
    assert isinstance(err, PoseError) and err.seq == 7 and err.grpc_code == grpc.StatusCode.INVALID_ARGUMENT
    assert err.reason == "invalid_argument" and err.field == "x"  # the server's reason, from the wire
    assert session.stats.reconnects == 0 and session.stats.refused == 1


def test_a_full_queue_holds_a_stream_back_instead_of_refusing_its_windows():
    """A server whose queue holds 2 windows reads a burst of 12 from a stream only as places free up
    (a stream waits for its place in the queue; only unary calls get queue_full): each window is
    answered once, in order, none refused, none sent again."""
    busy = ServerThread(queue_size=2, max_batch=1, max_queue_delay_us=0)
    windows = as_windows(real_windows())[:12]
    try:
        with PoseClient(grpc_target=busy.target) as client:
            session = client.stream(
                iter(windows), max_in_flight=16, backoff=Backoff(initial_s=0.02, max_s=0.2)
            )
            answers = list(session)
        refused = metric(busy.engine.metrics.render().decode(), "pepnet_errors_total", door="grpc",
                         route="StreamPoses", reason="queue_full")  # fmt: skip
    finally:
        busy.stop()
    assert [type(a) for a in answers] == [Pose] * len(windows)
    assert [a.seq for a in answers] == [w.seq for w in windows]
    assert refused == 0 and session.stats.resent == 0 and session.stats.gave_up == 0


def test_session_checks_its_options():
    with pytest.raises(ValueError, match="max_in_flight: must be at least 1, got 0"):
        StreamSession([], ["127.0.0.1:1"], max_in_flight=0)
    with pytest.raises(ValueError, match="policy: must be 'all' or 'latest', got 'newest'"):
        StreamSession([], ["127.0.0.1:1"], policy="newest")  # type: ignore[arg-type]
