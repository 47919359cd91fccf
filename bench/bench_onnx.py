"""Latency of the exported model against PyTorch eager, for both variants, in one run.

Prints, per variant: onnxruntime and PyTorch eager latency per window at
B = 1 and B = 32 with 1 and 2 intra-op threads, their ratio, the share of the
onnxruntime time spent in the front end (normalisation, FPS, KNN), achieved
GFLOP/s beside this machine's measured float32 matrix-multiply peak, and the
INT8 (onnxruntime dynamic quantisation) and FP16 variants' latency and
accuracy change against FP32 on the same windows. Asserts nothing about time.

    .venv/bin/python bench/bench_onnx.py [--repeats 20] [--baseline pepnet-tiny=old.onnx]

--baseline times an earlier export of a variant (same input) against the
current one, interleaved in the same run (1 thread), and prints the ratio.
Then, for the current export and the baseline: session creation and latency
on 1 thread in every runtime of tests/test_export_runtimes.py that loads the
file (onnxruntime, OpenVINO, tract with a fixed batch, onnxruntime-web in Node
when tests/runtimes has its node_modules: `npm ci` there), and onnxruntime-web's
session creation split into the runtime's start and the file's share (a trivial
model's session first in fresh Node processes, then the export's).

Windows are the real IJRR slices of tests/fixtures/ijrr; weights are a fixed
random initialisation (latency does not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnxruntime.quantization import QuantType, quantize_dynamic
from rich.console import Console
from rich.table import Table

from pepnet.events import cut_windows, normalise, relative_points
from pepnet.export import export_onnx
from pepnet.export.onnx_export import sampling_model
from pepnet.model.checkpoint import Checkpoint, LabelStats
from pepnet.model.config import get_config
from pepnet.model.data.ijrr import read_events
from pepnet.model.info import count_macs
from pepnet.model.pepnet import build

IJRR = Path(__file__).parent.parent / "tests" / "fixtures" / "ijrr"
RUNTIMES = Path(__file__).parent.parent / "tests" / "runtimes"
BATCHES = (1, 8, 32)  # per-window cost against the batch: the server's default maximum batch follows it
sys.path.insert(
    0, str(RUNTIMES.parent)
)  # tests/runtimes/run_ort.py runs the oldest onnxruntime, as in the test
console = Console(width=150)


def ijrr_windows(n: int) -> np.ndarray:
    """Every complete window of the fixture slices, (x px, y px, t us relative)."""
    out = []
    for folder in sorted(p for p in IJRR.iterdir() if p.is_dir()):
        ev = read_events(folder / "events.txt", use_cache=False)
        for a, b in cut_windows(len(ev.t), n):
            out.append(relative_points(ev.t[a:b], ev.x[a:b], ev.y[a:b], n))
    return np.stack(out)


def timed(fn, repeats: int) -> float:
    """Median seconds of fn() after two warm-up calls."""
    return timed_cpu(fn, repeats)[0]


def timed_cpu(fn, repeats: int) -> tuple[float, float]:
    """Median wall-clock and CPU seconds of fn() after two warm-up calls.

    The CPU time is this process's (every thread): on a machine that other work keeps busy, it is
    what the run itself costs, while the wall clock also counts the time the scheduler gave to others.
    """
    fn(), fn()
    samples = []
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        fn()
        samples.append((time.perf_counter() - start, time.process_time() - cpu))
    wall, used = zip(*samples, strict=True)
    return float(np.median(wall)), float(np.median(used))


def session(model: str | bytes, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def matmul_peak(threads: int) -> float:
    """GFLOP/s of a float32 2048 x 2048 matrix product in PyTorch (MKL/oneDNN) on this machine."""
    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return 2 * 2048**3 / timed(lambda: a @ b, 5) / 1e9


def fp16_model(path: Path) -> onnx.ModelProto:
    """The network part in float16; the front end stays float32 so that FPS/KNN indices stay exact."""
    from onnxconverter_common import float16

    model = onnx.load(str(path))
    front = [n.name for n in model.graph.node if n.name.startswith("sampling/")]
    return float16.convert_float_to_float16(model, keep_io_types=True, node_block_list=front)


def interleaved(
    sessions: dict[str, ort.InferenceSession], x: np.ndarray, repeats: int
) -> dict[str, tuple[float, float]]:
    """Median wall-clock and CPU seconds per run of each session, alternating between them so that load
    changes hit all alike."""
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in sessions}
    for s in sessions.values():
        s.run(None, {"events": x})
    for _ in range(repeats):
        for name, s in sessions.items():
            start, cpu = time.perf_counter(), time.process_time()
            s.run(None, {"events": x})
            samples[name].append((time.perf_counter() - start, time.process_time() - cpu))
    return {name: tuple(float(np.median(c)) for c in zip(*t, strict=True)) for name, t in samples.items()}  # type: ignore[misc]


def bench_baseline(variant: str, current: Path, baseline: Path, windows: np.ndarray, repeats: int) -> None:
    table = Table(title=f"{variant}: current export against {baseline.name} (1 thread, interleaved)")
    for col in ["B", "baseline ms/window", "current", "speed-up", "CPU ms: baseline", "current", "speed-up"]:
        table.add_column(col, justify="right")
    sessions = {"baseline": session(str(baseline), 1), "current": session(str(current), 1)}
    for batch in BATCHES:
        x = np.ascontiguousarray(np.resize(windows, (batch, *windows.shape[1:])))
        t = interleaved(sessions, x, max(5, repeats // batch))
        cells = []
        for i in (0, 1):  # wall clock, CPU time
            base, now = t["baseline"][i], t["current"][i]
            cells += [f"{base / batch * 1e3:.2f}", f"{now / batch * 1e3:.2f}", f"{base / now:.2f}x"]
        table.add_row(str(batch), *cells)
    console.print(table)


def load_onnxruntime(path: Path, batch: int):
    sess = session(str(path), 1)
    return lambda x: sess.run(None, {"events": x})


def load_openvino(path: Path, batch: int):
    import openvino

    config = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": 1}  # as the file says, 1 thread
    compiled = openvino.Core().compile_model(str(path), "CPU", config)
    request = compiled.create_infer_request()
    return lambda x: request.infer({"events": x})


def load_tract(path: Path, batch: int):
    import tract

    model = tract.onnx().load(str(path))
    model.set_input_fact(0, f"{batch},1024,3,f32")
    runnable = model.into_model().into_runnable()
    return lambda x: runnable.run([x])


Timing = tuple[float, float, float, float]  # session creation s and CPU s, run s and CPU s (per call)


def in_process(load, path: Path, x: np.ndarray, repeats: int) -> Timing:
    start, cpu = time.perf_counter(), time.process_time()
    run = load(path, len(x))
    load_s, load_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    return load_s, load_cpu_s, *timed_cpu(lambda: run(x), repeats)


def web(path: Path, x: np.ndarray, repeats: int) -> Timing:
    """onnxruntime-web (wasm, 1 thread) in Node (tests/runtimes/run_web.mjs)."""
    with tempfile.TemporaryDirectory() as tmp:
        x.astype(np.float32).tofile(f"{tmp}/in.bin")
        cmd = ["node", RUNTIMES / "run_web.mjs", path, f"{tmp}/in.bin", str(len(x)), str(x.shape[1]), tmp]
        subprocess.run([*cmd, str(repeats)], check=True, capture_output=True, timeout=1800)
        r = json.loads(Path(tmp, "result.json").read_text())
    return r["load_s"], r["load_cpu_s"], r["run_s"], r["run_cpu_s"]


def oldest_onnxruntime(site: Path):
    """The oldest onnxruntime the `serve` extra allows, pip-installed into site, run in a subprocess."""
    from runtimes.run_ort import install_oldest_onnxruntime, run_in_onnxruntime

    install_oldest_onnxruntime(site)

    def run(path: Path, x: np.ndarray, repeats: int) -> Timing:
        with tempfile.TemporaryDirectory() as tmp:
            done = run_in_onnxruntime(site, path, x, Path(tmp), repeats)
            if done.returncode != 0:
                raise RuntimeError(done.stderr.strip().splitlines()[-1])
            r = json.loads(Path(tmp, "result.json").read_text())
        return r["load_s"], r["load_cpu_s"], r["run_s"], r["run_cpu_s"]

    return run


def bench_runtimes(
    variant: str, files: dict[str, Path], windows: np.ndarray, repeats: int, tmp: Path
) -> None:
    """Session creation and latency in every runtime that loads the file, 1 thread, the same windows.

    Not interleaved (separate processes), so on a loaded machine compare the CPU columns.
    """
    from runtimes.run_ort import oldest_onnxruntime as oldest

    table = Table(title=f"{variant}: runtimes, 1 thread (session creation s, ms/window; wall and CPU time)")
    for col in ["runtime", "export", "load s", "CPU s", "B=1 ms", "CPU ms", "B=32 ms", "CPU ms"]:
        table.add_column(col, justify="right")
    runners = {
        f"onnxruntime {ort.__version__}": lambda p, x, r: in_process(load_onnxruntime, p, x, r),
        "OpenVINO (f32)": lambda p, x, r: in_process(load_openvino, p, x, r),
        "tract (batch fixed)": lambda p, x, r: in_process(load_tract, p, x, r),
    }
    try:
        runners[f"onnxruntime {oldest()} (oldest allowed)"] = oldest_onnxruntime(tmp / "ort-site")
    except (OSError, subprocess.SubprocessError) as err:
        console.print(f"oldest onnxruntime not installed ({err}): its row is left out")
    if (RUNTIMES / "node_modules").is_dir():
        runners["onnxruntime-web (wasm, Node)"] = web
    for runtime, run in runners.items():
        for name, path in files.items():
            cells = []
            for batch in (1, 32) if not runtime.startswith("tract") else (1,):  # tract: slow
                x = np.ascontiguousarray(np.resize(windows, (batch, *windows.shape[1:])))
                try:
                    load_s, load_cpu_s, run_s, run_cpu_s = run(path, x, max(3, repeats // 4))
                except Exception as err:  # a runtime that refuses the file is a result too
                    table.add_row(runtime, name, "-", "-", f"fails: {str(err).splitlines()[0][:70]}")
                    break
                cells.append([load_s, load_cpu_s, run_s / batch * 1e3, run_cpu_s / batch * 1e3])
            else:
                times = [f"{t:.2f}" for c in cells for t in c[2:]] + ["-"] * (4 - 2 * len(cells))
                table.add_row(runtime, name, f"{cells[0][0]:.2f}", f"{cells[0][1]:.2f}", *times)
    console.print(table)


def trivial_model(path: Path) -> Path:
    """One Add on the events: a session of it costs the runtime's start and next to nothing else."""
    h = onnx.helper
    x, y = (h.make_tensor_value_info(n, onnx.TensorProto.FLOAT, ["batch", 1024, 3]) for n in ("events", "y"))
    graph = h.make_graph([h.make_node("Add", ["events", "events"], ["y"])], "add", [x], [y])
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", 18)])
    model.ir_version = 8  # onnxruntime-web 1.31 reads IR versions up to 13
    onnx.save(model, path)
    return path


