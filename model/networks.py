"""The networks `pepnet train` can fit, by name, and their checkpoints.

Both kinds are stored in the one format of model/checkpoint.py, which records
which network a file holds and that network's own config.
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import TypeVar

from torch import nn

from pepnet.model.baseline import BaselineConfig, PoseCNN
from pepnet.model.checkpoint import Checkpoint, LabelStats
from pepnet.model.config import VARIANTS, PEPNetConfig
from pepnet.model.pepnet import PEPNet

T = TypeVar("T", BaselineConfig, PEPNetConfig)

BASELINE = "baseline"
# The frame baselines by name: the compact CNN, and the same CNN at half the channels and a
# narrow head, which lands on PEPNet-tiny's parameter count (64,742 against 64,736): the
# paper's efficiency claim is per parameter.
BASELINES = {
    BASELINE: BaselineConfig(),
    "baseline-tiny": BaselineConfig(name="posenet-baseline-tiny", channels=(8, 16, 32, 32), head_width=32),
}
MODELS = (*VARIANTS, *BASELINES)


def create(model: str, sensor: tuple[int, int], num_points: int, arch: dict | None = None) -> nn.Module:
    """A fresh network by name: a PEPNet variant or a frame baseline, for this sensor and N.

    arch changes fields of the network's config (the ablations of docs/RESULTS.md).
    """
    changes = {k: tuple(v) if isinstance(v, list) else v for k, v in (arch or {}).items()}
    if model in BASELINES:
        return PoseCNN(replace(_changed(BASELINES[model], changes), sensor=sensor, num_points=num_points))
    if model not in VARIANTS:
        raise ValueError(f"model: must be one of {list(MODELS)}, got {model!r}")
    return PEPNet(replace(_changed(VARIANTS[model], changes), sensor=sensor, num_points=num_points))


def _changed(config: T, changes: dict) -> T:
    known = {f.name for f in fields(config)} - {"name", "sensor", "num_points"}  # type: ignore[arg-type]
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(
            f"arch: unknown keys {unknown} for {type(config).__name__}; known keys are {sorted(known)}"
        )
    return replace(config, **changes)  # type: ignore[type-var]


def input_key(network: nn.Module) -> str:
    """Which entry of a batch the network reads: event points or event-count frames."""
    return "frames" if isinstance(network, PoseCNN) else "points"


def to_checkpoint(
    network: nn.Module, label_stats: LabelStats, data_summary: dict, extra: dict | None = None
) -> Checkpoint:
    if not isinstance(network, PoseCNN | PEPNet):
        raise TypeError(f"network: cannot store a {type(network).__name__}")
    state = {k: v.detach().cpu().clone() for k, v in network.state_dict().items()}
    return Checkpoint(network.config, state, label_stats, data_summary, dict(extra or {}))
