"""The networks `pepnet train` can fit, by name, and their checkpoints.

Both kinds are stored in the one format of model/checkpoint.py, which records
which network a file holds and that network's own config.
"""

from __future__ import annotations

from dataclasses import replace

from torch import nn

from pepnet.model.baseline import BaselineConfig, PoseCNN
from pepnet.model.checkpoint import Checkpoint, LabelStats
from pepnet.model.config import VARIANTS
from pepnet.model.pepnet import PEPNet

BASELINE = "baseline"
# The frame baselines by name: the compact CNN, and the same CNN at half the channels and a
# narrow head, which lands on PEPNet-tiny's parameter count (64,742 against 64,736): the
# paper's efficiency claim is per parameter.
BASELINES = {
    BASELINE: BaselineConfig(),
    "baseline-tiny": BaselineConfig(name="posenet-baseline-tiny", channels=(8, 16, 32, 32), head_width=32),
}
MODELS = (*VARIANTS, *BASELINES)


def create(model: str, sensor: tuple[int, int], num_points: int) -> nn.Module:
    """A fresh network by name: a PEPNet variant or a frame baseline, for this sensor and N."""
    if model in BASELINES:
        return PoseCNN(replace(BASELINES[model], sensor=sensor, num_points=num_points))
    if model not in VARIANTS:
        raise ValueError(f"model: must be one of {list(MODELS)}, got {model!r}")
    return PEPNet(replace(VARIANTS[model], sensor=sensor, num_points=num_points))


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
