"""Windowing speed on the device: every SDK's windower beside tonic and a plain copy of the bytes.

One stream of --events events (default 20 M: the 48,000 real events of the 8 IJRR fixtures, each
sequence shifted in time to follow the last, tiled) is pushed in chunks of --chunk events (default
100,000) into windows of N + 1 = 1025 events, in each language:
- push + sampling: `push` every chunk, then sample every window it completes to N points
  (Python `Window.points(N)`, TypeScript `relativePoints(w, N)`, C++ `relative_points`): the work
  before a local model or the Open Inference route;
- push alone: `push` every chunk, the windows dropped;
- sampling, encoding: microseconds per window of the SDK's sampling and of its wire encoding for a
  request (Python `Window.encode()`, TypeScript `encodeWindow`, C++ `encode`);
- tonic (pip package `tonic`): `SliceByEventCount(event_count=N + 1)` on the tail + chunk (its
  structured event arrays, built before the clock starts), and numpy sampling of every slice by
  the same rule, its indices computed once;
- copy: a plain copy of each chunk's columns (numpy `.copy()`, Node `TypedArray.slice`): the speed
  of memory here.
The C++ row comes from clients/cpp's `pepnet_window_bench` when a CMake build of it is found under
build/ or clients/cpp/build/ (its own timing: the CPU time of its thread, best of --repeats; its wall
clock is printed beside it).

Python and Node times are CPU seconds of the measuring process (the machine is shared; the load
average is printed), the median of --repeats runs, interleaved: each repeat runs every measurement
once, in turn. Each SDK's and tonic's points are checked against pepnet.events first, so every row
does the same work.

    python bench/bench_windowing.py [--events 20000000] [--chunk 100000] [--repeats 3]

The TypeScript row needs node and the built SDK (`make clients-setup`); the tonic row `pip install tonic`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pepnet.events import relative_points
from pepnet.model.data.ijrr import read_events

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))  # the SDK is its own distribution

from pepnet_client import Window, Windower  # noqa: E402

N = 1024
SIZE = N + 1
COLUMNS = {"t": np.int64, "x": np.uint16, "y": np.uint16, "p": np.uint8}
NODE_BENCH = ROOT / "bench" / "bench_windowing.cjs"
TS_SDK = ROOT / "clients" / "typescript" / "dist" / "src" / "index.js"
CPP_BUILDS = [ROOT / "build", ROOT / "clients" / "cpp" / "build"]  # where a CMake build of clients/cpp may be
Events = dict[str, np.ndarray]


@dataclass
class Row:
    """One line of the table: events/s (push + sampling, push alone), microseconds per window."""

    sampled: float | None = None
    push: float | None = None
    points_us: float | None = None
    encode_us: float | None = None
    note: str = ""


def stream(events: int) -> Events:
    """The IJRR fixtures' events, each sequence shifted to start 1 us after the last one ended, tiled."""
    files = sorted((ROOT / "tests" / "fixtures" / "ijrr").glob("*/events.txt"))
    parts = [read_events(f, use_cache=False) for f in files]
    cols: dict[str, list[np.ndarray]] = {k: [] for k in COLUMNS}
    end, count = 0, 0
    while count < events:
        for ev in parts:
            t = np.asarray(ev.t, dtype=np.int64)
            cols["t"].append(t - t[0] + end)
            end, count = int(cols["t"][-1][-1]) + 1, count + len(t)
            for k in "xyp":
                cols[k].append(np.asarray(getattr(ev, k)))
    return {k: np.concatenate(v).astype(COLUMNS[k])[:events] for k, v in cols.items()}


def reference(ev: Events, i: int) -> np.ndarray:
    """pepnet.events' points of window i of the stream."""
    a, b = i * SIZE, (i + 1) * SIZE
    return relative_points(ev["t"][a:b], ev["x"][a:b], ev["y"][a:b], N)


def timed(fn: Callable[[], object], runs: list[float]) -> None:
    """Append the CPU seconds of one call of fn to runs."""
    start = time.process_time()
    fn()
    runs.append(time.process_time() - start)


