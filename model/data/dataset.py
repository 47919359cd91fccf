"""The torch Dataset of windows: normalised points and the 6 regression targets.

Training samples randomly (docs/DESIGN.md, sampling: the authors' augmentation): N of the
window's N + 1 events drawn without replacement and re-sorted by time. Inference
samples with the deterministic rule of `pepnet.events.window_points`, the one
the server and the SDKs use. Random draws are seeded per (seed, epoch, window),
so they do not depend on the DataLoader's workers; call `set_epoch` each epoch.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset

from pepnet.events import window_points
from pepnet.model.data.types import Events, Sequence
from pepnet.model.data.windows import WindowLabels


class WindowDataset(Dataset):
    def __init__(
        self,
        sequence: Sequence,
        bounds: npt.NDArray[np.int64],
        labels: WindowLabels,
        indices: npt.ArrayLike,
        *,
        random_sampling: bool,
        seed: int = 0,
        n: int | None = None,
        samples: list[npt.NDArray[np.int16]] | None = None,
    ) -> None:
        """indices: which windows (rows of bounds and labels) this dataset serves, in its order.

        n: points per window; by default N, the window size of the bounds minus one.
        samples: the FPS / KNN indices of every row of bounds (model/data/samples.py); items
        then carry them, so that the network skips sampling. Only for deterministic sampling.
        """
        if samples is not None and random_sampling:
            raise ValueError("samples: precomputed indices fit only deterministic sampling")
        if samples is not None and any(len(a) != len(bounds) for a in samples):
            raise ValueError("samples: need one entry per window of bounds")
        self.samples = samples
        self.sequence = sequence
        self.bounds = np.asarray(bounds, dtype=np.int64)
        self.labels = labels
        self.indices = np.asarray(indices, dtype=np.int64)
        if len(self.bounds) != len(labels):
            raise ValueError(f"bounds ({len(self.bounds)}) and labels ({len(labels)}) must match")
        if len(self.indices) and not 0 <= self.indices.min() <= self.indices.max() < len(self.bounds):
            raise ValueError(f"indices: must be in 0..{len(self.bounds) - 1}")
        sizes = self.bounds[:, 1] - self.bounds[:, 0]
        self.num_points = int(n) if n is not None else int(sizes.min()) - 1 if len(sizes) else 0
        if len(sizes) and sizes.min() < self.num_points:
            raise ValueError(f"n: windows hold {sizes.min()} events, fewer than n={self.num_points}")
        self.random_sampling = random_sampling
        self.seed = seed
        self.epoch = 0
        self._targets = labels.targets  # [W, 6] float32

    def __len__(self) -> int:
        return len(self.indices)

    def set_epoch(self, epoch: int) -> None:
        """Different random draws each epoch, reproducible for a given seed."""
        self.epoch = epoch

    def window_index(self, k: int) -> int:
        """The window (row of bounds and labels) behind dataset item k."""
        return int(self.indices[k])

    def window_events(self, k: int) -> Events:
        """The raw events of dataset item k's window (for the frame-based baseline)."""
        start, stop = self.bounds[self.window_index(k)]
        return self.sequence.events[start:stop]

    @property
    def targets(self) -> npt.NDArray[np.float32]:
        """[len, 6] targets of all items, in dataset order (for the label statistics)."""
        return self._targets[self.indices]

    def points(self, k: int) -> npt.NDArray[np.float32]:
        """[n, 3] normalised (x / w, y / h, t relative / t span) points of item k."""
        ev = self.window_events(k)
        width, height = self.sequence.sensor
        if not self.random_sampling:
            return window_points(ev.t, ev.x, ev.y, self.num_points, width, height)
        rng = np.random.default_rng([self.seed, self.epoch, self.window_index(k)])
        keep = np.sort(rng.choice(len(ev), self.num_points, replace=False))  # time order kept
        return window_points(ev.t[keep], ev.x[keep], ev.y[keep], self.num_points, width, height)

    def __getitem__(self, k: int) -> dict:
        row = self.window_index(k)
        item: dict = {
            "points": torch.from_numpy(self.points(k)),
            "target": torch.from_numpy(self._targets[row].copy()),
            "index": row,
        }
        if self.samples is not None:
            item["samples"] = [torch.from_numpy(a[row]) for a in self.samples]
        return item
