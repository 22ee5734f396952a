"""Winner-takes-all matching (the paper's Eq. 2): for each sample pick the expert
i* = argmin_i L_IL^i + lambda (1 - p_i). Returns indices only; no gradient flows here."""

from __future__ import annotations

import numpy as np
import torch


def imitation_cost(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over the valid steps of the L1 distance (metres for x, y plus radians for theta).

    Averaged per step (as the public l5kit implementation does), so the cost is a few units
    whatever the horizon and the lambda (1 - p_i) term and the likelihood weigh on it;
    summed over 45 steps they were two orders of magnitude below it.
    pred:   (..., K, T, D) K hypotheses (D = 3: x, y, theta).
    target: (..., T, D).
    mask:   (..., T) bool.
    weights: (D,) per coordinate (None: all 1).
    Returns (..., K); 0 where no step is valid.
    """
    err = (pred - target[..., None, :, :]).abs()
    err = (err if weights is None else err * weights).sum(-1)  # (..., K, T)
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


@torch.no_grad()
def match_with_floor(
    cost: torch.Tensor, eligible: torch.Tensor, min_share: float
) -> torch.Tensor | None:
    """Winner-takes-all in which every hypothesis wins at least a share of the eligible samples.

    The cheapest assignment of the eligible samples to the K hypotheses in which each wins at
    least q = floor(min_share * n) of the n eligible samples (q = 0: plain argmin), solved
    exactly as a linear assignment (as DETR's matcher, with scipy): column block k holds q
    slots that cost cost[:, k]; the n - K q free slots cost each sample its cheapest
    hypothesis. Load balancing of the experts: one that never wins takes the samples it is
    least far from, and learns them, instead of staying dead.

    cost:     (B, K) the matcher's cost (L_IL^i + beta L_reg^i + lambda (1 - p_i)).
    eligible: (B,) bool, the samples the floor counts (the others keep their argmin).
    Returns (B,) int64 winners, or None when the floor changes nothing (q = 0, already met,
    or more than the n samples: K q > n).
    """
    from scipy.optimize import linear_sum_assignment

    win = cost.argmin(-1)
    idx = torch.nonzero(eligible).flatten()
    n, k = len(idx), cost.shape[-1]
    q = int(min_share * n)
    if q == 0 or k * q > n:
        return None
    if (torch.bincount(win[idx], minlength=k) >= q).all():
        return None
    c = cost[idx].double().cpu().numpy()  # (n, K)
    best = c.min(-1, keepdims=True)
    slots = np.concatenate([np.repeat(c, q, axis=1), np.repeat(best, n - k * q, axis=1)], 1)
    rows, cols = linear_sum_assignment(slots)
    chosen = np.where(cols < k * q, cols // q, c.argmin(-1)[rows])
    out = win.clone()
    out[idx[torch.from_numpy(rows)]] = torch.from_numpy(chosen).to(win.dtype)
    return out
