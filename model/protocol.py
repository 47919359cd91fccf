"""The paper's benchmark protocol on the simulated sequences (docs/DESIGN.md; results in docs/RESULTS.md).

- windows: one per ground-truth pose (200 Hz), the last N + 1 events at or before it;
- one scene-specific network per sequence for every model compared, trained by
  `pepnet train` with the same optimiser, loss, epochs and batch for all;
- splits: random 70/30 with a fixed seed per sequence, or novel (the last 30% in
  time); validation is carved out of the training part, never the test part;
- beside the networks, two references on the same test windows: the constant
  pose (the training windows' mean target) and the nearest-window floor (the
  pose of the training window closest in time, which a lookup table achieves).

`run` is resumable: a finished (sequence, model) keeps its evaluation, an
interrupted one resumes from its last.pt. Results go to
OUT/<split>/<model>/<sequence>/ (checkpoints, history.json, metrics.json).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from pepnet.files import write_bytes_atomic
from pepnet.model.metrics import WindowErrors, mean_of_medians

REFERENCES = ("constant", "nearest-window")


def run(
    benchmark_dir: str | Path,
    out: str | Path,
    models: list[str],
    split: str = "random",
    epochs: int = 20,
    only: list[str] | None = None,
    windows: str = "pose",
    **train_options: object,
) -> dict:
    """Train and score every model on every sequence (or those named in only); returns the report.

    windows = "stream" (an ablation) cuts the sequence into consecutive windows of N + 1 events
    instead, about twice as many here: every event used once, as the authors' data script does.
    """
    from pepnet.model.benchmark import sequence_paths
    from pepnet.model.evaluate import evaluate
    from pepnet.model.train import TrainConfig, train

    paths = [p for p in sequence_paths(benchmark_dir) if only is None or p.name in only]
    root = Path(out) / split
    for path in paths:
        write_references(path, root, split, windows)
        for model in models:
            run_dir = root / model / path.name
            if _finished(run_dir, epochs):
                continue
            cfg = TrainConfig(
                sequences=[str(path)],
                out=str(run_dir),
                model=model,
                split=split,
                epochs=epochs,
                windows=windows,
            )
            cfg = replace(cfg, **train_options)  # type: ignore[arg-type]
            if (run_dir / "last.pt").is_file():
                cfg = replace(cfg, resume=str(run_dir / "last.pt"))
            train(cfg)
            evaluate(run_dir / "best.pt", run_dir, plots=False)
            write_bytes_atomic(run_dir / "done.json", json.dumps({"epochs": epochs}).encode())
    return report(root)


def _finished(run_dir: Path, epochs: int) -> bool:
    done = run_dir / "done.json"
    return done.is_file() and json.loads(done.read_text())["epochs"] >= epochs


def write_references(path: Path, root: Path, split: str, windows: str = "pose") -> dict:
    """The constant pose and the nearest-window floor on one sequence's test windows.

    Written as root/<reference>/<sequence>/metrics.json, beside the networks' evaluations.
    """
    from pepnet.model.train import TrainConfig, prepare_sequences, targets

    (s,) = prepare_sequences(TrainConfig(sequences=[str(path)], split=split, windows=windows))
    y = targets(s.labels)
    seen = np.concatenate([s.train, s.val])  # everything a network may learn from
    predictions = {
        "constant": np.repeat(y[s.train].mean(axis=0, keepdims=True), len(s.test), 0),
        "nearest-window": y[nearest_in_time(s.labels.t_end, seen, s.test)],
    }
    reports = {}
    for name, pred in predictions.items():
        errors = WindowErrors.compute(
            pred, s.labels.translation[s.test], s.labels.quaternion[s.test], s.labels.euler[s.test]
        )
        reports[name] = {"model": name, "split": split, "sequences": {s.name: errors.summary()}}
        folder = root / name / s.name
        folder.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(folder / "metrics.json", json.dumps(reports[name], indent=2).encode())
    return reports


def nearest_in_time(t_end: np.ndarray, seen: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """For each query window, the seen window whose end time is closest (the earlier one on a tie)."""
    order = seen[np.argsort(t_end[seen], kind="stable")]
    at = np.clip(np.searchsorted(t_end[order], t_end[queries]), 1, max(len(order) - 1, 1))
    before, after = order[at - 1], order[np.minimum(at, len(order) - 1)]
    closer_before = np.abs(t_end[queries] - t_end[before]) <= np.abs(t_end[after] - t_end[queries])
    return np.where(closer_before, before, after)


def report(root: str | Path) -> dict:
    """Every finished evaluation under root (= OUT/<split>): {model: {sequence: medians}} and means."""
    root = Path(root)
    table: dict[str, dict[str, dict]] = {}
    for metrics in sorted(root.glob("*/*/metrics.json")):  # <model>/<sequence>/metrics.json
        table.setdefault(metrics.parts[-3], {}).update(json.loads(metrics.read_text())["sequences"])
    return {
        model: {"sequences": per_sequence, "mean": mean_of_medians(per_sequence)}
        for model, per_sequence in table.items()
    }


def curves(root: str | Path, out: str | Path) -> list[Path]:
    """One learning-curve figure per sequence (every model's history.json under root = OUT/<split>)."""
    from pepnet.model.plots import learning_curves

    root, out = Path(root), Path(out)
    by_sequence: dict[str, dict[str, list[dict]]] = {}
    for history in sorted(root.glob("*/*/history.json")):  # <model>/<sequence>/history.json
        by_sequence.setdefault(history.parts[-2], {})[history.parts[-3]] = json.loads(history.read_text())
    paths = []
    for sequence, histories in sorted(by_sequence.items()):
        paths.append(out / f"curves_{sequence}.png")
        learning_curves(histories, paths[-1], title=f"{sequence}, {root.name} split")
    return paths


def markdown(result: dict, reference: str, order: list[str] | None = None) -> str:
    """Per-sequence medians of every model, then, over the sequences every model has, the mean of the
    medians, each mean's ratio to the reference's, and on how many of them each model's score
    (median m + median rad, the paper's Fig. 1) beats the reference's."""
    models = order or sorted(result, key=lambda m: (m in REFERENCES, m))
    sequences = sorted({s for m in models for s in result[m]["sequences"]})
    common = [s for s in sequences if all(s in result[m]["sequences"] for m in models)]
    lines = [
        "| sequence | " + " | ".join(f"{m} (m) | {m} (deg)" for m in models) + " |",
        "| --- |" + " ---: | ---: |" * len(models),
    ]
    for name in sequences:
        cells = []
        for m in models:
            s = result[m]["sequences"].get(name)
            cells += (
                [f"{s['median_translation_m']:.4f}", f"{s['median_rotation_deg']:.3f}"] if s else ["", ""]
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if not common:
        return "\n".join(lines) + "\n"

    def mean(m: str, key: str) -> float:
        return float(np.mean([result[m]["sequences"][s][key] for s in common]))

    def score(m: str, s: str) -> float:
        medians = result[m]["sequences"][s]
        return medians["median_translation_m"] + np.radians(medians["median_rotation_deg"])

    means = [(mean(m, "median_translation_m"), mean(m, "median_rotation_deg")) for m in models]
    ref_t, ref_d = means[models.index(reference)]
    label = f"mean of medians ({len(common)} sequences)"
    lines.append(f"| **{label}** | " + " | ".join(f"**{t:.4f}** | **{d:.3f}**" for t, d in means) + " |")
    lines.append(
        f"| ratio to {reference} | "
        + " | ".join(
            f"{t / ref_t:.2f}x | {d / ref_d:.2f}x" if ref_d > 0 else f"{t / ref_t:.2f}x | " for t, d in means
        )
        + " |"
    )
    wins = [sum(score(m, s) < score(reference, s) for s in common) for m in models]
    lines.append(
        f"| sequences better than {reference} (m + rad) | "
        + " | ".join(f"{w} of {len(common)} | " for w in wins)
        + " |"
    )
    return "\n".join(lines) + "\n"
