"""The settings of a training run, declared once: each field is a TOML key of `pepnet train --config`
and a flag of `pepnet train` (pepnet/options.py builds the flags), with its default and help here.

Torch-free, so that the command line can build its flags without loading torch.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any


def setting(default: Any, help: str) -> Any:
    """A field with the help its flag shows."""
    return field(default=default, metadata={"help": help})


@dataclass
class TrainConfig:
    sequences: list[str] = field(
        default_factory=list, metadata={"help": "IJRR-layout sequence folders or zips."}
    )
    out: str = setting("runs/train", "Run folder: last.pt, best.pt, history.json.")
    model: str = setting("pepnet-tiny", "pepnet, pepnet-tiny, baseline or baseline-tiny (frame CNNs).")
    split: str = setting("random", "random (seeded, over windows) or novel (the last part in time).")
    windows: str = setting(
        "pose", "pose (one per ground-truth pose, the paper's protocol) or stream (consecutive, as served)."
    )
    sampling: str = setting(
        "fixed", "fixed (the deterministic rule, sampling indices cached) or random (N of N + 1 each epoch)."
    )
    loss: str = setting("norm", "norm (the paper's ||.||_2 terms) or mse (squared, as the authors' code).")
    amp: bool = setting(False, "bf16 autocast for the forward pass (CPUs with AMX, recent GPUs).")
    arch: dict = field(
        default_factory=dict,
        metadata={"help": "Changes to the network's configuration (ablations), such as pool=max."},
    )
    # drawn per step after sampling, so that the cached neighbourhoods stay those of the events
    jitter: float = setting(
        0.0, "Std of Gaussian noise on the training points' normalised (x, y, t): augmentation."
    )
    test_fraction: float = setting(0.3, "Part of each sequence's windows held out for the test.")
    val_fraction: float = setting(0.1, "Part of the training windows kept for validation.")
    max_windows: int | None = setting(None, "Evenly spaced windows kept per sequence (default: all).")
    num_points: int = setting(1024, "N: the events a window's points are sampled to.")
    epochs: int = setting(30, "Passes over the training windows.")
    batch_size: int = setting(32, "Windows per step, shared by the training processes.")
    lr: float = setting(1e-3, "Adam's learning rate, the start of the cosine schedule.")
    weight_decay: float = setting(1e-4, "Adam's weight decay.")
    alpha: float = setting(0.5, "Weight of the loss's translation term (the paper's Table 5).")
    beta: float = setting(0.5, "Weight of the loss's rotation term (the paper's Table 5).")
    seed: int = setting(0, "Seeds the split, and the training run unless init_seed is given.")
    init_seed: int | None = setting(
        None, "Seeds the weights, batch order, draws and dropout alone (same split): run-to-run spread."
    )
    num_workers: int = setting(0, "DataLoader worker processes (0: load in the training process).")
    processes: int | None = setting(
        None,
        "Training processes on this machine's CPU, one thread each (DDP, gloo), each with "
        "batch_size / processes windows (default: one per core, at most one per 16 windows; "
        "1: one process with `threads` threads). Under torchrun, torchrun's processes.",
    )
    sync_batchnorm: bool = setting(
        True,
        "BatchNorm over the whole step's batch when several processes train (false: each process's "
        "own windows, faster on CPU for PEPNet-tiny, a different training curve).",
    )
    threads: int | None = setting(None, "Torch threads of a single process (default: torch's own).")
    device: str = setting("auto", "auto, cpu or cuda.")
    resume: str | None = setting(None, "Continue from a last.pt with its settings (flags override them).")

    def __post_init__(self) -> None:
        # the names live beside the code that uses them, which needs torch
        from pepnet.model import networks
        from pepnet.model.data.windows import WINDOW_KINDS
        from pepnet.model.loss import LOSSES

        if self.model not in networks.MODELS:
            raise ValueError(f"model: must be one of {list(networks.MODELS)}, got {self.model!r}")
        for name, allowed in (
            ("split", ("random", "novel")),
            ("windows", WINDOW_KINDS),
            ("sampling", ("fixed", "random")),
            ("loss", LOSSES),
            ("device", ("auto", "cpu", "cuda")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if not 0 < self.test_fraction < 1 or not 0 < self.val_fraction < 1:
            raise ValueError("test_fraction and val_fraction: must lie strictly between 0 and 1")
        for name in ("epochs", "batch_size", "num_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be at least 1, got {getattr(self, name)}")
        if self.batch_size < 2:
            raise ValueError("batch_size: BatchNorm needs at least 2 windows per batch")
        if self.processes is not None and not 1 <= self.processes <= self.batch_size // 2:
            raise ValueError(
                f"processes: must be 1 to batch_size / 2 (BatchNorm needs 2 windows per process), "
                f"got {self.processes}"
            )
        if not 0 <= self.jitter < 0.1:
            raise ValueError(
                f"jitter: must be >= 0 and below 0.1 (a std on coordinates in [0, 1]), got {self.jitter}"
            )
        if self.jitter and self.model in networks.BASELINES:
            raise ValueError(f"jitter: applies to the point networks only, not to {self.model!r}")

    @property
    def run_seed(self) -> int:
        return self.seed if self.init_seed is None else self.init_seed

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: object) -> TrainConfig:
        """A TOML file of TrainConfig keys; overrides that are not None win (the command's flags)."""
        path = Path(path)
        try:
            values = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"config: cannot read {path}: {err}") from None
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"config: {path} has unknown keys {unknown}; known keys are {sorted(known)}")
        return cls(**{**values, **{k: v for k, v in overrides.items() if v is not None}})
