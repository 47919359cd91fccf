"""The exported ONNX model: portable (default domain, reference runtime), exact against PyTorch, typed
metadata, a Triton repository, clear errors on bad input.

Parity runs on real IJRR windows (tests/fixtures/ijrr) and random ones, with
non-trivial label statistics, so normalisation, sampling, the network and
de-standardisation are all checked in the graph.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from google.protobuf import text_format
from onnx.reference import ReferenceEvaluator
from scipy.spatial.transform import Rotation
from support import load_ijrr_slice, with_duplicates
from tritonclient.grpc import model_config_pb2
from typer.testing import CliRunner

from pepnet.cli import app
from pepnet.events import cut_windows, normalise, relative_points
from pepnet.export import ExportError, export_onnx, write_triton_repo
from pepnet.export.metadata import read_metadata
from pepnet.export.onnx_export import OPSET, euler_to_quaternion, index_names
from pepnet.model.checkpoint import Checkpoint, LabelStats, save_checkpoint
from pepnet.model.config import get_config
from pepnet.model.pepnet import build

torch.set_num_threads(1)
SENSOR = (240, 180)
N = 1024
SLICES = sorted(p.name for p in (Path(__file__).parent / "fixtures" / "ijrr").iterdir() if p.is_dir())
STATS = LabelStats(mean=[0.5, -0.2, 1.1, 0.1, -0.3, 0.2], std=[0.3, 0.25, 0.4, 0.6, 0.5, 0.7])

# Every operator the exported graph may use (all in the default ONNX domain). No GatherElements: onnx's
# ReferenceEvaluator takes at most 64 entries along its axis, OpenVINO wants indices shaped like the data.
ALLOWED_OPS = {
    "Add", "And", "ArgMax", "Cast", "Concat", "Constant", "ConstantOfShape", "Cos", "Div", "Equal",
    "Expand", "Floor", "Gather", "GatherND", "Gemm", "Greater", "GreaterOrEqual", "Identity", "LSTM",
    "Less", "LessOrEqual", "Log", "MatMul", "Max", "Min", "Mod", "Mul", "Neg", "Range", "ReduceL2",
    "ReduceMax", "ReduceMean", "ReduceProd", "ReduceSum", "Relu", "Reshape", "Scan", "Shape", "Sin",
    "Slice", "Softmax", "Split", "Sqrt", "Squeeze", "Sub", "TopK", "Transpose", "Unsqueeze", "Where",
}  # fmt: skip


def real_events() -> np.ndarray:
    """Every complete window of the 8 IJRR slices: [W, N, 3] of (x px, y px, t us relative)."""
    windows = []
    for name in SLICES:
        ev = load_ijrr_slice(name)
        for start, stop in cut_windows(len(ev["t"]), N):
            windows.append(relative_points(ev["t"][start:stop], ev["x"][start:stop], ev["y"][start:stop], N))
    return np.stack(windows)


def random_events(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.integers(0, SENSOR[0], (count, N))
    y = rng.integers(0, SENSOR[1], (count, N))
    t = np.sort(rng.integers(0, 50_000, (count, N)), axis=1)
    t -= t[:, :1]
    return np.stack([x, y, t], axis=-1).astype(np.float32)


def tricky_events() -> np.ndarray:
    """Repeated events and coarse coordinates (ties everywhere), and a window of one timestamp."""
    pts = with_duplicates(random_events(3, seed=5) / [SENSOR[0], SENSOR[1], 50_000.0])
    ev = (pts * [SENSOR[0], SENSOR[1], 50_000.0]).astype(np.float32)
    ev[..., 2] -= ev[:, :1, 2]
    ev[..., 2] = np.sort(np.maximum(ev[..., 2], 0), axis=1)
    flat = random_events(1, seed=6)
    flat[..., 2] = 0.0  # all timestamps equal: t must become 0, not NaN
    return np.concatenate([ev, flat])


@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    w = np.concatenate([real_events(), random_events(60, seed=1), tricky_events()])
    assert len(w) >= 100
    return w


def make_ckpt(variant: str) -> Checkpoint:
    torch.manual_seed(0)
    model = build(variant)
    # Non-trivial batch-norm statistics, so that eval-mode normalisation is exercised.
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    return Checkpoint(
        config=get_config(variant),
        state_dict=model.state_dict(),
        label_stats=STATS,
        data_summary={"sequences": ["shapes_rotation"], "windows": 123},
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    ckpt = make_ckpt("pepnet-tiny")
    path = export_onnx(
        ckpt, tmp_path_factory.mktemp("onnx") / "tiny.onnx", git_commit="abc123", debug_indices=True
    )
    return ckpt, path


def session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_batched(sess: ort.InferenceSession, events: np.ndarray, batch: int) -> list[np.ndarray]:
    parts = [sess.run(None, {"events": events[i : i + batch]}) for i in range(0, len(events), batch)]
    return [np.concatenate(outs) for outs in zip(*parts, strict=True)]


def torch_reference(ckpt: Checkpoint, events: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """PyTorch on the same windows: physical pose [W, 6] and the sampling indices of every stage."""
    model = ckpt.build_model().eval()
    points = torch.from_numpy(normalise(events, *SENSOR))
    with torch.no_grad():
        samples = model.sample(points)
        pose, _ = model.forward_sampled(points, samples)
    pose = pose.numpy() * np.array(STATS.std, np.float32) + np.array(STATS.mean, np.float32)
    return pose, [t.numpy() for pair in samples for t in pair]


def test_parity_with_pytorch_on_real_and_random_windows(tiny, windows):
    ckpt, path = tiny
    out = run_batched(session(path), windows, 32)
    names = [o.name for o in session(path).get_outputs()]
    assert names[:3] == ["translation", "euler", "quaternion"]
    pose, indices = torch_reference(ckpt, windows)
    for name, got, want in zip(index_names(3), out[3:], indices, strict=True):
        np.testing.assert_array_equal(got, want, err_msg=name)  # FPS and KNN indices: identical
    np.testing.assert_allclose(out[0], pose[:, :3], rtol=0, atol=1e-4)
    np.testing.assert_allclose(out[1], pose[:, 3:], rtol=0, atol=1e-4)


def test_full_variant_parity(tmp_path, windows):
    ckpt = make_ckpt("pepnet")
    path = export_onnx(ckpt, tmp_path / "pepnet.onnx", git_commit="abc123", debug_indices=True)
    picked = windows[::8]  # real, random and tricky windows alike
    out = run_batched(session(path), picked, 16)
    pose, indices = torch_reference(ckpt, picked)
    for got, want in zip(out[3:], indices, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(np.concatenate(out[:2], axis=1), pose, rtol=0, atol=1e-4)


@pytest.mark.parametrize("change", [{"t_scale": 0.5}, {"stage_xyz": True}])
def test_ablated_networks_export_exactly(tmp_path, windows, change):
    """The ablations that change the sampling (t_scale) or the stages (stage_xyz) export too."""
    config = dataclasses.replace(get_config("pepnet-tiny"), **change)
    torch.manual_seed(0)
    ckpt = dataclasses.replace(make_ckpt("pepnet-tiny"), config=config, state_dict=build(config).state_dict())
    path = export_onnx(ckpt, tmp_path / "ablated.onnx", debug_indices=True)
    picked = windows[::4]
    out = run_batched(session(path), picked, 16)
    pose, indices = torch_reference(ckpt, picked)
    for name, got, want in zip(index_names(3), out[3:], indices, strict=True):
        np.testing.assert_array_equal(got, want, err_msg=name)
    np.testing.assert_allclose(np.concatenate(out[:2], axis=1), pose, rtol=0, atol=1e-4)


def test_batch_sizes_give_the_per_window_results_of_batch_one(tiny, windows):
    sess = session(tiny[1])
    events = windows[:32]
    single = run_batched(sess, events, 1)
    for batch in (7, 32):
        for a, b in zip(run_batched(sess, events, batch), single, strict=True):
            if a.dtype == np.int64:
                np.testing.assert_array_equal(a, b)
            else:
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)


def test_quaternion_matches_scipy(tiny, windows):
    out = run_batched(session(tiny[1]), windows[:40], 40)
    euler, quat = out[1], out[2]
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-6)
    want = Rotation.from_euler("xyz", euler.astype(np.float64)).as_quat(canonical=True)
    np.testing.assert_allclose(quat, want, atol=1e-5)


def test_euler_to_quaternion_over_the_whole_range():
    euler = np.random.default_rng(2).uniform(-np.pi, np.pi, (500, 3))
    got = euler_to_quaternion(torch.from_numpy(euler)).numpy()
    np.testing.assert_allclose(got, Rotation.from_euler("xyz", euler).as_quat(canonical=True), atol=1e-12)


def test_only_default_domain_operators_at_one_opset(tiny):
    model = onnx.load(str(tiny[1]))
    assert [(o.domain, o.version) for o in model.opset_import] == [("", OPSET)]

    def walk(graph: onnx.GraphProto):
        for node in graph.node:
            yield node
            for attr in node.attribute:
                subgraphs = [attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs)
                for sub in subgraphs:
                    yield from walk(sub)

    nodes = list(walk(model.graph))
    assert {n.domain for n in nodes} <= {"", "ai.onnx"}
    assert {n.op_type for n in nodes} - ALLOWED_OPS == set()
    assert not model.functions
    onnx.checker.check_model(model, full_check=True)
    inferred = onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    dims = {
        o.name: [d.dim_value or d.dim_param for d in o.type.tensor_type.shape.dim]
        for o in inferred.graph.output
    }
    assert dims["translation"][1:] == [3] and dims["euler"][1:] == [3] and dims["quaternion"][1:] == [4]
    (events,) = inferred.graph.input
    assert [d.dim_value or d.dim_param for d in events.type.tensor_type.shape.dim] == ["batch", N, 3]


def test_reference_runtime_agrees_with_onnxruntime(tiny, windows):
    """ONNX's pure-Python runtime, unpatched, runs the same file: nothing in it depends on onnxruntime."""
    events = windows[[0, 45, -1]]  # one real, one random, the window of one timestamp
    ref = ReferenceEvaluator(str(tiny[1])).run(None, {"events": events})
    got = session(tiny[1]).run(None, {"events": events})
    for a, b in zip(ref, got, strict=True):
        if b.dtype == np.int64:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def test_metadata_is_typed_and_complete(tiny):
    meta = read_metadata(tiny[1])
    assert (meta.variant, meta.sensor_width, meta.sensor_height, meta.num_points) == (
        "pepnet-tiny",
        240,
        180,
        N,
    )
    assert meta.label_mean == STATS.mean and meta.label_std == STATS.std
    assert meta.training_data == {"sequences": ["shapes_rotation"], "windows": 123}
    assert meta.git_commit == "abc123"
    assert meta.config["widths"] == [16, 32, 64]
    import pepnet

    assert meta.package_version == pepnet.__version__


