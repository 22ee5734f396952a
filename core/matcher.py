"""Winner-takes-all matching (the paper's Eq. 2): for each sample pick the expert
i* = argmin_i L_IL^i + lambda (1 - p_i). Returns indices only; no gradient flows here."""

from __future__ import annotations

import torch


def imitation_cost(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the valid steps of the L1 distance (metres for x, y plus radians for theta).

    Averaged per step (as the public l5kit implementation does), so the cost is a few units
    whatever the horizon and the lambda (1 - p_i) term and the likelihood weigh on it;
    summed over 45 steps they were two orders of magnitude below it.
    pred:   (..., K, T, D) K hypotheses (D = 3: x, y, theta).
    target: (..., T, D).
    mask:   (..., T) bool.
    Returns (..., K); 0 where no step is valid.
    """
    err = (pred - target[..., None, :, :]).abs().sum(-1)  # (..., K, T)
    m = mask[..., None, :].to(err.dtype)
    return (err * m).sum(-1) / m.sum(-1).clamp(min=1.0)


@torch.no_grad()
def match(il_cost: torch.Tensor, probs: torch.Tensor, lam: float) -> torch.Tensor:
    """Winner index per sample.

    il_cost: (..., K) L_IL^i (imitation plus beta * regulariser) per hypothesis.
    probs:   (..., K) predicted probabilities.
    lam:     the weight of (1 - p_i).
    Returns (...,) int64 in [0, K); ties go to the lowest index.
    """
    return torch.argmin(il_cost + lam * (1.0 - probs), dim=-1)
