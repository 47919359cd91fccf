"""Pose server throughput and latency, beside onnxruntime called in-process on the same windows.

Starts `pepnet serve` as a subprocess on free loopback ports, then for REST JSON,
REST binary (protobuf), gRPC unary and gRPC streaming at concurrency 1, 8 and 64
sends one real IJRR window (tests/fixtures/ijrr, N + 1 events each) per request
for a fixed time and prints windows/s and p50/p99 latency per window. The
baseline is the same model in this process at the server's maximum batch size
on the same windows (sampled by the shared rule beforehand). Targets (not
asserted): gRPC streaming >= 80% and REST binary >= 60% of the in-process
throughput at saturation. Client and server share this machine's cores.

    python bench/bench_server.py [--model PATH] [--seconds 4] [--threads 1] [--write-docs]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import tempfile
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import onnxruntime as ort

from pepnet import BUNDLED_MODEL
from pepnet.events import cut_windows, relative_points
from pepnet.export.metadata import read_metadata
from pepnet.launcher import ServeProcess
from pepnet.model.data.ijrr import read_events
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet.server.wire import encode_window

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures" / "ijrr"
DOCS = ROOT / "docs" / "SERVER.md"
MODES = ["REST JSON", "REST binary", "gRPC unary", "gRPC streaming"]
CONCURRENCY = [1, 8, 64]
IN_FLIGHT = 4  # unanswered windows per benchmark stream


def real_windows(n: int) -> list[dict[str, np.ndarray]]:
    windows = []
    for folder in sorted(FIXTURES.iterdir()):
        if (folder / "events.txt").is_file():
            ev = read_events(folder / "events.txt", use_cache=False)
            for start, stop in cut_windows(len(ev.t), n):
                windows.append({k: getattr(ev, k)[start:stop] for k in "txyp"})
    return windows


def message(w: dict[str, np.ndarray], seq: int = 0) -> pb.EventWindow:
    return encode_window(w["t"], w["x"], w["y"], w["p"], seq)


def in_process(
    model: Path, windows: list[dict[str, np.ndarray]], n: int, batch: int, threads: int, seconds: float
):
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    points = np.stack([relative_points(w["t"], w["x"], w["y"], n) for w in windows])
    batches = [points[np.arange(i, i + batch) % len(points)] for i in range(0, len(points), batch)]
    session.run(None, {"events": batches[0]})
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        session.run(None, {"events": batches[done // batch % len(batches)]})
        done += batch
    return done / (time.perf_counter() - start)


async def load(
    mode: str, concurrency: int, seconds: float, windows, http: str, target: str
) -> tuple[list[float], float]:
    """Per-window latencies (s) of `concurrency` clients sending windows for `seconds`, and the time taken."""
    latencies: list[float] = []
    stop_at = time.perf_counter() + seconds
    json_bodies = [json.dumps({k: v.tolist() for k, v in w.items()}).encode() for w in windows]
    proto_bodies = [pb.PredictRequest(windows=[message(w)]).SerializeToString() for w in windows]
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)

    async def rest(client: httpx.AsyncClient, i: int) -> None:
        binary = mode == "REST binary"
        headers = {"Content-Type": "application/x-protobuf" if binary else "application/json"}
        while time.perf_counter() < stop_at:
            body = (proto_bodies if binary else json_bodies)[i % len(windows)]
            t0 = time.perf_counter()
            r = await client.post("/v1/poses", content=body, headers=headers)
            r.raise_for_status()
            latencies.append(time.perf_counter() - t0)
            i += 1

    async def unary(stub: pb_grpc.PoseServiceStub, i: int) -> None:
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            await stub.Predict(pb.PredictRequest(windows=[message(windows[i % len(windows)])]))
            latencies.append(time.perf_counter() - t0)
            i += 1

    async def stream(stub: pb_grpc.PoseServiceStub, i: int) -> None:
        sent: dict[int, float] = {}
        window = asyncio.Semaphore(IN_FLIGHT)  # like a device: a bounded number of windows unanswered

        async def requests():
            seq = 0
            while True:
                await window.acquire()
                if time.perf_counter() >= stop_at:
                    return
                sent[seq] = time.perf_counter()
                yield pb.StreamPosesRequest(window=message(windows[(i + seq) % len(windows)], seq=seq))
                seq += 1

        async for answer in stub.StreamPoses(requests()):
            if answer.WhichOneof("result") != "pose":
                raise RuntimeError(f"stream window refused: {answer.error.message}")
            latencies.append(time.perf_counter() - sent.pop(answer.pose.seq))
            window.release()

    if mode.startswith("REST"):
        async with httpx.AsyncClient(base_url=http, limits=limits, timeout=120) as client:
            await asyncio.gather(*(rest(client, i) for i in range(concurrency)))
    else:
        async with grpc.aio.insecure_channel(target) as channel:
            stub = pb_grpc.PoseServiceStub(channel)
            worker = unary if mode == "gRPC unary" else stream
            await asyncio.gather(*(worker(stub, i) for i in range(concurrency)))
    return latencies, time.perf_counter() - (stop_at - seconds)


def start_server(model: Path, threads: int, max_batch: int) -> ServeProcess:
    settings = {"INTRA_OP_THREADS": threads, "MAX_BATCH": max_batch, "ACCESS_LOG": "false",
                "QUEUE_SIZE": 4096, "REQUEST_TIMEOUT_S": 300}  # fmt: skip
    return ServeProcess("--model", str(model), env={f"PEPNET_{k}": str(v) for k, v in settings.items()})


def fresh_model(folder: Path) -> Path:
    """No bundled model: export an untrained PEPNet-tiny (the speed does not depend on the weights)."""
    from pepnet.export import export_onnx
    from pepnet.model.checkpoint import Checkpoint, LabelStats
    from pepnet.model.config import get_config
    from pepnet.model.pepnet import build

    ckpt = Checkpoint(
        get_config("pepnet-tiny"), build("pepnet-tiny").state_dict(), LabelStats([0.0] * 6, [1.0] * 6)
    )
    return export_onnx(ckpt, folder / "pepnet-tiny.onnx")


def table(baseline: float, rows: list[tuple[str, int, float, float, float]], header: str) -> str:
    lines = [
        header,
        "",
        f"in-process onnxruntime, same windows, batch at the server's maximum (best of a run before and one "
        f"after the server's): **{baseline:.1f} windows/s**",
        "",
        "| mode | concurrency | windows/s | p50 ms | p99 ms | of in-process |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for mode, c, rate, p50, p99 in rows:
        lines.append(f"| {mode} | {c} | {rate:.1f} | {p50:.1f} | {p99:.1f} | {rate / baseline:.0%} |")
    best = {m: max(r[2] for r in rows if r[0] == m) for m in MODES}
    lines += [
        "",
        f"At saturation: gRPC streaming {best['gRPC streaming'] / baseline:.0%} (target 80%), "
        f"REST binary {best['REST binary'] / baseline:.0%} (target 60%) of in-process.",
    ]
    return "\n".join(lines)


def write_docs_block(name: str, text: str) -> None:
    """`text` in docs/SERVER.md, between the markers <!-- name:start --> and <!-- name:end -->."""
    block = f"<!-- {name}:start -->\n{text}\n<!-- {name}:end -->"
    pattern = f"<!-- {name}:start -->.*<!-- {name}:end -->"
    DOCS.write_text(re.sub(pattern, lambda _: block, DOCS.read_text(), flags=re.DOTALL))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model", type=Path, default=None, help="default: the bundled model, else a fresh export"
    )
    ap.add_argument("--seconds", type=float, default=4.0, help="per mode and concurrency")
    ap.add_argument(
        "--threads", type=int, default=1, help="onnxruntime intra-op threads, server and baseline"
    )
    ap.add_argument("--max-batch", type=int, default=32)
    ap.add_argument("--write-docs", action="store_true", help=f"keep the table in {DOCS.relative_to(ROOT)}")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        model = args.model or (BUNDLED_MODEL if BUNDLED_MODEL.is_file() else fresh_model(Path(tmp)))
        md = read_metadata(model)
        windows = real_windows(md.num_points)
        load_average = os.getloadavg()[0]
        before = in_process(model, windows, md.num_points, args.max_batch, args.threads, args.seconds)
        server = start_server(model, args.threads, args.max_batch)
        http, target = server.urls()
        rows = []
        try:
            for mode in MODES:
                for c in CONCURRENCY:
                    latencies, elapsed = asyncio.run(load(mode, c, args.seconds, windows, http, target))
                    lat = np.array(latencies) * 1e3
                    rate, p50, p99 = (
                        len(lat) / elapsed,
                        float(np.percentile(lat, 50)),
                        float(np.percentile(lat, 99)),
                    )
                    rows.append((mode, c, rate, p50, p99))
                    print(f"{mode:15s} c={c:3d} {rate:8.1f} w/s p50 {p50:7.1f} ms p99 {p99:7.1f} ms")
        finally:
            server.stop(60)
        # measured before and after the server runs; the better one, so that the ratios are not flattered
        after = in_process(model, windows, md.num_points, args.max_batch, args.threads, args.seconds)
        baseline = max(before, after)
    header = (
        f"{md.variant} (N = {md.num_points}), {os.cpu_count()} cores, onnxruntime {ort.__version__}, "
        f"{args.threads} intra-op thread(s), max batch {args.max_batch}, {args.seconds:g} s per cell, "
        f"{len(windows)} real IJRR windows, load average {load_average:.1f} at the start; "
        f"`python bench/bench_server.py`, {time.strftime('%Y-%m-%d')}"
    )
    text = table(baseline, rows, header)
    print()
    print(text)
    if args.write_docs:
        write_docs_block("bench", text)


if __name__ == "__main__":
    main()
