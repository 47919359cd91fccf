"""A frame-based baseline: a compact PoseNet-style CNN on two-channel event-count images.

The paper's claim is that a point network beats networks on event frames. This
is the frame side of that comparison: the events of the very same window
(all N + 1 of them) are counted per pixel and polarity into a [2, H, W] image
(optionally downsampled by an integer factor), and a small convolutional
backbone with a regression head predicts the same standardised 6-vector
(translation, Euler 'xyz') under the same loss, optimiser and budget as PEPNet.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn


@dataclass(frozen=True)
class BaselineConfig:
    name: str = "posenet-baseline"
    sensor: tuple[int, int] = (240, 180)  # (width, height) in pixels
    num_points: int = 1024  # N: the windows hold N + 1 events, as for PEPNet
    downsample: int = 2  # pixels per image cell along each axis: 240 x 180 -> 120 x 90
    channels: tuple[int, ...] = (16, 32, 64, 64)  # one stride-2 3x3 conv block each
    pooled: tuple[int, int] = (6, 8)  # (rows, cols) kept before the head: pose needs where, not only what
    head_width: int = 128
    dropout: float = 0.5

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the event-count image."""
        w, h = self.sensor
        return -(-h // self.downsample), -(-w // self.downsample)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BaselineConfig:
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**values)


def event_frame(
    x: npt.ArrayLike, y: npt.ArrayLike, p: npt.ArrayLike, config: BaselineConfig
) -> npt.NDArray[np.float32]:
    """Events of one window -> float32 [2, H, W] counts: channel 0 negative (p = 0), channel 1 positive."""
    h, w = config.image_size
    row = np.asarray(y, np.int64) // config.downsample
    col = np.asarray(x, np.int64) // config.downsample
    cell = (np.asarray(p, np.int64) * h + row) * w + col
    return np.bincount(cell, minlength=2 * h * w).astype(np.float32).reshape(2, h, w)


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()
    )


class PoseCNN(nn.Module):
    def __init__(self, config: BaselineConfig):
        super().__init__()
        self.config = c = config
        widths = (2, *c.channels)
        self.backbone = nn.Sequential(*[_conv_block(a, b) for a, b in itertools.pairwise(widths)])
        self.pool = nn.AdaptiveAvgPool2d(c.pooled)
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(c.channels[-1] * c.pooled[0] * c.pooled[1], c.head_width),
            nn.BatchNorm1d(c.head_width),
            nn.ReLU(),
            nn.Dropout(c.dropout),
            nn.Linear(c.head_width, 6),
        )

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames [B, 2, H, W] event counts -> [B, 6] standardised pose."""
        x = self.backbone(torch.log1p(frames))  # log1p: a few busy pixels must not drown the rest
        return self.head(self.pool(x))  # [B, C, 6, 8] -> [B, 6]
