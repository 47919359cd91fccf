"""Health-check latency while big JSON bodies saturate the server: parser processes against the
parse thread, in the same run.

Starts two `pepnet serve` subprocesses on free loopback ports: "thread" with
PEPNET_PARSE_WORKERS=0 (big JSON parsed in a thread of the server's own
process, where orjson and pydantic hold the GIL, and so the event loop, for a
whole call) and "process" with the default parser process(es). In turns (thread,
process, process, thread, ...), `--clients` clients post JSON bodies of about
`--body-mib` MiB (real IJRR events, `max_events` per window) as fast as the
loaded server answers, while one more client asks REST readiness and gRPC
health, one after the other, every `--every-ms`. Prints the health latency
(median, p99, max) per mode, and the ratio. Target: health within 50 ms while
saturated. Client and servers share this machine's cores.

    python bench/bench_health.py [--seconds 5] [--rounds 3] [--clients 4] [--body-mib 6] [--write-docs]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import orjson
from bench_server import write_docs_block  # beside this file

from pepnet import BUNDLED_MODEL
from pepnet.launcher import ServeProcess
from pepnet.model.data.ijrr import read_events

FIXTURES = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ijrr"
MODES = {"thread": "0", "process": None}  # PEPNET_PARSE_WORKERS; None: the default
EVENTS = 65_536  # the server's default max_events


def big_body(mib: float) -> bytes:
    """{"windows": [...]} of about `mib` MiB: the fixture's events, cut into windows of EVENTS."""
    ev = read_events(next(p for p in sorted(FIXTURES.glob("*/events.txt"))), use_cache=False)
    t, x, y, p = ev.t, ev.x, ev.y, ev.p
    per_event = len(orjson.dumps({"t": t[:1000].tolist(), "x": x[:1000].tolist(),
                                  "y": y[:1000].tolist(), "p": p[:1000].tolist()})) / 1000  # fmt: skip
    total = int(mib * 2**20 / per_event)
    windows = []
    for start in range(0, total, EVENTS):
        m = min(EVENTS, total - start)
        idx = np.arange(start, start + m) % len(t)
        windows.append(
            {"t": np.sort(t[idx]).tolist(), "x": x[idx].tolist(), "y": y[idx].tolist(), "p": p[idx].tolist()}
        )
    return orjson.dumps({"windows": windows})


async def saturate(
    url: str, body: bytes, clients: int, stop: threading.Event, counts: dict[str, int]
) -> None:
    async def client(http: httpx.AsyncClient) -> None:
        while not stop.is_set():
            r = await http.post("/v1/poses", content=body, headers={"Content-Type": "application/json"})
            key = "ok" if r.status_code == 200 else str(r.status_code)
            counts[key] = counts.get(key, 0) + 1

    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as http:
        await asyncio.gather(*(client(http) for _ in range(clients)))


def poll_health(url: str, target: str, seconds: float, every_s: float) -> dict[str, list[float]]:
    """Latencies (s) of REST readiness and gRPC health, asked in turn for `seconds`."""
    latencies: dict[str, list[float]] = {"REST ready": [], "gRPC health": []}
    with httpx.Client(base_url=url, timeout=30) as http, grpc.insecure_channel(target) as channel:
        check = channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=lambda _: b"",  # HealthCheckRequest{service: ""}
            response_deserializer=lambda b: b,
        )
        stop_at = time.perf_counter() + seconds
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            assert http.get("/v2/health/ready").status_code == 200
            t1 = time.perf_counter()
            assert check(None, timeout=30) == b"\x08\x01"  # SERVING
            t2 = time.perf_counter()
            latencies["REST ready"].append(t1 - t0)
            latencies["gRPC health"].append(t2 - t1)
            time.sleep(max(0.0, every_s - (t2 - t0)))
    return latencies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=BUNDLED_MODEL)
    ap.add_argument("--seconds", type=float, default=5.0, help="per mode and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clients", type=int, default=4, help="clients posting big bodies")
    ap.add_argument("--body-mib", type=float, default=6.0)
    ap.add_argument("--every-ms", type=float, default=20.0, help="pause between health checks")
    ap.add_argument("--write-docs", action="store_true", help="keep the table in docs/SERVER.md")
    args = ap.parse_args()

    body = big_body(args.body_mib)
    servers = {}
    for mode, workers in MODES.items():
        env = {"PEPNET_INTRA_OP_THREADS": "1", "PEPNET_ACCESS_LOG": "false"}
        if workers is not None:
            env["PEPNET_PARSE_WORKERS"] = workers
        servers[mode] = ServeProcess("--model", str(args.model), env=env)
    results: dict[str, dict[str, list[float]]] = {m: {} for m in MODES}
    counts: dict[str, dict[str, int]] = {m: {} for m in MODES}
    load_average = os.getloadavg()[0]
    try:
        urls = {mode: server.urls() for mode, server in servers.items()}
        for r in range(args.rounds):
            turns = list(urls.items())
            for mode, (url, target) in turns if r % 2 == 0 else turns[::-1]:  # neither always first
                stop = threading.Event()
                load = saturate(url, body, args.clients, stop, counts[mode])
                loader = threading.Thread(target=asyncio.run, args=(load,))
                loader.start()
                time.sleep(1.0)  # every client has a body on its way
                latencies = poll_health(url, target, args.seconds, args.every_ms / 1e3)
                stop.set()
                loader.join()
                for kind, values in latencies.items():
                    results[mode].setdefault(kind, []).extend(values)
                print(f"round {r + 1} {mode}: done", flush=True)
    finally:
        for server in servers.values():
            server.stop()

    lines = [
        f"bench/bench_health.py, {time.strftime('%Y-%m-%d')}: {args.clients} clients posting "
        f"{len(body) / 2**20:.1f} MiB JSON bodies as fast as the server answers, health asked every "
        f"{args.every_ms:g} ms, {args.rounds} x {args.seconds:g} s per mode (interleaved), "
        f"{os.cpu_count()} cores, load average {load_average:.1f} at the start",
        "",
        "| parsed in | check | checks | median ms | p99 ms | max ms | big bodies answered |",
        "| --- | --- | ---: | ---: | ---: | ---: | --- |",
    ]
    stats = {}
    for mode in MODES:
        for kind, values in results[mode].items():
            ms = np.array(values) * 1e3
            stats[mode, kind] = (float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.max()))
            answered = ", ".join(f"{v} {k}" for k, v in sorted(counts[mode].items()))
            median, p99, worst = stats[mode, kind]
            lines.append(
                f"| {mode} | {kind} | {len(ms)} | {median:.1f} | {p99:.1f} | {worst:.1f} | {answered} |"
            )
    lines.append("")
    for kind in results["process"]:
        ratios = [b / a for a, b in zip(stats["thread", kind], stats["process", kind], strict=True)]
        lines.append(
            f"{kind}, process against thread: median x{ratios[0]:.2f}, p99 x{ratios[1]:.2f}, "
            f"max x{ratios[2]:.2f}."
        )
    text = "\n".join(lines)
    print("\n" + text)
    if args.write_docs:
        write_docs_block("health", text)


if __name__ == "__main__":
    main()