def test_triton_repository_matches_the_model(tiny, tmp_path):
    root = write_triton_repo(tiny[1], tmp_path / "repo", max_batch_size=16)
    assert (root / "1" / "model.onnx").read_bytes() == tiny[1].read_bytes()
    config = text_format.Parse((root / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())
    assert config.name == "pepnet" and config.backend == "onnxruntime"
    assert config.max_batch_size == 16 and config.HasField("dynamic_batching")
    model = onnx.load(str(root / "1" / "model.onnx"))
    types = {
        onnx.TensorProto.FLOAT: model_config_pb2.TYPE_FP32,
        onnx.TensorProto.INT64: model_config_pb2.TYPE_INT64,
    }
    for declared, actual in [(config.input, model.graph.input), (config.output, model.graph.output)]:
        assert [t.name for t in declared] == [t.name for t in actual]
        for t, v in zip(declared, actual, strict=True):
            assert t.data_type == types[v.type.tensor_type.elem_type]
            assert list(t.dims) == [d.dim_value for d in v.type.tensor_type.shape.dim[1:]]  # after batch


def test_cli_export_writes_model_and_triton_repo(tmp_path):
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, make_ckpt("pepnet-tiny"))
    out, repo = tmp_path / "m" / "model.onnx", tmp_path / "repo"
    result = CliRunner().invoke(
        app, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--triton-repo", str(repo)]
    )
    assert result.exit_code == 0, result.output
    assert read_metadata(out).variant == "pepnet-tiny"
    assert (repo / "pepnet" / "config.pbtxt").is_file() and (repo / "pepnet" / "1" / "model.onnx").is_file()


