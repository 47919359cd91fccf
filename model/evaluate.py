"""`pepnet evaluate`: the paper's table for a checkpoint, on the test windows it never saw.

The test windows are re-derived from the checkpoint's own record of its data
(sequences, split, seed, N, thinning), so a model is always scored on the
part of each sequence that was held out of its training and validation.
Writes `metrics.json`, `metrics.md` and the PNG plots (model/plots.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from pepnet.files import write_bytes_atomic
from pepnet.model import networks
from pepnet.model.checkpoint import LabelStats, load_checkpoint
from pepnet.model.metrics import MEDIANS, WindowErrors, mean_of_medians


@torch.no_grad()
def predict(
    network: nn.Module,
    dataset: Dataset,
    stats: LabelStats,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted poses [W, 6] (translation m, Euler rad: de-standardised) and the window indices [W]."""
    was_training = network.training
    network.eval()
    from pepnet.model.data.samples import batch_samples

    key = networks.input_key(network)
    preds, indices = [], []
    try:
        for item in DataLoader(dataset, batch_size):
            pred = network(item[key].to(device), *batch_samples(item, torch.device(device)))
            preds.append(pred.cpu().double().numpy())
            indices.append(item["index"].numpy())
    finally:
        network.train(was_training)
    pred = np.concatenate(preds) * np.asarray(stats.std) + np.asarray(stats.mean)
    return pred, np.concatenate(indices)


def window_errors(pred: np.ndarray, indices: np.ndarray, labels) -> WindowErrors:
    return WindowErrors.compute(
        pred, labels.translation[indices], labels.quaternion[indices], labels.euler[indices]
    )


def validate(network, val_sets: dict, splits, stats: LabelStats, batch_size: int, device) -> dict[str, float]:
    """Mean over sequences of the validation medians, and the selection score (m + rad)."""
    per_sequence = {}
    for s in splits:
        if len(val_sets[s.name]) == 0:
            continue
        pred, idx = predict(network, val_sets[s.name], stats, batch_size, device)
        per_sequence[s.name] = window_errors(pred, idx, s.labels).summary()
    mean = mean_of_medians(per_sequence)
    score = mean["median_translation_m"] + np.radians(mean["median_rotation_deg"])
    return {
        "median_translation_m": mean["median_translation_m"],
        "median_rotation_deg": mean["median_rotation_deg"],
        "score": float(score),
    }


def evaluate(
    checkpoint: str | Path,
    out: str | Path,
    sequences: list[str] | None = None,
    batch_size: int = 64,
    plots: bool = True,
    device: str = "cpu",
) -> dict:
    """Score a checkpoint on its test windows; `sequences` replaces the recorded paths (same order)."""
    from pepnet.model.train import TrainConfig, attach_samples, prepare_sequences, window_dataset

    ckpt = load_checkpoint(checkpoint)
    summary = ckpt.data_summary
    recorded = [s["path"] for s in summary.get("sequences", [])]
    if not recorded and not sequences:
        raise ValueError(f"checkpoint: {checkpoint} records no sequences; name them")
    cfg = TrainConfig(
        sequences=list(sequences or recorded),
        split=summary.get("split", "random"),
        windows=summary.get("windows", "stream"),  # checkpoints from before pose windows used stream
        test_fraction=summary.get("test_fraction", 0.3),
        val_fraction=summary.get("val_fraction", 0.1),
        max_windows=summary.get("max_windows"),
        num_points=ckpt.config.num_points,
        seed=summary.get("seed", 0),
    )
    network = ckpt.build_model().to(device)
    splits = prepare_sequences(cfg)
    attach_samples(network, splits)
    per_sequence, results = {}, {}
    for s in splits:
        pred, idx = predict(
            network,
            window_dataset(network, s, "test", training=False, seed=0),
            ckpt.label_stats,
            batch_size,
            device,
        )
        errors = window_errors(pred, idx, s.labels)
        per_sequence[s.name] = errors.summary()
        results[s.name] = (pred, idx, errors)
    report = {
        "checkpoint": str(checkpoint),
        "model": ckpt.config.name,
        "split": cfg.split,
        "epoch": ckpt.extra.get("epoch"),
        "sequences": per_sequence,
        "mean": mean_of_medians(per_sequence),
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out / "metrics.json", json.dumps(report, indent=2).encode())
    write_bytes_atomic(out / "metrics.md", markdown_table(report).encode())
    if plots:
        from pepnet.model import plots as P

        P.error_boxes(
            {name: r[2] for name, r in results.items()},
            out / "errors.png",
            title=f"{report['model']}, {cfg.split} split",
        )
        for s in splits:
            pred, idx, _ = results[s.name]
            P.trajectory(
                s.labels, pred, idx, out / f"trajectory_{s.name}.png", title=f"{s.name} ({report['model']})"
            )
        if networks.input_key(network) == "points":
            s = splits[0]
            P.attention(
                network,
                window_dataset(network, s, "test", training=False, seed=0),
                out / "attention.png",
                title=f"A-Bi-LSTM attention, {s.name}",
            )
    return report


def markdown_table(report: dict) -> str:
    """The paper's table: one row per sequence, then the mean of the medians."""
    lines = [
        f"{report['model']}, {report['split']} split: median errors on the test windows",
        "",
        "| sequence | test windows | translation (m) | rotation (deg, geodesic) "
        "| rotation (deg, Euler L2, authors' code) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for name, s in report["sequences"].items():
        lines.append(f"| {name} | {s['windows']} | " + " | ".join(_fmt(k, s[k]) for k in MEDIANS) + " |")
    m = report["mean"]
    lines.append("| **mean of medians** | | " + " | ".join(f"**{_fmt(k, m[k])}**" for k in MEDIANS) + " |")
    return "\n".join(lines) + "\n"


def _fmt(key: str, value: float) -> str:
    return f"{value:.4f}" if key.endswith("_m") else f"{value:.3f}"


def comparison_table(runs: list[str | Path]) -> str:
    """Evaluations of one split side by side; the means also as ratios to the first run's (the reference)."""
    reports = [json.loads((Path(r) / "metrics.json").read_text()) for r in runs]
    names = list(reports[0]["sequences"])
    head = "| sequence | " + " | ".join(f"{r['model']} (m) | {r['model']} (deg)" for r in reports) + " |"
    lines = [head, "| --- |" + " ---: | ---: |" * len(reports)]
    for name in names:
        cells = []
        for r in reports:
            s = r["sequences"].get(name)
            cells += (
                [f"{s['median_translation_m']:.4f}", f"{s['median_rotation_deg']:.3f}"] if s else ["", ""]
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    mean = [(r["mean"]["median_translation_m"], r["mean"]["median_rotation_deg"]) for r in reports]
    lines.append(
        "| **mean of medians** | " + " | ".join(f"**{t:.4f}** | **{d:.3f}**" for t, d in mean) + " |"
    )
    ref_t, ref_d = mean[0]
    lines.append(
        f"| ratio to {reports[0]['model']} | "
        + " | ".join(f"{t / ref_t:.2f}x | {d / ref_d:.2f}x" for t, d in mean)
        + " |"
    )
    return "\n".join(lines) + "\n"