def python_rows(ev: Events, chunk: int, repeats: int) -> dict[str, Row]:
    from tonic.slicers import SliceByEventCount  # type: ignore[import-not-found]

    total = len(ev["t"])
    bounds = [(a, min(a + chunk, total)) for a in range(0, total, chunk)]
    chunks = [tuple(ev[k][a:b] for k in "txyp") for a, b in bounds]
    structured = np.empty(total, dtype=[(k, v) for k, v in COLUMNS.items()])
    for k in COLUMNS:
        structured[k] = ev[k]
    idx = (np.arange(N, dtype=np.int64) * SIZE) // N  # the shared rule, computed once

    def sdk(sample: bool) -> None:
        w = Windower(N)
        for c in chunks:
            for window in w.push(*c):
                if sample:
                    window.points(N)

    def tonic_points(s: np.ndarray) -> np.ndarray:
        kept = s[idx]
        points = np.empty((N, 3), dtype=np.float32)
        points[:, 0], points[:, 1] = kept["x"], kept["y"]
        points[:, 2] = kept["t"] - kept["t"][0]
        return points

    def tonic(sample: bool) -> None:
        slicer = SliceByEventCount(event_count=SIZE)
        tail = structured[:0]
        for a, b in bounds:
            events = np.concatenate([tail, structured[a:b]])
            slices = slicer.slice(events, None)[0] if len(events) >= SIZE else []
            tail = events[len(slices) * SIZE :]
            if sample:
                for s in slices:
                    tonic_points(s)

    def copy() -> None:
        for c in chunks:
            for column in c:
                column.copy()

    windows = Windower(N).push(*(ev[k][: 500 * SIZE] for k in "txyp"))  # for the per-window timings

    def each(fn: Callable[[Window], object]) -> Callable[[], None]:
        def run() -> None:
            for w in windows:
                fn(w)

        return run

    windower = Windower(N)
    first = [w for c in chunks[:3] for w in windower.push(*c)]  # windows 97, 195: across chunks
    for i, w in enumerate(first):
        want = reference(ev, i)
        assert np.array_equal(w.points(N), want), f"Python SDK: window {i} differs from pepnet.events"
        assert np.array_equal(tonic_points(structured[i * SIZE : (i + 1) * SIZE]), want), f"tonic: window {i}"

    names = ("sdk", "push", "tonic", "tonic push", "copy", "pts", "enc")
    runs: dict[str, list[float]] = {k: [] for k in names}
    for _ in range(repeats):
        timed(lambda: sdk(True), runs["sdk"])
        timed(lambda: sdk(False), runs["push"])
        timed(lambda: tonic(True), runs["tonic"])
        timed(lambda: tonic(False), runs["tonic push"])
        timed(copy, runs["copy"])
        timed(each(lambda w: w.points(N)), runs["pts"])
        timed(each(lambda w: w.encode()), runs["enc"])
    rate = {k: total / statistics.median(v) for k, v in runs.items()}
    per = {k: statistics.median(v) / len(windows) * 1e6 for k, v in runs.items()}
    return {
        "Python SDK": Row(rate["sdk"], rate["push"], per["pts"], per["enc"]),
        "tonic SliceByEventCount + numpy": Row(rate["tonic"], rate["tonic push"]),
        "copy (numpy)": Row(rate["copy"], rate["copy"]),
    }


def node_rows(ev: Events, chunk: int, repeats: int, tmp: Path) -> dict[str, Row]:
    node = shutil.which("node")
    if node is None or not TS_SDK.is_file():
        return {"TypeScript SDK": Row(note="not built (node and `make clients-setup`)")}
    ev["t"].astype(np.float64).tofile(tmp / "t.f64")  # the SDK's t type; exact below 2^53
    for k in "xyp":
        ev[k].tofile(tmp / f"{k}.bin")
    np.stack([reference(ev, i) for i in range(3)]).tofile(tmp / "expected.f32")
    env = {**os.environ, "PEPNET_BENCH_DIR": str(tmp), "PEPNET_BENCH_SDK": str(TS_SDK)}
    args = [node, str(NODE_BENCH), str(len(ev["t"])), str(chunk), str(repeats), str(N)]
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
    return {name: Row(**fields) for name, fields in json.loads(out).items()}


