"""The simulated benchmark's builder and the bundling of the shipped model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from train_support import tiny_sequence

from pepnet.export.metadata import read_metadata
from pepnet.model import benchmark
from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.data.windows import WINDOW_KINDS
from pepnet.model.train import TrainConfig, train


def test_benchmark_covers_both_scenes_and_all_motions_with_fixed_seeds() -> None:
    kinds = {(s.scene, s.motion) for s in benchmark.SEQUENCES}
    assert kinds == {(a, b) for a in ("shapes", "poster") for b in ("rotation", "translation", "6dof")}
    assert len({s.seed for s in benchmark.SEQUENCES}) == len(benchmark.SEQUENCES)


def test_build_writes_ijrr_folders_and_a_manifest_and_skips_what_exists(tmp_path: Path) -> None:
    (path,) = benchmark.build(tmp_path, duration_s=0.3, only=["poster_rotation"])
    assert path == tmp_path / "poster_rotation"
    assert {"events.txt", "groundtruth.txt", "calib.txt"} <= {p.name for p in path.iterdir()}
    recipe = json.loads((path / "simulation.json").read_text())["config"]
    assert (recipe["scene"], recipe["motion"], recipe["duration_s"]) == ("poster", "rotation", 0.3)
    stamp = (path / "events.txt").stat().st_mtime_ns
    benchmark.build(tmp_path, duration_s=0.3, only=["poster_rotation"])
    assert (path / "events.txt").stat().st_mtime_ns == stamp  # same recipe: kept, not simulated again
    assert benchmark.sequence_paths(tmp_path) == [path]
    with pytest.raises(ValueError, match="unknown sequence names"):
        benchmark.build(tmp_path, only=["hdr_boxes"])
    with pytest.raises(ValueError, match="run `pepnet benchmark build"):
        benchmark.sequence_paths(tmp_path / "nothing")


def test_bundle_strips_the_optimiser_and_exports_onnx_with_the_label_statistics(tmp_path: Path) -> None:
    train(TrainConfig(sequences=[str(tiny_sequence())], out=str(tmp_path / "run"), epochs=1, batch_size=8,
                      max_windows=32, threads=1))  # fmt: skip
    pt, onnx_path = benchmark.bundle(tmp_path / "run" / "best.pt", tmp_path / "assets")
    assert (pt.name, onnx_path.name) == ("pepnet-tiny.pt", "pepnet-tiny.onnx")
    source, shipped = load_checkpoint(tmp_path / "run" / "best.pt"), load_checkpoint(pt)
    assert "optimizer" in source.extra and "optimizer" not in shipped.extra and "history" in shipped.extra
    assert pt.stat().st_size < (tmp_path / "run" / "best.pt").stat().st_size
    meta = read_metadata(onnx_path)
    np.testing.assert_allclose(meta.label_mean, source.label_stats.mean)
    assert meta.variant == "pepnet-tiny" and meta.training_data["split"] == "random"
    # a simulated sequence: the model names its scene by the simulator's texture and scene seed
    assert (meta.scene, meta.scene_seed) == ("shapes", 7)


def test_the_bundled_model_is_scene_specific_and_names_its_scene() -> None:
    from pepnet import BUNDLED_MODEL
    from pepnet.model import scene_benchmark as sb

    meta = read_metadata(BUNDLED_MODEL)
    # trained on the scene benchmark's training paths of one scene, which anyone can simulate again
    spec = sb.get_scene("shapes")
    assert (meta.scene, meta.scene_seed) == (spec.texture, spec.scene_seed)
    trained = [p["motion_seed"] for p in meta.training_data["scene"]["paths"]]
    assert trained == list(spec.train_seeds[: len(trained)]) and not set(trained) & set(spec.held_out_seeds)
    assert meta.training_data["windows"] in WINDOW_KINDS
