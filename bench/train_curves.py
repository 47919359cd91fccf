"""The loss curves of the trainer of commit 075a600 and of the trainer as it is, on the same data.

Trains PEPNet-tiny on the first paths of a scene benchmark's scene (built by
`pepnet benchmark scene build`), twice with each trainer (init seeds 0 and 1:
the run-to-run spread): "075a600" is one process of 2 threads with the plain
operations (`train_ops.plain()`), "now" is `pepnet train`'s default (one
process of one thread per core, model/train_ops.py's forms). Writes each run's
history under OUT, the curves to `--plot`, and prints per epoch the training
loss and validation medians of every run, with the spread of each trainer and
the gap between them, and each run's windows per second.

    python bench/train_curves.py [--root data/scenes] [--paths 4] [--epochs 6]
        [--out runs/train-curves] [--plot docs/results/curves/trainer.png]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from pepnet.model import plots, train_ops
from pepnet.model.scene_benchmark import get_scene, scene_paths
from pepnet.model.train import TrainConfig, train

KEYS = ("train_loss", "median_translation_m", "median_rotation_deg")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="data/scenes")
    ap.add_argument("--scene", default="shapes")
    ap.add_argument("--paths", type=int, default=4)
    ap.add_argument("--windows-per-path", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--out", type=Path, default=Path("runs/train-curves"))
    ap.add_argument("--plot", type=Path, default=Path("docs/results/curves/trainer.png"))
    args = ap.parse_args()

    paths, _ = scene_paths(args.root, get_scene(args.scene), args.paths)
    base = TrainConfig(
        sequences=[str(p) for p in paths],
        model="pepnet-tiny",
        max_windows=args.windows_per_path,
        epochs=args.epochs,
        test_fraction=0.1,
        val_fraction=0.1,
    )
    histories: dict[str, list[dict]] = {}
    speed: dict[str, float] = {}
    for seed in args.seeds:  # the trainers in turns, so that the machine's load falls on both
        for trainer in ("075a600", "now"):
            name = f"{trainer}, seed {seed}"
            cfg = replace(base, out=str(args.out / f"{trainer}-seed{seed}"), init_seed=seed)
            t0 = time.perf_counter()
            if trainer == "075a600":
                with train_ops.plain():
                    train(replace(cfg, processes=1, threads=2))
            else:
                train(cfg)
            speed[name] = time.perf_counter() - t0
            histories[name] = json.loads((Path(cfg.out) / "history.json").read_text())

    title = f"PEPNet-tiny on {args.paths} {args.scene} paths: two trainers"
    plots.learning_curves(histories, args.plot, title)
    print(f"| epoch | {' | '.join(histories)} |")
    print(f"| ---: | {' | '.join('---' for _ in histories)} |")
    for e in range(args.epochs):
        cells = [" / ".join(f"{h[e][k]:.4g}" for k in KEYS) for h in histories.values()]
        print(f"| {e + 1} | {' | '.join(cells)} |")
    print("cells: training loss / validation median translation (m) / rotation (deg)")
    for key in KEYS:
        last = {n: h[-1][key] for n, h in histories.items()}
        spread = {t: [v for n, v in last.items() if n.startswith(t)] for t in ("075a600", "now")}
        print(
            f"last epoch {key}: 075a600 {min(spread['075a600']):.4g}-{max(spread['075a600']):.4g}, "
            f"now {min(spread['now']):.4g}-{max(spread['now']):.4g}"
        )
    windows = {n: sum(r["windows_per_s"] for r in h) / len(h) for n, h in histories.items()}
    print("training windows / s (mean over epochs):", {n: round(v, 1) for n, v in windows.items()})
    print("whole runs, s:", {n: round(v) for n, v in speed.items()})


if __name__ == "__main__":
    main()
