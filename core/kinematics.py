"""The unicycle model, one pure function used by the network's decoder, the simulator and
the comfort metrics.

State per step: x, y (m), theta (rad), v (m/s), a (m/s^2). Controls per step: jerk j
(m/s^3) and curvature k (1/m). One step of length dt:
    a' = a + j dt;  v' = max(v + a' dt, 0);  theta' = theta + k v' dt;
    x' = x + v' cos(theta') dt;  y' = y + v' sin(theta') dt.
Works on torch tensors (differentiable) and numpy arrays.
"""

from __future__ import annotations

import numpy as np
import torch


def _xp(x):
    return torch if isinstance(x, torch.Tensor) else np


def unicycle_rollout(state0, jerk, curvature, dt: float):
    """Roll controls out from an initial state.

    state0:    (..., 5) x, y, theta, v, a at step 0.
    jerk:      (..., T) m/s^3 for steps 1..T.
    curvature: (..., T) 1/m.
    Returns (..., T, 5): the states at steps 1..T.
    """
    xp = _xp(jerk)
    x, y, th, v, a = (state0[..., i] for i in range(5))
    # a and v are cumulative sums; theta, x, y follow from them.
    a_t = a[..., None] + xp.cumsum(jerk * dt, -1)
    v_raw = v[..., None] + xp.cumsum(a_t * dt, -1)
    v_t = xp.clip(v_raw, 0.0, None) if xp is np else torch.clamp(v_raw, min=0.0)
    th_t = th[..., None] + xp.cumsum(curvature * v_t * dt, -1)
    x_t = x[..., None] + xp.cumsum(v_t * xp.cos(th_t) * dt, -1)
    y_t = y[..., None] + xp.cumsum(v_t * xp.sin(th_t) * dt, -1)
    return xp.stack([x_t, y_t, th_t, v_t, a_t], -1)


def unicycle_controls(state0, states, dt: float):
    """The inverse of `unicycle_rollout` where the speed stays positive.

    state0: (..., 5), states: (..., T, 5) -> (jerk (..., T), curvature (..., T)).
    """
    xp = _xp(states)
    cat = (
        (lambda a, b: torch.cat([a, b], -1))
        if xp is torch
        else (lambda a, b: np.concatenate([a, b], -1))
    )
    a = cat(state0[..., 3:4] * 0 + state0[..., 4:5], states[..., 4])
    th = cat(state0[..., 2:3], states[..., 2])
    jerk = (a[..., 1:] - a[..., :-1]) / dt
    v = states[..., 3]
    denom = v * dt
    safe = xp.where(xp.abs(denom) > 1e-9, denom, xp.ones_like(denom))
    curv = xp.where(xp.abs(denom) > 1e-9, (th[..., 1:] - th[..., :-1]) / safe, xp.zeros_like(denom))
    return jerk, curv
