"""The one exported file in the other runtimes our users deploy with: OpenVINO, tract, onnxruntime-web
(wasm, in Node) and the oldest onnxruntime the `serve` extra allows (ONNX's ReferenceEvaluator:
tests/test_export.py). Each runs the file unmodified on real IJRR windows and must give the FPS and KNN
indices of onnxruntime (which are PyTorch's, tests/test_export.py) and outputs within 1e-4.

Installed from the package registries as CI installs them: openvino and tract from the `dev` extra,
onnxruntime-web by `npm ci` from tests/runtimes/package-lock.json, onnxruntime at the `serve` extra's lower
bound by pip into a temporary folder.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import onnxruntime as ort
import openvino
import pytest
import tract
from runtimes.run_ort import install_oldest_onnxruntime, oldest_onnxruntime, run_in_onnxruntime
from test_export import make_ckpt, real_events, session

from pepnet import BUNDLED_MODEL
from pepnet.export import export_onnx

ROOT = Path(__file__).parent.parent
RUNTIMES = Path(__file__).parent / "runtimes"


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return export_onnx(
        make_ckpt("pepnet-tiny"),
        tmp_path_factory.mktemp("rt") / "tiny.onnx",
        git_commit="x",
        debug_indices=True,
    )


@pytest.fixture(scope="module")
def real() -> np.ndarray:
    return real_events()  # the 40 complete windows of the 8 fixture slices


@pytest.fixture(scope="module")
def expected(model, real) -> list[np.ndarray]:
    return session(model).run(None, {"events": real})


def assert_agrees(got: list[np.ndarray], want: list[np.ndarray]) -> None:
    """Indices identical, outputs within 1e-4."""
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        if b.dtype == np.int64:
            np.testing.assert_array_equal(a, b)  # the same farthest points and neighbours
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def openvino_outputs(path: Path, events: np.ndarray) -> list[np.ndarray]:
    # float32 as the file says: on CPUs with bfloat16 units OpenVINO's default is bfloat16 (5e-3 off)
    compiled = openvino.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    result = compiled.create_infer_request().infer({"events": events})
    return [result[o] for o in compiled.outputs]


def test_openvino_runs_the_file(model, real, expected):
    """Also the neighbours at distance ties: OpenVINO's TopK does not keep the lower index of equal
    values, the graph chooses among them itself (sampling_graph.nearest_in_index_order)."""
    for batch in (40, 7, 1):  # a dynamic batch
        assert_agrees(openvino_outputs(model, real[:batch]), [e[:batch] for e in expected])


def test_openvino_runs_the_bundled_model(real):
    """The trained weights: taking another neighbour at a distance tie moves their pose by about 4e-4."""
    assert_agrees(openvino_outputs(BUNDLED_MODEL, real), session(BUNDLED_MODEL).run(None, {"events": real}))


def test_tract_runs_the_file(model, real, expected):
    """tract with the batch fixed (its usual, optimised form); 8 windows, as tract's Scan is slow."""
    inference = tract.onnx().load(str(model))
    inference.set_input_fact(0, "8,1024,3,f32")
    runnable = inference.into_model().into_runnable()
    got = [t.to_numpy() for t in runnable.run([real[:8]])]
    assert_agrees(got, [e[:8] for e in expected])


def _registry_reachable(host: str) -> bool:
    try:
        socket.create_connection((host, 443), timeout=3).close()
        return True
    except OSError:
        return False


@pytest.mark.network
def test_the_oldest_onnxruntime_runs_the_file(model, real, expected, tmp_path):
    if not _registry_reachable("pypi.org"):
        pytest.skip("pypi.org unreachable: cannot install the oldest onnxruntime")
    install_oldest_onnxruntime(tmp_path / "site")
    done = run_in_onnxruntime(tmp_path / "site", model, real, tmp_path)
    assert done.returncode == 0, done.stderr
    version = json.loads((tmp_path / "result.json").read_text())["version"]
    assert version.startswith(oldest_onnxruntime()), version  # not the venv's own
    with np.load(tmp_path / "out.npz") as out:
        assert_agrees([out[f"arr_{i}"] for i in range(len(out.files))], expected)


@pytest.fixture(scope="module")
def node_runtime(tmp_path_factory) -> Path:
    """tests/runtimes with onnxruntime-web installed from its lock file, in a temporary copy."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.fail("Node.js 20 and npm are needed (make test builds the TypeScript SDK with them too)")
    if not _registry_reachable("registry.npmjs.org"):
        pytest.skip("registry.npmjs.org unreachable: cannot install onnxruntime-web")
    folder = tmp_path_factory.mktemp("node")
    for name in ("package.json", "package-lock.json", "run_web.mjs"):
        shutil.copy(RUNTIMES / name, folder / name)
    npm = ["npm", "ci", "--ignore-scripts", "--no-audit", "--no-fund"]
    subprocess.run(npm, cwd=folder, check=True, capture_output=True, timeout=300)
    return folder


@pytest.mark.network
def test_onnxruntime_web_runs_the_file(model, real, expected, node_runtime, tmp_path):
    events = np.ascontiguousarray(real[:8])
    events.tofile(tmp_path / "in.bin")
    cmd = ["node", node_runtime / "run_web.mjs", model, tmp_path / "in.bin", "8", "1024", tmp_path]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "result.json").read_text())
    types = {"float32": np.float32, "int64": np.int64}
    got = [
        np.fromfile(tmp_path / f"{o['name']}.bin", types[o["type"]]).reshape(o["dims"])
        for o in result["outputs"]
    ]
    assert [o["name"] for o in result["outputs"]] == [
        o.name for o in ort.InferenceSession(model).get_outputs()
    ]
    assert_agrees(got, [e[:8] for e in expected])
