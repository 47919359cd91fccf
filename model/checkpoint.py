"""Checkpoints: what a trained network is, in a file that loads with weights_only=True.

A checkpoint holds only tensors, numbers, strings, lists and dicts, so loading
one never unpickles arbitrary objects. It names the network it holds
("pepnet" or "baseline", the frame CNN) beside that network's own config, so
each tool builds the right one and refuses the other. Writes go to a temporary
file that is renamed into place, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from pepnet.files import atomic_write
from pepnet.model.baseline import BaselineConfig, PoseCNN
from pepnet.model.config import PEPNetConfig
from pepnet.model.pepnet import PEPNet

FORMAT = "pepnet-checkpoint/1"


@dataclass
class LabelStats:
    """Mean and std of the 6 regression targets (translation m, Euler rad) on the training set."""

    mean: list[float]
    std: list[float]

    def to_dict(self) -> dict:
        return {"mean": list(self.mean), "std": list(self.std)}


class CheckpointError(ValueError):
    pass


@dataclass
class Checkpoint:
    config: PEPNetConfig | BaselineConfig  # the network's own config; its type names the network
    state_dict: dict[str, torch.Tensor]
    label_stats: LabelStats
    data_summary: dict = field(default_factory=dict)  # what it was trained on (sequences, windows, split)
    extra: dict = field(default_factory=dict)  # training state: epoch, optimiser, scheduler, metrics

    @property
    def network(self) -> str:
        return "baseline" if isinstance(self.config, BaselineConfig) else "pepnet"

    @property
    def pepnet_config(self) -> PEPNetConfig:
        """The PEPNet config, for tools that only handle PEPNet (export); a baseline is refused."""
        if not isinstance(self.config, PEPNetConfig):
            raise CheckpointError(f"checkpoint: holds the frame baseline {self.config.name!r}, not PEPNet")
        return self.config

    def build_model(self) -> nn.Module:
        """The network this checkpoint holds (PEPNet or the frame baseline), with its weights."""
        model: nn.Module = (
            PoseCNN(self.config) if isinstance(self.config, BaselineConfig) else PEPNet(self.config)
        )
        model.load_state_dict(self.state_dict)
        return model

    def build_pepnet(self) -> PEPNet:
        model = PEPNet(self.pepnet_config)
        model.load_state_dict(self.state_dict)
        return model


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    path = Path(path)
    payload = {
        "format": FORMAT,
        "network": ckpt.network,
        "config": ckpt.config.to_dict(),
        "state_dict": ckpt.state_dict,
        "label_stats": ckpt.label_stats.to_dict(),
        "data_summary": ckpt.data_summary,
        "extra": ckpt.extra,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        torch.save(payload, f)


def load_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint: no such file {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"checkpoint: {path} is not a readable pepnet checkpoint ({err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint: {path} is not a {FORMAT} file")
    stats = payload["label_stats"]
    extra = payload.get("extra", {})
    # Files from before the "network" key kept a baseline's config in extra["baseline"].
    network = payload.get("network", "baseline" if "baseline" in extra else "pepnet")
    if network == "baseline":
        config: PEPNetConfig | BaselineConfig = BaselineConfig.from_dict(
            extra.get("baseline", payload["config"])
        )
    elif network == "pepnet":
        config = PEPNetConfig.from_dict(payload["config"])
    else:
        raise CheckpointError(f"checkpoint: {path} holds an unknown network {network!r}")
    return Checkpoint(
        config=config,
        state_dict=payload["state_dict"],
        label_stats=LabelStats(mean=list(stats["mean"]), std=list(stats["std"])),
        data_summary=payload.get("data_summary", {}),
        extra={k: v for k, v in extra.items() if k != "baseline"},
    )
