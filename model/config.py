"""The one definition of the network's sizes and the named variants.

Torch-free so that the exporter, the server and `pepnet info` can all read it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

POOLS = ("attention", "max")
TEMPORALS = ("lstm", "none")


@dataclass(frozen=True)
class PEPNetConfig:
    name: str
    widths: tuple[int, ...] = (64, 128, 256)  # feature width D of each stage
    centroids: tuple[int, ...] = (512, 256, 128)  # FPS centroids of each stage
    local_blocks: tuple[int, ...] = (1, 1, 1)  # residual blocks per neighbour
    global_blocks: tuple[int, ...] = (1, 1, 3)  # residual blocks per centroid
    k: int = 24  # neighbours per centroid
    num_points: int = 1024  # N, events per window
    bottleneck: float = 0.5  # hidden width of a residual block, as a fraction of D
    lstm_hidden: int | None = None  # per direction; None means widths[-1] // 2
    head_width: int = 256
    dropout: float = 0.5
    sensor: tuple[int, int] = field(default=(240, 180))  # (width, height) in pixels
    # Ablations (docs/RESULTS.md); the defaults are the paper's network.
    pool: str = "attention"  # how a stage pools its K neighbours: attention or max
    temporal: str = "lstm"  # the last stage's steps: lstm (A-Bi-LSTM) or none (attention pooling only)
    # t's weight against x and y, in the sampling distances and the first stage's input; a power of
    # two, so that the scaled coordinates are exact and the export's indices stay PyTorch's
    t_scale: float = 1.0
    # The paper's other reading of grouping (its Eq. [N', K, 3 + 2D]): the neighbours' (x, y, t)
    # offsets from their centroid concatenated at every stage after the first; Algorithm 1 and the
    # authors' code (the default) group features alone there.
    stage_xyz: bool = False

    def __post_init__(self) -> None:
        stages = {len(self.widths), len(self.centroids), len(self.local_blocks), len(self.global_blocks)}
        if len(stages) != 1:
            raise ValueError("widths, centroids, local_blocks and global_blocks need one entry per stage")
        previous = self.num_points
        for c in self.centroids:
            if not self.k <= c <= previous:
                raise ValueError(f"centroids: each stage needs k <= centroids <= previous points, got {c}")
            previous = c
        if not (self.t_scale > 0 and math.frexp(self.t_scale)[0] == 0.5):
            raise ValueError(f"t_scale: must be a power of two (0.25, 0.5, 1, 2, ...), got {self.t_scale!r}")
        for name, allowed in (("pool", POOLS), ("temporal", TEMPORALS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: must be one of {list(allowed)}, got {getattr(self, name)!r}")

    @property
    def hidden(self) -> int:
        return self.lstm_hidden if self.lstm_hidden is not None else self.widths[-1] // 2

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PEPNetConfig:
        tuples = {k: tuple(v) for k, v in d.items() if isinstance(v, list)}
        return cls(**{**d, **tuples})


VARIANTS: dict[str, PEPNetConfig] = {
    "pepnet": PEPNetConfig(name="pepnet", widths=(64, 128, 256)),
    "pepnet-tiny": PEPNetConfig(name="pepnet-tiny", widths=(16, 32, 64)),
}


def get_config(variant: str) -> PEPNetConfig:
    try:
        return VARIANTS[variant]
    except KeyError:
        raise ValueError(f"variant: must be one of {sorted(VARIANTS)}, got {variant!r}") from None