def cpp_rows(ev: Events, chunk: int, repeats: int, tmp: Path) -> dict[str, Row]:
    """clients/cpp's pepnet_window_bench on this stream (interface: clients/cpp/bench/window_bench.cpp)."""
    found = (b for d in CPP_BUILDS for b in sorted(d.glob("**/pepnet_window_bench")) if b.is_file())
    binary = next(found, None)
    if binary is None:
        return {"C++ SDK": Row(note="not built")}
    path = tmp / "events.bin"
    np.concatenate([ev[k].astype(COLUMNS[k]).view(np.uint8) for k in "txyp"]).tofile(path)
    args = [str(binary), str(path), str(chunk), str(N), str(repeats)]
    run = subprocess.run(args, capture_output=True, text=True)
    if run.returncode != 0:
        return {"C++ SDK": Row(note=f"{binary.relative_to(ROOT)} failed: {run.stderr.strip()[-200:]}")}
    out = json.loads(run.stdout)
    # its checksum: the sum, window by window, of the last sampled t (float32 us since the first event)
    t = ev["t"][: len(ev["t"]) // SIZE * SIZE].reshape(-1, SIZE)
    want = float(np.cumsum((t[:, N - 1] - t[:, 0]).astype(np.float32).astype(np.float64))[-1])
    assert out["checksum"] == want, f"C++ SDK: checksum {out['checksum']}, {want} from pepnet.events"
    cpu, meps = out["cpu"], 1e6
    wall = (
        f"wall clock: {out['push_and_sample_meps']:.1f} / {out['push_meps']:.1f}, copy {out['copy_meps']:.1f}"
    )
    return {
        "C++ SDK": Row(
            cpu["push_and_sample_meps"] * meps, cpu["push_meps"] * meps, encode_us=cpu["encode_us_per_window"]
        ),
        "copy (C++ memcpy)": Row(cpu["copy_meps"] * meps, cpu["copy_meps"] * meps, note=wall),
    }


def report(rows: dict[str, Row], args: argparse.Namespace) -> None:
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"{args.events:,} events in chunks of {args.chunk:,}, windows of {SIZE} sampled to N = {N}")
    print(f"median of {args.repeats} (C++: best of), load average {load} on {os.cpu_count()} CPUs")
    print(
        f"{'':32s} {'push + sampling':>16s} {'push alone':>11s} {'sampling':>10s} {'encoding':>10s}"
        f" {'vs tonic':>9s} {'vs copy':>8s}"
    )
    print(f"{'':32s} {'M events/s':>16s} {'M events/s':>11s} {'us/window':>10s} {'us/window':>10s}")
    tonic = rows["tonic SliceByEventCount + numpy"].sampled
    copies = {"Python SDK": "copy (numpy)", "TypeScript SDK": "copy (Node)", "C++ SDK": "copy (C++ memcpy)"}

    def cell(v: float | None, width: int, scale: float = 1.0) -> str:
        return f"{v / scale:{width}.1f}" if v is not None else " " * width

    for name, r in rows.items():
        if r.sampled is None:
            print(f"{name:32s} {r.note}")
            continue
        line = f"{name:32s} {cell(r.sampled, 16, 1e6)} {cell(r.push, 11, 1e6)}"
        line += f" {cell(r.points_us, 10)} {cell(r.encode_us, 10)}"
        copy = rows[copies[name]].sampled if name in copies else None
        if name in copies and tonic and copy:
            line += f" {r.sampled / tonic:8.2f}x {r.sampled / copy:7.2f}x"
        print(f"{line}  {r.note}".rstrip())
    print("vs copy: to numpy's copy for Python, to Node's for TypeScript, to a memcpy in C++")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=20_000_000)
    parser.add_argument("--chunk", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    try:
        import tonic  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        sys.exit("tonic is not installed (pip install tonic): it is the baseline of every row")
    ev = stream(args.events)
    rows = python_rows(ev, args.chunk, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        rows |= node_rows(ev, args.chunk, args.repeats, Path(tmp))
        rows |= cpp_rows(ev, args.chunk, args.repeats, Path(tmp))
    report(rows, args)


if __name__ == "__main__":
    main()