def test_cli_errors_are_clear(tmp_path):
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, make_ckpt("pepnet-tiny"))
    out = tmp_path / "model.onnx"
    runner = CliRunner()
    missing = runner.invoke(app, ["export", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(out)])
    assert missing.exit_code != 0 and "no such file" in missing.output
    other = runner.invoke(
        app, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--variant", "pepnet"]
    )
    assert other.exit_code != 0 and "pepnet-tiny" in other.output
    assert not out.exists()


def test_weights_of_another_variant_are_refused(tmp_path):
    wrong = Checkpoint(
        config=get_config("pepnet-tiny"), state_dict=build("pepnet").state_dict(), label_stats=STATS
    )
    with pytest.raises(ExportError, match="do not fit variant 'pepnet-tiny'"):
        export_onnx(wrong, tmp_path / "m.onnx")
    assert list(tmp_path.iterdir()) == []


def test_unwritable_path_leaves_nothing_behind(tmp_path, monkeypatch):
    ckpt = make_ckpt("pepnet-tiny")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ExportError, match="out: cannot write"):
        export_onnx(ckpt, blocker / "m.onnx")
    with pytest.raises(ExportError, match="is a folder"):
        export_onnx(ckpt, tmp_path)

    def fail(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)  # the write fails at the last moment
    with pytest.raises(ExportError, match="No space left"):
        export_onnx(ckpt, tmp_path / "m.onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no model, no temporary file
