"""The temporal prior of a joint's position: where the person's own path around the frame puts it
(harvest_tasks/identity/path_prediction.py), as one more factor of the joint's unary.

The unary of joint j at x is multiplied by epsilon + (1 - epsilon) exp(-|x - p_j|^2 / (2 sigma^2)),
p_j the prediction: a normal scaled to 1 at its centre, over a floor of epsilon. Far from the
prediction the evidence keeps that share of its weight, so a wrong prediction costs at most
log(1 / epsilon) nats against what the views agree on and cannot veto it. It is a unary, so the
tree stays a tree and sum-product stays exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def log_temporal_prior(points: torch.Tensor, predictions: torch.Tensor, sigma: float, epsilon: float) -> torch.Tensor:
    """log(epsilon + (1 - epsilon) exp(-|points - predictions|^2 / (2 sigma^2))), broadcast:
    points (..., 3) and predictions (..., 3) -> (...); 0 (no prior) where the prediction is unknown
    (NaN). sigma in world units; 0 < epsilon <= 1 (1: no prior)."""
    if not 0 < epsilon <= 1:
        raise ValueError(f"epsilon must lie in (0, 1], got {epsilon}")
    known = torch.isfinite(predictions).all(-1)
    squared = ((points - torch.nan_to_num(predictions)) ** 2).sum(-1)
    if epsilon == 1:
        return torch.zeros_like(squared)
    value = torch.logaddexp(torch.full_like(squared, math.log(epsilon)),
                            math.log1p(-epsilon) - squared / (2 * sigma ** 2))
    return torch.where(known, value, torch.zeros_like(value))


@dataclass(frozen=True)
class TemporalPrior:
    """The temporal prior of one frame's joints, or of a batch of frames' (a leading B axis)."""

    predictions: torch.Tensor  # (J, 3) or (B, J, 3) world, NaN: no prior for that joint
    sigma: float  # world units
    epsilon: float  # in (0, 1]

    def per_joint(self, points: torch.Tensor) -> torch.Tensor:
        """Every joint's log prior at every point: points (N, 3) -> (J, N); a batch: (B, N, 3) -> (B, J, N)."""
        return log_temporal_prior(points.unsqueeze(-3), self.predictions.to(points.dtype).unsqueeze(-2),
                                  self.sigma, self.epsilon)

    def owned(self, points: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
        """Each point's log prior for its own joint: points (N, 3), owner (N,) joint indices -> (N,)."""
        return log_temporal_prior(points, self.predictions.to(points.dtype)[owner], self.sigma, self.epsilon)