def bench_web_load(variant: str, files: dict[str, Path], repeats: int, tmp: Path) -> None:
    """onnxruntime-web's session creation split into the runtime's start (a trivial model's session,
    first in a fresh Node process) and the file's share (the export's session right after it), medians of
    fresh processes alternating between the files."""
    if not (RUNTIMES / "node_modules").is_dir():
        console.print("onnxruntime-web not installed (cd tests/runtimes && npm ci): no web load table")
        return
    trivial = trivial_model(tmp / "trivial.onnx")
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in files}
    for _ in range(repeats):
        for name, path in files.items():
            cmd = ["node", RUNTIMES / "load_web.mjs", trivial, path]
            done = subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600)
            start, own = json.loads(done.stdout)
            runs[name].append((start["cpu_s"], own["cpu_s"], own["wall_s"]))
    title = f"{variant}: onnxruntime-web session creation, {repeats} fresh Node processes (median)"
    table = Table(title=title)
    for col in ["export", "nodes", "runtime start CPU s", "file's share CPU s", "file's share wall s"]:
        table.add_column(col, justify="right")
    for name, path in files.items():
        model = onnx.load(str(path))
        nodes = sum(1 + sum(len(a.g.node) for a in n.attribute if a.HasField("g")) for n in model.graph.node)
        table.add_row(name, str(nodes), *(f"{np.median(c):.2f}" for c in zip(*runs[name], strict=True)))
    console.print(table)


