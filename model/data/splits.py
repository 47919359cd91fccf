"""Train/test splits over windows (docs/DESIGN.md, splits), as sorted int64 index arrays.

- random: a seeded 70/30 draw over all windows;
- novel: the first 70% of the sequence in time for training, the last 30% for testing;
- validation: carved out of the training part (never the test part) for model selection.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Indices = npt.NDArray[np.int64]


def _test_count(total: int, fraction: float) -> int:
    if not 0 < fraction < 1:
        raise ValueError(f"fraction: must be in (0, 1), got {fraction}")
    return round(total * fraction)


def random_split(num_windows: int, seed: int, test_fraction: float = 0.3) -> tuple[Indices, Indices]:
    """(train, test): a seeded random choice of round(num_windows * test_fraction) test windows."""
    order = np.random.default_rng(seed).permutation(num_windows)
    n_test = _test_count(num_windows, test_fraction)
    return np.sort(order[n_test:]).astype(np.int64), np.sort(order[:n_test]).astype(np.int64)


def novel_split(num_windows: int, test_fraction: float = 0.3) -> tuple[Indices, Indices]:
    """(train, test): the windows before and after the cut at (1 - test_fraction) of the sequence."""
    cut = num_windows - _test_count(num_windows, test_fraction)
    return np.arange(cut, dtype=np.int64), np.arange(cut, num_windows, dtype=np.int64)


def carve_validation(
    train_indices: npt.ArrayLike, fraction: float = 0.1, seed: int = 0
) -> tuple[Indices, Indices]:
    """(train, validation): a seeded random part of the training windows set aside."""
    train = np.asarray(train_indices, dtype=np.int64)
    train_part, val_part = random_split(len(train), seed, fraction)
    return train[train_part], train[val_part]
