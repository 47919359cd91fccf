"""The floor every model must clear: predict the training windows' mean pose for every test window.

Usage: python docs/results/constant_reference.py  (after `pepnet benchmark build data/benchmark`)
Prints the mean of the per-sequence medians on both splits, with the settings of reproduce.sh.
"""

from __future__ import annotations

import numpy as np

from pepnet.model.benchmark import SEQUENCES
from pepnet.model.metrics import WindowErrors, mean_of_medians
from pepnet.model.train import TrainConfig, label_stats, prepare_sequences

paths = [f"data/benchmark/{s.name}" for s in SEQUENCES]
for split in ("random", "novel"):
    splits = prepare_sequences(TrainConfig(sequences=paths, split=split, max_windows=300))
    mean = np.asarray(label_stats(splits).mean)
    rows = {}
    for s in splits:
        lab, test = s.labels, s.test
        pred = np.tile(mean, (len(test), 1))
        rows[s.name] = WindowErrors.compute(
            pred, lab.translation[test], lab.quaternion[test], lab.euler[test]
        ).summary()
    m = mean_of_medians(rows)
    print(
        f"{split}: {m['median_translation_m']:.4f} m, {m['median_rotation_deg']:.3f} deg (geodesic), "
        f"{m['median_euler_l2_deg']:.3f} deg (Euler L2)"
    )
