"""`pepnet evaluate`: the table, JSON and plots of a trained checkpoint, checked against a recomputation."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from train_support import tiny_sequence
from typer.testing import CliRunner

from pepnet.cli import app
from pepnet.events import window_points
from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.evaluate import comparison_table, evaluate
from pepnet.model.train import TrainConfig, prepare_sequences, train


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "run"
    train(TrainConfig(sequences=[str(tiny_sequence())], out=str(out), epochs=1, batch_size=8, max_windows=48,
                      threads=1))  # fmt: skip
    return out / "best.pt"


def test_metrics_match_an_independent_recomputation(checkpoint: Path, tmp_path: Path) -> None:
    report = evaluate(checkpoint, tmp_path, plots=False)
    ckpt = load_checkpoint(checkpoint)
    (s,) = prepare_sequences(TrainConfig(sequences=[str(tiny_sequence())], max_windows=48))
    network = ckpt.build_model().eval()
    ev = s.sequence.events
    points = np.stack(
        [window_points(ev.t[a:b], ev.x[a:b], ev.y[a:b], 1024, 240, 180) for a, b in s.bounds[s.test]]
    )
    with torch.no_grad():
        pred = (
            network(torch.from_numpy(points)).double().numpy() * ckpt.label_stats.std + ckpt.label_stats.mean
        )
    t_err = np.linalg.norm(pred[:, :3] - s.labels.translation[s.test], axis=1)
    r_err = np.degrees(
        (
            Rotation.from_euler("xyz", pred[:, 3:]).inv() * Rotation.from_quat(s.labels.quaternion[s.test])
        ).magnitude()
    )
    row = report["sequences"][s.name]
    assert row["windows"] == len(s.test) == ckpt.data_summary["sequences"][0]["test"]
    assert row["median_translation_m"] == pytest.approx(np.median(t_err), rel=1e-5)
    assert row["median_rotation_deg"] == pytest.approx(np.median(r_err), rel=1e-4)
    assert report["mean"]["median_translation_m"] == row["median_translation_m"]  # one sequence
    assert json.loads((tmp_path / "metrics.json").read_text()) == report


def test_cli_writes_table_json_and_plots(checkpoint: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["evaluate", str(checkpoint), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    name = "shapes_6dof"
    table = (tmp_path / "metrics.md").read_text()
    assert "rotation (deg, geodesic)" in table and "Euler L2, authors' code" in table
    assert f"| {name} |" in table and "**mean of medians**" in table
    for png in ("errors.png", f"trajectory_{name}.png", "attention.png"):
        image = matplotlib.image.imread(tmp_path / png)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100, png
    text = comparison_table([tmp_path, tmp_path])
    assert "1.00x | 1.00x" in text and f"| {name} |" in text


def test_evaluation_of_a_baseline_checkpoint(tmp_path: Path) -> None:
    train(TrainConfig(sequences=[str(tiny_sequence())], out=str(tmp_path / "b"), model="baseline", epochs=1,
                      batch_size=8, max_windows=48))  # fmt: skip
    report = evaluate(tmp_path / "b" / "best.pt", tmp_path / "e")
    assert report["model"] == "posenet-baseline" and np.isfinite(report["mean"]["median_rotation_deg"])
    assert (tmp_path / "e" / "errors.png").is_file() and not (tmp_path / "e" / "attention.png").exists()
