"""The unicycle model, one pure function used by the network's decoder, the simulator and
the comfort metrics.

State per step: x, y (m), theta (rad), v (m/s), a (m/s^2). Controls per step: jerk j
(m/s^3) and curvature k (1/m). One step of length dt:
    a_cmd = a + j dt;  v' = clip(v + a_cmd dt, 0, v_max);  a' = (v' - v) / dt;
    theta' = theta + k v' dt;  x' = x + v' cos(theta') dt;  y' = y + v' sin(theta') dt.
The acceleration is the one the speed actually had: at standstill a braking command leaves
a' = 0 (not a negative acceleration the vehicle no longer has), and at v_max a' = 0 too.
Works on torch tensors (differentiable) and numpy arrays.
"""

from __future__ import annotations

import numpy as np
import torch

MAX_SPEED = 40.0  # m/s (144 km/h): no plan or simulated SDV goes faster


def _xp(x):
    return torch if isinstance(x, torch.Tensor) else np


def unicycle_rollout(state0, jerk, curvature, dt: float, max_speed: float = MAX_SPEED):
    """Roll controls out from an initial state.

    state0:    (..., 5) x, y, theta, v, a at step 0.
    jerk:      (..., T) m/s^3 for steps 1..T.
    curvature: (..., T) 1/m.
    max_speed: m/s, the speed bound.
    Returns (..., T, 5): the states at steps 1..T.
    """
    xp = _xp(jerk)
    x, y, th, v, a = (state0[..., i] for i in range(5))
    cat = torch.cat if xp is torch else np.concatenate
    # while no step reaches a speed bound, the closed form (cumulative sums) is the rollout:
    # up to the first step where any plan would leave [0, max_speed]; from there the speed
    # and acceleration are stepped (the bound is a data-dependent branch). Heading and
    # position follow from the speeds by cumulative sums either way.
    a_t = a[..., None] + xp.cumsum(jerk * dt, -1)
    v_t = v[..., None] + xp.cumsum(a_t * dt, -1)
    bad = (v_t < 0.0) | (v_t > max_speed)
    if bool(bad.any()):
        t0 = int(bad.reshape(-1, bad.shape[-1]).any(0).nonzero()[0][0])
        if xp is torch:

            def clip(u):
                return torch.clamp(u, 0.0, max_speed)
        else:

            def clip(u):
                return np.clip(u, 0.0, max_speed)

        v_prev = v_t[..., t0 - 1] if t0 else v
        a_prev = a_t[..., t0 - 1] if t0 else a
        vs, acc = [], []
        jdt = jerk * dt
        for t in range(t0, jerk.shape[-1]):
            v_next = clip(v_prev + (a_prev + jdt[..., t]) * dt)
            a_prev = (v_next - v_prev) / dt  # the acceleration the speed had (0 held at standstill)
            v_prev = v_next
            vs.append(v_next)
            acc.append(a_prev)
        v_t = cat([v_t[..., :t0], xp.stack(vs, -1)], -1)
        a_t = cat([a_t[..., :t0], xp.stack(acc, -1)], -1)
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


def track_velocity(
    xy: np.ndarray, valid: np.ndarray, dt: float, fallback: np.ndarray | None = None
) -> np.ndarray:
    """Velocities (..., F, 2) m/s of tracks `xy` (..., F, 2) m observed where `valid`
    (..., F), by finite differences over each track's own observed frames only: central
    where both neighbours are observed, one-sided at a track's first and last observed
    frame (an agent appearing or vanishing), `fallback` (..., F, 2) (0 if None) where
    neither is (a one-frame track); 0 where not observed. Positions of unobserved frames
    (stored as 0, 0) never enter a difference."""
    xy = np.asarray(xy, np.float64)
    valid = np.asarray(valid, bool)
    step = np.zeros_like(xy)  # step[..., i] = (xy[i] - xy[i-1]) / dt where both are observed
    both = np.zeros_like(valid)
    if xy.shape[-2] > 1:
        both[..., 1:] = valid[..., 1:] & valid[..., :-1]
        step[..., 1:, :] = (xy[..., 1:, :] - xy[..., :-1, :]) / dt
    back, ahead = both, np.zeros_like(both)
    ahead[..., :-1] = both[..., 1:]
    nxt = np.zeros_like(step)
    nxt[..., :-1, :] = step[..., 1:, :]
    rest = np.zeros_like(xy) if fallback is None else np.asarray(fallback, np.float64)
    vel = np.where(
        (back & ahead)[..., None],
        (step + nxt) / 2,
        np.where(back[..., None], step, np.where(ahead[..., None], nxt, rest)),
    )
    return np.where(valid[..., None], vel, 0.0)