PARTS = ("latency", "baseline", "runtimes", "webload", "precision")


def bench_variant(
    variant: str,
    windows: np.ndarray,
    repeats: int,
    tmp: Path,
    peaks: dict,
    baseline: Path | None = None,
    parts: tuple[str, ...] = PARTS,
) -> None:
    cfg = get_config(variant)
    torch.manual_seed(0)
    model = build(variant).eval()
    stats = LabelStats(mean=[0.0] * 6, std=[1.0] * 6)
    ckpt = Checkpoint(config=cfg, state_dict=model.state_dict(), label_stats=stats)
    fp32 = export_onnx(ckpt, tmp / f"{variant}.onnx", git_commit="bench")

    if "latency" in parts:
        bench_latency(variant, fp32, model, windows, repeats, peaks)
    if baseline is not None and "baseline" in parts:
        bench_baseline(variant, fp32, baseline, windows, repeats * 5)
    files = {"current": fp32, **({"baseline": baseline} if baseline else {})}
    if "runtimes" in parts:
        bench_runtimes(variant, files, windows, repeats, tmp)
    if "webload" in parts:
        bench_web_load(variant, files, repeats, tmp)
    if "precision" in parts:
        bench_precision(variant, fp32, windows, repeats, tmp)


def bench_latency(
    variant: str, fp32: Path, model: torch.nn.Module, windows: np.ndarray, repeats: int, peaks: dict
) -> None:
    cfg = get_config(variant)
    front = sampling_model(cfg).SerializeToString()
    flops = 2 * count_macs(model)
    table = Table(title=f"{variant}: latency per window (ms), {len(windows)} real IJRR windows")
    for col in ["B", "threads", "onnxruntime", "PyTorch eager", "ratio", "FPS/KNN share", "GFLOP/s", "peak"]:
        table.add_column(col, justify="right")
    for threads in (1, 2):
        sess, sess_front = session(str(fp32), threads), session(front, threads)
        for batch in (1, 32):
            x = np.ascontiguousarray(np.resize(windows, (batch, *windows.shape[1:])))
            t_ort = timed(lambda s=sess, x=x: s.run(None, {"events": x}), repeats) / batch
            t_front = timed(lambda s=sess_front, x=x: s.run(None, {"events": x}), repeats) / batch
            torch.set_num_threads(threads)
            pts = torch.from_numpy(normalise(x, *cfg.sensor))
            with torch.no_grad():
                t_torch = timed(lambda p=pts: model(p), max(3, repeats // 4)) / batch
            table.add_row(
                str(batch),
                str(threads),
                f"{t_ort * 1e3:.2f}",
                f"{t_torch * 1e3:.2f}",
                f"{t_torch / t_ort:.1f}x",
                f"{t_front / t_ort:.0%}",
                f"{flops / t_ort / 1e9:.1f}",
                f"{peaks[threads]:.0f}",
            )
    console.print(table)


def bench_precision(variant: str, fp32: Path, windows: np.ndarray, repeats: int, tmp: Path) -> None:
    """Reduced precision: latency at B = 1 and B = 32 on one thread, and the change against FP32."""
    int8 = tmp / f"{variant}.int8.onnx"
    quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8)
    half = fp16_model(fp32).SerializeToString()
    x = np.ascontiguousarray(windows)
    reference = session(str(fp32), 1).run(None, {"events": x})
    table = Table(title=f"{variant}: reduced precision against FP32 (1 thread)")
    for col in [
        "model",
        "ms/window B=1",
        "ms/window B=32",
        "max |d translation| m",
        "max |d euler| rad",
        "domains",
    ]:
        table.add_column(col, justify="right")
    for name, blob in [("FP32", str(fp32)), ("INT8 dynamic", str(int8)), ("FP16 network", half)]:
        try:
            sess = session(blob, 1)
        except Exception as err:  # a precision onnxruntime cannot run here is a result too
            table.add_row(name, "-", "-", "-", "-", f"does not load: {str(err)[:90]}")
            continue
        out = sess.run(None, {"events": x})
        lat = [timed(lambda s=sess, b=b: s.run(None, {"events": x[:b]}), repeats) / b * 1e3 for b in (1, 32)]
        loaded = onnx.load_from_string(blob) if isinstance(blob, bytes) else onnx.load(blob)
        domains = sorted({n.domain or "ai.onnx" for n in loaded.graph.node})
        table.add_row(
            name,
            f"{lat[0]:.2f}",
            f"{lat[1]:.2f}",
            f"{np.abs(out[0] - reference[0]).max():.2e}",
            f"{np.abs(out[1] - reference[1]).max():.2e}",
            ",".join(domains),
        )
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--variants", nargs="+", default=["pepnet-tiny", "pepnet"])
    parser.add_argument(
        "--baseline", nargs="*", default=[], metavar="VARIANT=FILE", help="an earlier export to compare"
    )
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="the tables to print")
    args = parser.parse_args()
    baselines = {v: Path(f) for v, _, f in (b.partition("=") for b in args.baseline)}
    windows = ijrr_windows(get_config("pepnet").num_points)
    peaks = {threads: matmul_peak(threads) for threads in (1, 2)}
    console.print(
        f"float32 matmul peak: {peaks[1]:.0f} GFLOP/s (1 thread), {peaks[2]:.0f} GFLOP/s (2 threads)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for variant in args.variants:
            bench_variant(
                variant, windows, args.repeats, Path(tmp), peaks, baselines.get(variant), tuple(args.parts)
            )


if __name__ == "__main__":
    main()
