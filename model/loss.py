"""The pose loss of the paper (docs/DESIGN.md, the network): alpha * ||p_hat - p||_2 + beta * ||r_hat - r||_2.

Both terms act on standardised targets (training-set mean and std), so that
metres and radians weigh alike; alpha = beta = 0.5 was best in the paper's
ablation. The weight penalty lambda * sum(w^2) is the optimiser's weight decay.
"""

from __future__ import annotations

import torch
from torch import nn

LOSSES = ("norm", "mse")


class PoseLoss(nn.Module):
    """kind "norm": the paper's loss; "mse": the squared norms, as the authors' later code trains."""

    def __init__(self, alpha: float = 0.5, beta: float = 0.5, kind: str = "norm"):
        super().__init__()
        if kind not in LOSSES:
            raise ValueError(f"loss: must be one of {list(LOSSES)}, got {kind!r}")
        self.alpha, self.beta, self.power = alpha, beta, 1 if kind == "norm" else 2

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target [B, 6] (translation 3, Euler 3, standardised) -> scalar, mean over the batch."""
        translation = torch.linalg.vector_norm(pred[:, :3] - target[:, :3], dim=-1) ** self.power  # [B]
        rotation = torch.linalg.vector_norm(pred[:, 3:] - target[:, 3:], dim=-1) ** self.power  # [B]
        return (self.alpha * translation + self.beta * rotation).mean()
