"""Runs an ONNX file in whatever onnxruntime is on PYTHONPATH (1 intra-op thread), for
tests/test_export_runtimes.py and bench/bench_onnx.py (the oldest onnxruntime of the `serve` extra):
python run_ort.py MODEL INPUT.npy OUT_DIR [REPEATS]
OUT_DIR gets out.npz (the outputs in order) and result.json (onnxruntime's version, session creation and
median run seconds, wall clock and this process's CPU time). Standard library, numpy and onnxruntime only.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

PYPROJECT = Path(__file__).parent.parent.parent / "pyproject.toml"


def oldest_onnxruntime() -> str:
    """The lower bound of onnxruntime in the `serve` extra of pyproject.toml."""
    serve = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]["serve"]
    (bound,) = [m.group(1) for r in serve if (m := re.fullmatch(r"onnxruntime>=([\d.]+)", r))]
    return bound


def install_oldest_onnxruntime(target: Path) -> None:
    """pip installs onnxruntime at the `serve` extra's lower bound into target (no dependencies)."""
    pin = f"onnxruntime=={oldest_onnxruntime()}.*"
    install = [sys.executable, "-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-deps"]
    subprocess.run([*install, "--target", target, pin], check=True, capture_output=True, timeout=300)


def run_in_onnxruntime(
    site: Path, model: Path, events: np.ndarray, out: Path, repeats: int = 0
) -> subprocess.CompletedProcess:
    """This script on events in a subprocess, site ahead of the venv (whose onnxruntime it shadows)."""
    np.save(out / "in.npy", events)
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    cmd = [sys.executable, __file__, model, out / "in.npy", out, str(repeats)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


def main(model: str, inputs: str, out_dir: str, repeats: int = 0) -> None:
    import onnxruntime as ort  # the one on PYTHONPATH

    wall, cpu = time.perf_counter(), time.process_time()
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    session = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    load = (time.perf_counter() - wall, time.process_time() - cpu)
    feeds = {"events": np.load(inputs)}
    outputs = session.run(None, feeds)
    runs = []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        session.run(None, feeds)
        runs.append((time.perf_counter() - wall, time.process_time() - cpu))
    np.savez(Path(out_dir) / "out.npz", *outputs)
    median = [float(np.median(column)) for column in zip(*runs, strict=True)] if runs else [None, None]
    result = {"version": ort.__version__, "load_s": load[0], "load_cpu_s": load[1]}
    result |= {"run_s": median[0], "run_cpu_s": median[1]}
    (Path(out_dir) / "result.json").write_text(json.dumps(result))


if __name__ == "__main__":
    main(*sys.argv[1:4], *[int(a) for a in sys.argv[4:5]])
