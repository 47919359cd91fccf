"""The evaluation's figures, as PNG files: the paper's Fig. 5 (error distributions per
sequence), predicted against true trajectories, and Fig. 6 (the A-Bi-LSTM's
attention over the 128 time-ordered steps)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display

import matplotlib.pyplot as plt
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from pepnet.model.metrics import WindowErrors


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_boxes(errors: dict[str, WindowErrors], path: str | Path, title: str = "") -> None:
    """Box plots of translation and rotation errors per sequence (quartile box, median band, as Fig. 5)."""
    names = list(errors)
    fig, (a, b) = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(names)), 4.2), layout="constrained")
    a.boxplot([errors[n].translation_m for n in names], showfliers=False)
    a.set_ylabel("translation error (m)")
    b.boxplot([errors[n].rotation_deg for n in names], showfliers=False)
    b.set_ylabel("rotation error (deg, geodesic)")
    for ax, label in ((a, "(a) translation"), (b, "(b) rotation")):
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right")
        ax.set_title(label)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title)
    _save(fig, Path(path))


def trajectory(labels, pred: np.ndarray, indices: np.ndarray, path: str | Path, title: str = "") -> None:
    """Position and Euler angles over time of the test windows: truth as a line, predictions as dots."""
    order = np.argsort(indices)
    idx, p = indices[order], pred[order]
    t = (labels.t_end - labels.t_end[0]) / 1e6
    fig, axes = plt.subplots(2, 3, figsize=(12, 5.5), sharex=True, layout="constrained")
    truth = np.concatenate([labels.translation, np.degrees(labels.euler)], axis=1)
    shown = np.concatenate([p[:, :3], np.degrees(p[:, 3:])], axis=1)
    names = ["x (m)", "y (m)", "z (m)", "roll x (deg)", "pitch y (deg)", "yaw z (deg)"]
    for k, ax in enumerate(axes.flat):
        ax.plot(t, truth[:, k], color="0.3", lw=1, label="true")
        ax.plot(t[idx], shown[:, k], ".", ms=3, color="tab:red", label="predicted (test)")
        ax.set_title(names[k], fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    _save(fig, Path(path))


@torch.no_grad()
def attention(network, dataset: Dataset, path: str | Path, title: str = "", windows: int = 4) -> None:
    """The temporal attention of a few windows over the last stage's time-ordered centroids (Fig. 6)."""
    network.eval()
    item = next(iter(DataLoader(dataset, min(windows, len(dataset)))))  # type: ignore[arg-type]
    _, weights = network.forward_with_attention(item["points"])  # [B, S3]
    fig, ax = plt.subplots(figsize=(8, 3.2), layout="constrained")
    steps = np.arange(weights.shape[1])
    for w, i in zip(weights.numpy(), item["index"].tolist(), strict=True):
        ax.plot(steps, w, lw=1.2, label=f"window {i}")
    ax.axhline(1 / len(steps), color="0.5", ls="--", lw=0.8, label="uniform")
    ax.set_xlabel("time-ordered step (centroid) of the A-Bi-LSTM")
    ax.set_ylabel("attention weight")
    ax.legend(fontsize=8, ncol=3)
    ax.set_title(title)
    _save(fig, Path(path))


def learning_curves(histories: dict[str, list[dict]], path: str | Path, title: str = "") -> None:
    """Per model, the training loss and the validation medians epoch by epoch (history.json records)."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), layout="constrained")
    panels = (
        ("train_loss", "training loss (standardised)"),
        ("median_translation_m", "validation median translation (m)"),
        ("median_rotation_deg", "validation median rotation (deg)"),
    )
    for ax, (key, label) in zip(axes, panels, strict=True):
        for model, history in histories.items():
            ax.plot([r["epoch"] for r in history], [r[key] for r in history], marker=".", label=model)
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    _save(fig, Path(path))


def error_against_distance(
    distance: np.ndarray, errors: dict[str, np.ndarray], path: str | Path, title: str = "", bins: int = 8
) -> None:
    """Median error (m + rad) of each model on held-out windows, against the windows' distance to the
    nearest training pose (m + rad), in quantile bins; the diagonal is the nearest-pose lookup."""
    edges = np.quantile(distance, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, distance, side="right") - 1, 0, bins - 1)
    centres = np.array([np.median(distance[which == b]) for b in range(bins)])
    fig, ax = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    ax.plot(centres, centres, "k--", label="nearest training pose (lookup)")
    for name, err in errors.items():
        ax.plot(centres, [np.median(err[which == b]) for b in range(bins)], marker="o", label=name)
    ax.set_xlabel("distance to the nearest training pose (m + rad)")
    ax.set_ylabel("median error (m + rad)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title(title)
    _save(fig, Path(path))
