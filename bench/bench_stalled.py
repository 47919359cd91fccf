"""Other clients' Predict latency while streams send windows and never read their poses.

Starts one `pepnet serve` subprocess on free loopback ports. In turns (0, 16, 64
stalled streams, then the same counts reversed, ...), opens that many
StreamPoses calls (8 per connection) that send windows of `--events` real IJRR
events as fast as the server takes them and never read an answer, lets them
run until none of their windows is queued (at most `--settle` seconds), then measures `--seconds` of
Predict calls of one window from another connection, one after the other.
Prints Predict p50/p99 (and errors) per count with the ratio against the
0-stalled baseline of the same run, and the server's RSS against its memory
budget. Target: p99 within 2x the baseline, RSS within budget + 64 MiB over
the RSS before the first stream. Client and server share this machine's cores.

`--client-window BYTES` sets the stalled clients' HTTP/2 window for answers
(grpc's `lookahead_bytes`, BDP probing off); 0 keeps grpc's default (64 KiB,
grown by BDP probing), where a stream that does not read still takes its turn
in the batches until that window is full (about 800 answers).

    python bench/bench_stalled.py [--counts 0 16 64] [--rounds 2] [--seconds 5] [--settle 3]
        [--events 65536] [--budget-mib 256] [--client-window 0] [--write-docs]
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
from bench_server import write_docs_block  # beside this file
from prometheus_client.parser import text_string_to_metric_families

from pepnet import BUNDLED_MODEL
from pepnet.export.metadata import read_metadata
from pepnet.launcher import ServeProcess
from pepnet.model.data.ijrr import read_events
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet.server.wire import encode_window

FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ijrr"
STREAMS_PER_CONNECTION = 8


def fixture_events() -> dict[str, np.ndarray]:
    ev = read_events(next(p for p in sorted(FIXTURES.glob("*/events.txt"))), use_cache=False)
    return {"t": ev.t, "x": ev.x, "y": ev.y, "p": ev.p}


def window_message(ev: dict[str, np.ndarray], events: int) -> pb.EventWindow:
    idx = np.arange(events) % len(ev["t"])
    return encode_window(np.sort(ev["t"][idx]), ev["x"][idx], ev["y"][idx], ev["p"][idx], 0)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def metric(url: str, name: str) -> float:
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        for sample in family.samples:
            if sample.name == name:
                return float(sample.value)
    return 0.0


class Stalled:
    """`count` streams that send `window` as fast as the server reads and never read an answer."""

    def __init__(self, target: str, window: pb.EventWindow, count: int, client_window: int):
        self.stop = threading.Event()
        self.sent = 0
        message = pb.StreamPosesRequest(window=window)

        def requests():
            while not self.stop.is_set():
                self.sent += 1
                yield message

        options = [("grpc.max_send_message_length", 64 << 20), ("grpc.use_local_subchannel_pool", 1)]
        if client_window:
            options += [("grpc.http2.lookahead_bytes", client_window), ("grpc.http2.bdp_probe", 0)]
        connections = -(-count // STREAMS_PER_CONNECTION)
        self.channels = [grpc.insecure_channel(target, options=options) for _ in range(connections)]
        self.calls = [
            pb_grpc.PoseServiceStub(self.channels[i // STREAMS_PER_CONNECTION]).StreamPoses(requests())
            for i in range(count)
        ]

    def close(self) -> None:
        self.stop.set()
        for call in self.calls:
            call.cancel()
        for channel in self.channels:
            channel.close()


def predict_latencies(
    target: str, window: pb.EventWindow, seconds: float
) -> tuple[list[float], dict[str, int]]:
    """Predict of one window, one after the other, for `seconds`: latencies (s) and errors by code."""
    latencies, errors = [], {}
    request = pb.PredictRequest(windows=[window])
    with grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) as channel:
        stub = pb_grpc.PoseServiceStub(channel)
        grpc.channel_ready_future(channel).result(timeout=30)
        stop_at = time.perf_counter() + seconds
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            try:
                stub.Predict(request, timeout=5)
                latencies.append(time.perf_counter() - t0)
            except grpc.RpcError as err:
                errors[err.code().name] = errors.get(err.code().name, 0) + 1
    return latencies, errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    ap.add_argument("--counts", type=int, nargs="+", default=[0, 16, 64], help="stalled streams")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=5.0, help="of Predict calls per count and round")
    ap.add_argument(
        "--settle",
        type=float,
        default=30.0,
        help="most seconds the stalled streams run first (until none of their windows is queued)",
    )
    ap.add_argument("--events", type=int, default=65536, help="events per stalled window")
    ap.add_argument("--budget-mib", type=int, default=256)
    ap.add_argument("--client-window", type=int, default=0, help="stalled clients' window, 0: grpc's")
    ap.add_argument("--write-docs", action="store_true", help="keep the table in docs/SERVER.md")
    args = ap.parse_args()

    md = read_metadata(args.model)
    ev = fixture_events()
    big = window_message(ev, args.events)
    small = encode_window(*(ev[k][: md.num_points + 1] for k in ("t", "x", "y", "p")), 0)
    env = {
        "PEPNET_MEMORY_BUDGET_BYTES": str(args.budget_mib << 20),
        "PEPNET_MAX_EVENTS": str(max(args.events, 65536)),
        "PEPNET_ACCESS_LOG": "false",
    }
    server = ServeProcess("--model", str(args.model), env=env)
    latencies: dict[int, list[float]] = {c: [] for c in args.counts}
    errors: dict[int, dict[str, int]] = {c: {} for c in args.counts}
    rss: dict[int, float] = dict.fromkeys(args.counts, 0.0)
    load_average = os.getloadavg()[0]
    try:
        url, target = server.urls()
        predict_latencies(target, small, 1.0)  # warm
        before = rss_mib(server.proc.pid)
        for r in range(args.rounds):
            for count in args.counts if r % 2 == 0 else args.counts[::-1]:  # none always first
                stalled = Stalled(target, big, count, args.client_window)
                settle_until = time.monotonic() + (args.settle if count else 0.0)
                time.sleep(min(1.0, args.settle) if count else 0.0)
                while time.monotonic() < settle_until and metric(url, "pepnet_queue_depth"):
                    time.sleep(0.2)
                values, failed = predict_latencies(target, small, args.seconds)
                rss[count] = max(rss[count], rss_mib(server.proc.pid) - before)
                stalled.close()
                latencies[count].extend(values)
                for code, n in failed.items():
                    errors[count][code] = errors[count].get(code, 0) + n
                deadline = time.monotonic() + 30
                while metric(url, "pepnet_open_streams") and time.monotonic() < deadline:
                    time.sleep(0.1)
                done = f"{len(values)} predicts, {stalled.sent} windows sent"
                print(f"round {r + 1}, {count} stalled: {done}", flush=True)
    finally:
        server.stop()

    base = np.array(latencies[args.counts[0]]) * 1e3
    b50, b99 = np.percentile(base, 50), np.percentile(base, 99)
    lines = [
        f"bench/bench_stalled.py, {time.strftime('%Y-%m-%d')}: Predict of one window from another "
        f"connection, one after the other, {args.rounds} x {args.seconds:g} s per count (interleaved) "
        f"while streams send {args.events}-event windows and never read (their window for answers: "
        f"{args.client_window or 'grpc default'} bytes); memory budget "
        f"{args.budget_mib} MiB; {os.cpu_count()} cores, load average {load_average:.1f} at the start",
        "",
        "| stalled streams | predicts | errors | p50 ms | p99 ms | p50 ratio | p99 ratio | RSS growth MiB |",
        "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for count in args.counts:
        ms = np.array(latencies[count]) * 1e3
        p50, p99 = (np.percentile(ms, 50), np.percentile(ms, 99)) if len(ms) else (np.nan, np.nan)
        failed = ", ".join(f"{n} {code}" for code, n in sorted(errors[count].items())) or "0"
        lines.append(
            f"| {count} | {len(ms)} | {failed} | {p50:.1f} | {p99:.1f} | x{p50 / b50:.2f} | x{p99 / b99:.2f} "
            f"| {rss[count]:.0f} |"
        )
    lines += [
        "",
        f"Target: p99 within x2 of the 0-stalled run; RSS growth within the budget + 64 MiB "
        f"({args.budget_mib + 64} MiB).",
    ]
    text = "\n".join(lines)
    print("\n" + text)
    if args.write_docs:
        write_docs_block("stalled", text)


if __name__ == "__main__":
    main()
