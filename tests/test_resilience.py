"""One client must not deny the service to the others, against real servers on loopback: streams
that never read their poses, a trickled body after its 408, idle floods (per-address cap, the
connections kept for probes, the file limit) and the drain of streams at SIGTERM."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
from server_support import ServerThread, metric, real_windows, tiny_model, window_message

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

W = real_windows()[0]
# a client that does not read: grpc's own buffer for its answers is a few hundred bytes, so the
# server sees at once that its answers are not taken (default clients take 64 KiB first)
NOT_READING = [
    ("grpc.http2.lookahead_bytes", 128),
    ("grpc.http2.bdp_probe", 0),
    ("grpc.use_local_subchannel_pool", 1),
]


class Stalled:
    """`count` streams (8 per connection) that send `window` as fast as they may and read nothing;
    `options`: their channels' (NOT_READING, or grpc's defaults: a client whose 64 KiB window takes
    hundreds of answers first, so it streams at full rate for a while)."""

    def __init__(self, target: str, window: pb.EventWindow, count: int, options=NOT_READING):
        self.stop = threading.Event()
        message = pb.StreamPosesRequest(window=window)

        def requests():
            while not self.stop.is_set():
                yield message

        self.channels = [grpc.insecure_channel(target, options=options) for _ in range(-(-count // 8))]
        self.calls = [
            pb_grpc.PoseServiceStub(self.channels[i // 8]).StreamPoses(requests()) for i in range(count)
        ]

    def close(self) -> None:
        self.stop.set()
        for call in self.calls:
            call.cancel()
        for channel in self.channels:
            channel.close()


def predict_ms(stub: pb_grpc.PoseServiceStub, count: int) -> list[float]:
    request = pb.PredictRequest(windows=[window_message(W)])
    latencies = []
    for _ in range(count):
        t0 = time.perf_counter()
        stub.Predict(request, timeout=30)  # a refusal (queue_full, over_budget) fails the test
        latencies.append((time.perf_counter() - t0) * 1e3)
    return latencies


def metrics(s: ServerThread) -> str:
    return httpx.get(f"{s.url}/metrics", timeout=30).text


def wait_until(condition, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def test_streams_that_never_read_take_no_queue_room_or_latency_from_other_clients():
    # 16 streams x 2 windows in flight would fill a queue of 16: streams may take only half of it
    s = ServerThread(queue_size=16, stream_max_in_flight=2, max_batch=4)
    stalled = None
    try:
        with grpc.insecure_channel(s.target) as channel:
            stub = pb_grpc.PoseServiceStub(channel)
            idle = predict_ms(stub, 20)
            stalled = Stalled(s.target, window_message(W), 16)
            wait_until(lambda: metric(metrics(s), "pepnet_open_streams") == 16)
            predict_ms(stub, 3)  # while the streams' windows compute: taken, in the next batch
            # then every stream has answers its client does not read: no window of theirs is queued
            wait_until(lambda: metric(metrics(s), "pepnet_queue_depth") == 0)
            busy = predict_ms(stub, 20)
        # every call answered (the old server timed them out at 5 s), typically as fast as when idle:
        # the median against the idle p99, so that one slow call on a shared machine is not the verdict
        # (bench/bench_stalled.py measures the tail)
        assert np.median(busy) <= 2 * np.percentile(idle, 99), (idle, busy)
        assert metric(metrics(s), "pepnet_stream_windows_in_flight") <= 16 * 2
    finally:
        if stalled is not None:
            stalled.close()
        s.stop()


def test_streams_at_full_rate_leave_other_clients_short_batches():
    # grpc's default client window: the server reads these streams' windows for hundreds of answers,
    # so they keep the queue full; a Predict still waits for at most one short batch before its own
    s = ServerThread()
    stalled = None
    request = pb.PredictRequest(windows=[window_message(W)])
    try:
        with grpc.insecure_channel(s.target) as channel:
            stub = pb_grpc.PoseServiceStub(channel)
            idle = predict_ms(stub, 20)
            stalled = Stalled(s.target, window_message(W), 8, options=[("grpc.use_local_subchannel_pool", 1)])
            wait_until(lambda: metric(metrics(s), "pepnet_queue_depth") >= 32)  # a full batch queued
            busy, batches = [], []
            for _ in range(20):
                t0 = time.perf_counter()
                (pose,) = stub.Predict(request, timeout=30).poses
                busy.append((time.perf_counter() - t0) * 1e3)
                batches.append(pose.batch_size)
            assert metric(metrics(s), "pepnet_queue_depth") >= 8  # the streams were still sending
        # the Predict's batch holds its window and the few stream windows that compute in half an idle
        # batch's time (none to 3 here, by the fitted cost; the old server filled it to max_batch, 32:
        # each call took 2 batches of 32 windows, 20 times the idle one)
        assert np.median(batches) <= 4, (batches, busy, idle)
        assert np.median(busy) <= 2 * np.percentile(idle, 99), (idle, busy)
    finally:
        if stalled is not None:
            stalled.close()
        s.stop()


def _big(events: int = 65536, valid: bool = True) -> pb.EventWindow:
    w = {k: np.resize(v, events) for k, v in W.items()}
    w["t"] = np.sort(w["t"]) if valid else np.sort(w["t"])[::-1].copy()  # decreasing: refused
    return window_message(w)


def test_a_stream_that_never_reads_holds_only_its_share_of_the_budget_errors_too():
    # share: 8 MiB / 8 streams = 1 MiB, a window of 65536 events 852 KB: two windows, then it stops
    s = ServerThread(memory_budget_bytes=8 << 20, grpc_max_streams=8, max_events=65536)
    streams = []
    try:
        for valid in (True, False):
            streams.append(Stalled(s.target, _big(valid=valid), 1))
        wait_until(lambda: metric(metrics(s), "pepnet_stream_windows_in_flight") == 4)
        time.sleep(1.0)  # and no more are read
        assert metric(metrics(s), "pepnet_stream_windows_in_flight") == 4
        with grpc.insecure_channel(s.target, options=[("grpc.max_send_message_length", 8 << 20)]) as ch:
            pb_grpc.PoseServiceStub(ch).Predict(pb.PredictRequest(windows=[_big()]), timeout=30)  # fits
    finally:
        for stream in streams:
            stream.close()
        s.stop()


def _answer(sock: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        data += sock.recv(65536)
    return data


def test_a_trickled_body_gets_its_408_and_its_connection_is_closed():
    s = ServerThread(http_max_connections=1, http_probe_connections=0, http_body_timeout_s=0.5)
    try:
        sock = socket.create_connection(("127.0.0.1", s.server.http_port), timeout=5)
        sock.sendall(
            b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 100000\r\n\r\n{"
        )
        assert _answer(sock).startswith(b"HTTP/1.1 408")
        answered, closed = time.monotonic(), False
        sock.settimeout(0.05)
        while not closed and time.monotonic() - answered < 5:  # the client goes on trickling
            try:
                sock.send(b" ")
                closed = sock.recv(65536) == b""  # end of stream from the server
            except TimeoutError:
                pass
            except (ConnectionResetError, BrokenPipeError):
                closed = True
        assert closed and time.monotonic() - answered < 2.5
        sock.close()
        time.sleep(0.1)
        assert httpx.get(f"{s.url}/v1/model", timeout=5).status_code == 200  # its place is free again
    finally:
        s.stop()


def _idle_from(address: str, port: int) -> socket.socket:
    sock = socket.socket()
    sock.bind((address, 0))
    sock.connect(("127.0.0.1", port))
    return sock


def test_one_address_cannot_take_every_connection_and_probes_answer_while_the_door_is_full():
    s = ServerThread(http_max_connections=8, http_max_connections_per_client=4, http_probe_connections=2)
    port = s.server.http_port
    idle = []
    try:
        idle = [_idle_from("127.0.0.2", port) for _ in range(4)]
        time.sleep(0.2)
        over = _idle_from("127.0.0.2", port)  # a fifth from the same address: refused at once
        raw = _answer(over)
        assert raw.startswith(b"HTTP/1.1 503") and b"127.0.0.2" in raw, raw
        over.close()
        with httpx.Client(transport=httpx.HTTPTransport(local_address="127.0.0.3")) as other:
            assert other.get(f"{s.url}/v1/model", timeout=5).status_code == 200  # another address is served
        idle += [_idle_from(f"127.0.0.{i}", port) for i in (4, 4, 5, 5)]  # the door is full: 8 of 8
        time.sleep(0.2)
        for path in ("/v2/health/live", "/v2/health/ready", "/metrics"):
            assert httpx.get(f"{s.url}{path}", timeout=5).status_code == 200, path
        refused = httpx.get(f"{s.url}/v1/model", timeout=5)
        assert refused.status_code == 503 and refused.json()["reason"] == "too_many_connections"
    finally:
        for sock in idle:
            sock.close()
        s.stop()


def test_the_soft_file_limit_is_raised_and_the_caps_fit_in_it():
    args = [sys.executable, "-m", "pepnet", "serve", "--model", str(tiny_model()), "--http-port", "0"]
    args += ["--grpc-port", "0"]
    # soft 256 under hard 600: the server raises soft to 600, and its caps (4096 + 1024) fit in it
    proc = subprocess.Popen(["prlimit", "--nofile=256:600", *args], stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            entry = json.loads(line)
            if entry["msg"] == "listening":
                break
        limits = Path(f"/proc/{proc.pid}/limits").read_text()
        (row,) = [r for r in limits.splitlines() if r.startswith("Max open files")]
        assert row.split()[3:5] == ["600", "600"], row
        assert entry["file_limit"] == 600
        assert entry["http_max_connections"] + entry["grpc_max_connections"] + 16 + 128 <= 600
    finally:
        proc.terminate()
        proc.wait(30)


def test_the_drain_answers_every_window_streams_read_and_ends_them_with_our_status():
    # batches wait 10 s (or 32 windows), the grace is 0.3 s: the windows read are queued when it ends
    s = ServerThread(grace_period_s=0.3, max_queue_delay_us=10_000_000)
    results: list[tuple[list[pb.StreamPosesResponse], grpc.RpcError | None]] = []
    release = threading.Event()

    def stream() -> None:
        def requests():
            for i in range(2):
                yield pb.StreamPosesRequest(window=window_message(W, seq=i))
            release.wait(30)  # the client's side stays open

        answers: list[pb.StreamPosesResponse] = []
        try:
            with grpc.insecure_channel(s.target) as ch:
                answers.extend(pb_grpc.PoseServiceStub(ch).StreamPoses(requests(), timeout=30))
        except grpc.RpcError as err:
            results.append((answers, err))
            return
        results.append((answers, None))

    threads = [threading.Thread(target=stream) for _ in range(8)]
    for t in threads:
        t.start()
    wait_until(lambda: metric(metrics(s), "pepnet_stream_windows_in_flight") == 16)
    s.stop()
    release.set()
    for t in threads:
        t.join(30)
    assert len(results) == 8
    for answers, err in results:
        assert err is not None and err.code() == grpc.StatusCode.UNAVAILABLE, err
        assert "all 2 windows read were answered (2 of them not_ready" in err.details(), err.details()
        assert [a.error.seq for a in answers] == [0, 1]
        assert {a.error.reason for a in answers} == {"not_ready"}
