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
when tests/runtimes has its node_modules: `npm ci` there).

Windows are the real IJRR slices of tests/fixtures/ijrr; weights are a fixed
random initialisation (latency does not depend on the weights).
"""

from __future__ import annotations

import argparse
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
    fn(), fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return float(np.median(samples))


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


def interleaved(sessions: dict[str, ort.InferenceSession], x: np.ndarray, repeats: int) -> dict[str, float]:
    """Median seconds per run of each session, alternating between them so that load changes hit all alike."""
    samples: dict[str, list[float]] = {name: [] for name in sessions}
    for s in sessions.values():
        s.run(None, {"events": x})
    for _ in range(repeats):
        for name, s in sessions.items():
            start = time.perf_counter()
            s.run(None, {"events": x})
            samples[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) for name, t in samples.items()}


def bench_baseline(variant: str, current: Path, baseline: Path, windows: np.ndarray, repeats: int) -> None:
    table = Table(title=f"{variant}: current export against {baseline.name} (1 thread, interleaved)")
    for col in ["B", "baseline ms/window", "current ms/window", "speed-up"]:
        table.add_column(col, justify="right")
    sessions = {"baseline": session(str(baseline), 1), "current": session(str(current), 1)}
    for batch in (1, 32):
        x = np.ascontiguousarray(np.resize(windows, (batch, *windows.shape[1:])))
        t = interleaved(sessions, x, repeats if batch == 1 else max(5, repeats // 4))
        table.add_row(
            str(batch),
            f"{t['baseline'] / batch * 1e3:.2f}",
            f"{t['current'] / batch * 1e3:.2f}",
            f"{t['baseline'] / t['current']:.2f}x",
        )
    console.print(table)


RUNTIMES = Path(__file__).parent.parent / "tests" / "runtimes"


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


def web_result(path: Path, x: np.ndarray, repeats: int) -> tuple[float, float]:
    """onnxruntime-web (wasm, 1 thread) in Node: session creation s, median run s."""
    import json
    import subprocess

    with tempfile.TemporaryDirectory() as tmp:
        np.ascontiguousarray(x).tofile(f"{tmp}/in.bin")
        cmd = ["node", RUNTIMES / "run_web.mjs", path, f"{tmp}/in.bin", str(len(x)), str(x.shape[1]), tmp]
        subprocess.run([*cmd, str(repeats)], check=True, capture_output=True, timeout=900)
        result = json.loads(Path(tmp, "result.json").read_text())
    return result["load_s"], result["run_s"]


def bench_runtimes(variant: str, files: dict[str, Path], windows: np.ndarray, repeats: int) -> None:
    table = Table(title=f"{variant}: runtimes, 1 thread (session creation s; ms/window at B = 1 and B = 32)")
    for col in ["runtime", "export", "load s", "B=1", "B=32"]:
        table.add_column(col, justify="right")
    loaders = {"onnxruntime": load_onnxruntime, "OpenVINO": load_openvino, "tract": load_tract}
    for runtime, load in loaders.items():
        for name, path in files.items():
            cells = []
            for batch in (1, 32) if runtime != "tract" else (1,):  # tract: a fixed batch, and slow
                x = np.ascontiguousarray(np.resize(windows, (batch, *windows.shape[1:])))
                try:
                    start = time.perf_counter()
                    run = load(path, batch)
                    load_s = time.perf_counter() - start
                    cells.append((load_s, timed(lambda r=run, x=x: r(x), max(3, repeats // 4)) / batch))
                except Exception as err:  # a runtime that refuses the file is a result too
                    cells.append((float("nan"), float("nan")))
                    table.add_row(runtime, name, "-", f"fails: {str(err).splitlines()[0][:70]}", "")
                    break
            else:
                times = [f"{t * 1e3:.2f}" for _, t in cells] + ["-"] * (2 - len(cells))
                table.add_row(runtime, name, f"{cells[0][0]:.2f}", *times)
    if (RUNTIMES / "node_modules").is_dir():
        for name, path in files.items():
            row = []
            for batch in (1, 32):
                x = np.resize(windows, (batch, *windows.shape[1:])).astype(np.float32)
                try:
                    load_s, run_s = web_result(path, x, max(3, repeats // 4))
                    row.append((load_s, run_s / batch))
                except Exception as err:
                    row.append((float("nan"), float("nan")))
                    print(f"onnxruntime-web, {name}: {err}")
            table.add_row("onnxruntime-web", name, f"{row[0][0]:.2f}", *[f"{t * 1e3:.2f}" for _, t in row])
    console.print(table)


def bench_variant(
    variant: str, windows: np.ndarray, repeats: int, tmp: Path, peaks: dict, baseline: Path | None = None
) -> None:
    cfg = get_config(variant)
    torch.manual_seed(0)
    model = build(variant).eval()
    stats = LabelStats(mean=[0.0] * 6, std=[1.0] * 6)
    ckpt = Checkpoint(config=cfg, state_dict=model.state_dict(), label_stats=stats)
    fp32 = export_onnx(ckpt, tmp / f"{variant}.onnx", git_commit="bench")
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
    if baseline is not None:
        bench_baseline(variant, fp32, baseline, windows, repeats * 5)
    bench_runtimes(
        variant, {"current": fp32, **({"baseline": baseline} if baseline else {})}, windows, repeats
    )

    # Reduced precision: latency at B = 1 and B = 32 on one thread, and the change against FP32.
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
    args = parser.parse_args()
    baselines = {v: Path(f) for v, _, f in (b.partition("=") for b in args.baseline)}
    windows = ijrr_windows(get_config("pepnet").num_points)
    peaks = {threads: matmul_peak(threads) for threads in (1, 2)}
    console.print(
        f"float32 matmul peak: {peaks[1]:.0f} GFLOP/s (1 thread), {peaks[2]:.0f} GFLOP/s (2 threads)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for variant in args.variants:
            bench_variant(variant, windows, args.repeats, Path(tmp), peaks, baselines.get(variant))


if __name__ == "__main__":
    main()
