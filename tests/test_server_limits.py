"""Resource limits against real servers on loopback: connection caps and timeouts on both doors,
the stream cap, the memory budget, REST clients that hang up, fractional grace periods and a body
that trickles in during the drain. Every test ends by checking that other clients are still
served."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time

import grpc
import httpx
import numpy as np
import pytest
from server_support import (
    ServerThread,
    metric,
    real_windows,
    serve_process,
    tiny_model,
    window_json,
    window_message,
)

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

CAP = 6
TIMEOUT = 0.6  # header, body and keep-alive time limits of the `limited` server


@pytest.fixture(scope="module")
def limited():
    s = ServerThread(
        http_max_connections=CAP,
        http_probe_connections=0,  # a connection over the cap is refused at once, whatever it asks
        grpc_max_connections=CAP,
        grpc_max_streams=2,
        header_timeout_s=TIMEOUT,
        http_body_timeout_s=TIMEOUT,
        http_keepalive_timeout_s=TIMEOUT,
    )
    yield s
    s.stop()


def connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=5)


def read_all(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    return data


def answer(raw: bytes) -> tuple[int, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


def served(s: ServerThread) -> None:
    """Both doors still answer a real window."""
    reply = httpx.post(f"{s.url}/v1/poses", json=window_json(real_windows()[0]), timeout=30)
    assert reply.status_code == 200, reply.text
    with grpc.insecure_channel(s.target, options=[("grpc.use_local_subchannel_pool", 1)]) as ch:
        pb_grpc.PoseServiceStub(ch).Predict(
            pb.PredictRequest(windows=[window_message(real_windows()[0])]), timeout=30
        )


def test_rest_connections_over_the_cap_are_refused_with_json_and_logged_once(limited, caplog):
    caplog.set_level(logging.WARNING, logger="pepnet.server")
    port = limited.server.http_port
    silent = [connect(port) for _ in range(CAP)]
    time.sleep(0.1)
    refused = [read_all(connect(port)) for _ in range(5)]
    for raw in refused:
        status, body = answer(raw)
        assert status == 503 and body["reason"] == "too_many_connections", raw
        assert b"retry-after: 1" in raw.lower()
    assert len([r for r in caplog.records if r.getMessage() == "connections full"]) == 1
    # the silent connections get the header time limit: closed with 408, so the door frees up
    for sock in silent:
        status, body = answer(read_all(sock))
        assert (status, body["reason"], body["field"]) == (408, "timeout", "headers")
    served(limited)
    text = httpx.get(f"{limited.url}/metrics").text
    assert (
        metric(text, "pepnet_errors_total", door="rest", route="connection", reason="too_many_connections")
        == 5
    )


def test_slow_headers_are_cut_off(limited):
    sock = connect(limited.server.http_port)
    start = time.monotonic()
    with pytest.raises((BrokenPipeError, ConnectionResetError)):
        for byte in b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 100:
            sock.send(bytes([byte]))
            time.sleep(0.05)
    assert time.monotonic() - start < TIMEOUT + 2
    served(limited)


def test_a_body_that_never_ends_gets_408(limited):
    sock = connect(limited.server.http_port)
    sock.sendall(
        b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b'Transfer-Encoding: chunked\r\n\r\n5\r\n{"t":\r\n'
    )
    start = time.monotonic()
    status, body = answer(read_all(sock).split(b"\r\n0\r\n")[0].replace(b"Transfer-Encoding: chunked", b""))
    assert (status, body["reason"], body["field"]) == (408, "timeout", "body")
    assert time.monotonic() - start < TIMEOUT + 2
    served(limited)


def test_idle_keep_alive_connections_close(limited):
    sock = connect(limited.server.http_port)
    sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\n\r\n")
    start = time.monotonic()
    raw = read_all(sock)  # the answer, then the server closes the idle connection
    assert raw.startswith(b"HTTP/1.1 200") and time.monotonic() - start < TIMEOUT + 2


def test_silent_grpc_connections_are_closed_and_capped(limited):
    port = limited.server.grpc_port
    sock = connect(port)
    start = time.monotonic()
    read_all(sock)  # no HTTP/2 preface: closed after the handshake time limit
    assert time.monotonic() - start < TIMEOUT + 3
    channels = [
        grpc.insecure_channel(limited.target, options=[("grpc.use_local_subchannel_pool", 1)])
        for _ in range(CAP + 2)
    ]
    try:
        codes = []
        for ch in channels:
            try:
                pb_grpc.PoseServiceStub(ch).GetModelInfo(pb.GetModelInfoRequest(), timeout=5)
                codes.append("OK")
            except grpc.RpcError as err:
                codes.append(err.code().name)
        assert codes[:CAP] == ["OK"] * CAP and set(codes[CAP:]) <= {"UNAVAILABLE", "DEADLINE_EXCEEDED"}, codes
    finally:
        for ch in channels:
            ch.close()
    served(limited)


def test_streams_over_the_cap_are_refused(limited):
    with grpc.insecure_channel(limited.target) as ch:
        stub = pb_grpc.PoseServiceStub(ch)
        hold = threading.Event()

        def idle():
            hold.wait(30)
            return
            yield

        open_streams = [stub.StreamPoses(idle()) for _ in range(2)]
        deadline = time.monotonic() + 10
        while metric(httpx.get(f"{limited.url}/metrics").text, "pepnet_open_streams") < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with pytest.raises(grpc.RpcError) as info:
            list(stub.StreamPoses(iter([pb.StreamPosesRequest(window=window_message(real_windows()[0]))])))
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert dict(info.value.trailing_metadata())["pepnet-reason"] == "too_many_streams"
        hold.set()
        for stream in open_streams:
            assert list(stream) == []
    served(limited)


def test_the_memory_budget_refuses_what_does_not_fit():
    s = ServerThread(memory_budget_bytes=1024 * 1024, max_events=65536, max_body_bytes=8 * 1024 * 1024)
    try:
        w = real_windows()[0]
        big = {k: [int(v[0])] * 64_000 + v.tolist() for k, v in w.items()}  # 1.1 MB of JSON
        reply = httpx.post(f"{s.url}/v1/poses", json=big, timeout=30)
        assert reply.status_code == 429 and reply.json()["reason"] == "over_budget", reply.text
        assert reply.headers["retry-after"] == "1"
        assert s.engine.budget.used == 0  # given back
        served(s)
        assert s.engine.budget.used == 0
    finally:
        s.stop()


def test_clients_that_hang_up_cost_no_compute():
    # a long batching delay: the windows are still queued when their clients hang up (2 s: on a loaded
    # machine uvicorn took over 0.5 s to report one hang-up, and that window's batch ran)
    s = ServerThread(max_queue_delay_us=2_000_000, max_batch=64)
    try:
        body = json.dumps(window_json(real_windows()[0])).encode()
        request = (
            b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n" % len(body)
        ) + body
        for _ in range(10):
            with connect(s.server.http_port) as sock:
                sock.sendall(request)
        time.sleep(3.0)
        text = httpx.get(f"{s.url}/metrics").text
        assert metric(text, "pepnet_batch_size_count") == 0  # no batch ran
        assert metric(text, "pepnet_errors_total", door="rest", route="/v1/poses", reason="cancelled") == 10
        served(s)
    finally:
        s.stop()


def _post_all(url: str, count: int) -> tuple[list[int], list[threading.Thread]]:
    statuses: list[int] = []

    def post() -> None:
        reply = httpx.post(f"{url}/v1/poses", json=window_json(real_windows()[0]), timeout=30)
        statuses.append(reply.status_code)

    threads = [threading.Thread(target=post) for _ in range(count)]
    for t in threads:
        t.start()
    return statuses, threads


def _wait_in_flight(s: ServerThread, count: int) -> None:
    deadline = time.monotonic() + 20
    while metric(httpx.get(f"{s.url}/metrics").text, "pepnet_in_flight", door="rest") < count + 1:
        assert time.monotonic() < deadline, "requests never arrived"
        time.sleep(0.02)


def test_a_grace_period_under_a_second_lets_in_flight_requests_finish():
    # the grace reaches uvicorn as a float: int(0.9) = 0 s would cancel every in-flight request into a 500
    s = ServerThread(grace_period_s=0.9, max_queue_delay_us=100_000)
    statuses, threads = _post_all(s.url, 2)
    _wait_in_flight(s, 2)
    s.stop()
    for t in threads:
        t.join(30)
    assert statuses == [200] * 2


def test_a_body_trickling_in_during_the_drain_gets_503_and_does_not_hold_it():
    s = ServerThread(grace_period_s=20)
    sock = connect(s.server.http_port)
    sock.sendall(
        b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 1000\r\n\r\n{"
    )
    time.sleep(0.2)
    start = time.monotonic()
    stopper = threading.Thread(target=s.stop)
    stopper.start()
    status, body = answer(read_all(sock))
    stopper.join(30)
    assert (status, body["reason"]) == (503, "not_ready") and "shutting down" in body["error"]
    assert time.monotonic() - start < 5  # not the 20 s grace period


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS"))


def _big_window(events: int = 65536) -> dict[str, np.ndarray]:
    w = real_windows()[0]
    return {k: np.sort(np.resize(v, events)) if k == "t" else np.resize(v, events) for k, v in w.items()}


@pytest.mark.slow
def test_streams_that_never_read_cannot_push_memory_past_the_budget():
    budget = 16 * 1024 * 1024
    server = serve_process(
        "--model",
        str(tiny_model()),
        env={
            "PEPNET_MEMORY_BUDGET_BYTES": str(budget),
            "PEPNET_MAX_EVENTS": "65536",
            "PEPNET_ACCESS_LOG": "0",
        },
    )
    stop = threading.Event()
    message = window_message(_big_window())  # 852 KB

    def windows():
        while not stop.is_set():
            yield pb.StreamPosesRequest(window=message)

    try:
        port = server.wait_for("listening")["grpc_port"]
        server.wait_for("ready")
        before = _rss_mib(server.proc.pid)
        options = [("grpc.use_local_subchannel_pool", 1), ("grpc.max_send_message_length", 8 << 20)]
        channels = [grpc.insecure_channel(f"127.0.0.1:{port}", options=options) for _ in range(4)]
        calls = [pb_grpc.PoseServiceStub(ch).StreamPoses(windows()) for ch in channels for _ in range(2)]
        growth = []
        for _ in range(6):  # 8 streams, none reading a pose: 40-55 MiB each before the budget
            time.sleep(1)
            growth.append(_rss_mib(server.proc.pid) - before)
        assert max(growth) < 128, growth
    finally:
        stop.set()
        server.close()
    for call in calls:
        call.cancel()


def test_what_the_grace_period_does_not_finish_gets_a_json_503():
    s = ServerThread(grace_period_s=0.3, max_queue_delay_us=3_000_000, max_batch=64)  # batches wait 3 s
    replies: list[httpx.Response] = []

    def post() -> None:
        replies.append(httpx.post(f"{s.url}/v1/poses", json=window_json(real_windows()[0]), timeout=30))

    thread = threading.Thread(target=post)
    thread.start()
    _wait_in_flight(s, 1)
    s.stop()
    thread.join(30)
    (reply,) = replies
    assert reply.status_code == 503 and reply.json()["reason"] == "not_ready", reply.text
    assert "grace period" in reply.json()["error"]
