"""Big JSON bodies are parsed in a parser process (server/parsing.py), against a real server: the
same poses and the same error messages as parsing in the server's own process, and a parser process
that dies is replaced. How much this spares the health checks is measured in bench/bench_health.py,
not here."""

from __future__ import annotations

import asyncio
import functools
import os
import signal
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest
from server_support import (
    ServerThread,
    metric,
    pose_array,
    real_windows,
    serve_process,
    tiny_model,
    window_json,
    window_message,
)

from pepnet.server import rest
from pepnet.server.core import ServeError
from pepnet.server.parsing import ParsePool
from pepnet.server.proto_gen import pose_service_pb2 as pb

PROTOBUF = "application/x-protobuf"


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_events=65536)
    yield s
    s.stop()


def big_window(events: int, shift: int = 0) -> dict[str, np.ndarray]:
    """A valid window of `events` real events (the fixture's repeated, in time order)."""
    w = real_windows()[shift]
    return {k: np.sort(np.resize(v, events)) if k == "t" else np.resize(v, events) for k, v in w.items()}


def parses(s: ServerThread, where: str) -> float:
    return metric(s.engine.metrics.render().decode(), "pepnet_body_parses_total", where=where)


def post(s: ServerThread, body: bytes, media: str = "application/json") -> httpx.Response:
    return httpx.post(f"{s.url}/v1/poses", content=body, headers={"Content-Type": media}, timeout=60)


def inline_error(s: ServerThread, body: bytes) -> str:
    """The message parsing the body in this process gives (what the server said before the pool)."""
    with pytest.raises(ServeError) as err:
        rest.decode_poses("application/json", body, s.engine.limits, s.engine.settings.model_name)
    return err.value.message


def test_a_big_json_body_gets_the_poses_of_the_same_windows_parsed_inline(server):
    windows = [big_window(30_000, i) for i in range(3)]  # about 1.8 MB of JSON
    body = orjson.dumps({"windows": [window_json(w, seq=i) for i, w in enumerate(windows)]})
    before = parses(server, "process")
    r = post(server, body)
    assert r.status_code == 200, r.text
    assert parses(server, "process") == before + 1
    # the same windows as protobuf, parsed in the server's own process (its parse thread)
    binary = pb.PredictRequest(windows=[window_message(w, i) for i, w in enumerate(windows)])
    reply = pb.PredictResponse.FromString(post(server, binary.SerializeToString(), PROTOBUF).content)
    poses = r.json()["poses"]
    assert [p["seq"] for p in poses] == [0, 1, 2]
    assert [p["timestamp_us"] for p in poses] == [int(w["t"][-1]) for w in windows]
    np.testing.assert_array_equal(
        np.stack([pose_array(p) for p in poses]), np.stack([pose_array(p) for p in reply.poses])
    )


@pytest.mark.parametrize(
    "case",
    [
        "x out of range in the third window",
        "a timestamp that goes back",
        "NaN where an integer belongs",
        "cut short",
        "an integer of 5,000 digits",
    ],
)
def test_a_bad_big_json_body_gets_the_message_inline_parsing_gives(server, case):
    windows = [window_json(big_window(30_000, i)) for i in range(3)]
    if case.startswith("x out"):
        windows[2]["x"][17] = 240
    elif case.startswith("a timestamp"):
        windows[1]["t"][20_000] = 0
    body = orjson.dumps({"windows": windows})
    if case.startswith("NaN"):
        body = body.replace(b'"y":[', b'"y":[NaN,', 1)
    elif case == "cut short":
        body = body[: len(body) // 2]
    elif case.startswith("an integer"):
        body = body.replace(b'"p":[', b'"p":[' + b"7" * 5000 + b",", 1)
    expected = inline_error(server, body)
    before = parses(server, "process")
    r = post(server, body)
    assert r.status_code == 400, r.text
    assert r.json()["error"] == expected
    assert parses(server, "process") == before + 1


def test_a_parser_process_killed_mid_body_gets_a_503_and_is_replaced(server):
    pool = server.engine.parsers
    (pid,) = pool.pids()
    body = orjson.dumps({"windows": [window_json(big_window(30_000))]})
    os.kill(pid, signal.SIGSTOP)  # the body waits in a worker that does not run
    replies: list[httpx.Response] = []
    sender = threading.Thread(target=lambda: replies.append(post(server, body)))
    before, restarts = parses(server, "process"), pool.restarts
    sender.start()
    deadline = time.monotonic() + 30
    while parses(server, "process") == before and time.monotonic() < deadline:
        time.sleep(0.01)  # counted when the job is handed to the pool, in the same loop step
    os.kill(pid, signal.SIGKILL)
    sender.join(60)
    (r,) = replies
    assert r.status_code == 503, r.text
    assert r.json()["reason"] == "not_ready" and r.headers["retry-after"] == "1"
    assert "parser process stopped" in r.json()["error"]
    assert pool.restarts == restarts + 1
    again = post(server, body)  # a new worker
    assert again.status_code == 200, again.text
    assert pool.pids() and pid not in pool.pids()


def test_without_parser_processes_the_server_parses_big_bodies_itself(monkeypatch, caplog):
    """Where the pool cannot start (no /dev/shm for its semaphores, as in a minimal sandbox), the server
    still serves: big bodies are parsed in its own thread, with one warning."""

    def no_semaphores(workers: int) -> ParsePool:
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr("pepnet.server.engine.ParsePool", no_semaphores)
    s = ServerThread(max_events=65536)
    try:
        assert s.engine.parsers is None
        assert any("parser processes unavailable" in r.getMessage() for r in caplog.records)
        window = big_window(40_000)
        body = orjson.dumps({"windows": [{k: v.tolist() for k, v in window.items()}]})
        assert len(body) > s.engine.settings.parse_offload_bytes
        answer = post(s, body)
        assert answer.status_code == 200, answer.text
        assert parses(s, "process") == 0 and parses(s, "thread") >= 1
    finally:
        s.stop()


def test_a_parser_process_that_died_idle_is_replaced_before_the_next_body():
    async def main() -> None:
        pool = ParsePool(1)
        try:
            await pool.start()
            (pid,) = pool.pids()
            os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 30
            while not pool._pool._broken and time.monotonic() < deadline:  # the executor noticed
                await asyncio.sleep(0.01)
            assert await pool.run(functools.partial(sum, [1, 2, 3])) == 6
            assert pool.restarts == 1 and pid not in pool.pids()
        finally:
            pool.close()

    asyncio.run(main())


def descendants(pid: int) -> set[int]:
    """The processes below `pid` (children, theirs, ...), from /proc."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parents[int(stat.parent.name)] = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError):
            continue  # gone meanwhile
    found, todo = set(), [pid]
    while todo:
        above = todo.pop()
        kids = [p for p, parent in parents.items() if parent == above]
        found.update(kids)
        todo += kids
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads /proc")
def test_a_killed_server_leaves_no_parser_process_behind():
    server = serve_process("--model", str(tiny_model()))
    try:
        server.wait_for("ready")
        below = descendants(server.proc.pid)  # the forkserver, its worker, the resource tracker
        assert len(below) >= 2, below
        server.proc.kill()  # no drain, no shutdown of the pool
        server.proc.wait(10)
        deadline = time.monotonic() + 30
        while (left := [p for p in below if Path(f"/proc/{p}").exists()]) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, [Path(f"/proc/{p}/cmdline").read_bytes()[:80] for p in left]
    finally:
        server.close()
