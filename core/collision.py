"""Oriented-box overlap by the Separating Axis Theorem, with a bounding-circle broad phase.

Boxes are arrays `(..., 5)` = (x, y, yaw, length, width): centre in metres, yaw in radians,
full length and width in metres. Touching boxes count as overlapping (as shapely's
`intersects`). Works on numpy arrays and on torch tensors alike.
"""

from __future__ import annotations

import numpy as np

try:  # torch is a hard dependency of the package, but keep this module importable alone
    import torch
except ImportError:  # pragma: no cover
    torch = None


def _is_torch(x) -> bool:
    return torch is not None and isinstance(x, torch.Tensor)


def _sat_separated_any(a, b, xp):
    """(K,) bool: True where boxes a (K, 5) and b (K, 5) are separated along some axis."""
    ca, sa = xp.cos(a[:, 2]), xp.sin(a[:, 2])
    cb, sb = xp.cos(b[:, 2]), xp.sin(b[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    hla, hwa = a[:, 3] / 2, a[:, 4] / 2
    hlb, hwb = b[:, 3] / 2, b[:, 4] / 2
    separated = None
    # The four candidate axes: both boxes' length and width directions.
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        dist = xp.abs(dx * ux + dy * uy)
        ra = hla * xp.abs(ca * ux + sa * uy) + hwa * xp.abs(-sa * ux + ca * uy)
        rb = hlb * xp.abs(cb * ux + sb * uy) + hwb * xp.abs(-sb * ux + cb * uy)
        sep = dist > ra + rb
        separated = sep if separated is None else (separated | sep)
    return separated


def boxes_overlap(a, b):
    """Whether oriented boxes overlap, broadcasting over leading dimensions.

    a: (..., 5), b: (..., 5) numpy arrays or torch tensors (x, y, yaw, length, width).
    Returns a bool array (or tensor) of the broadcast leading shape.
    """
    if _is_torch(a) or _is_torch(b):
        a, b = torch.as_tensor(a), torch.as_tensor(b)
        a, b = torch.broadcast_tensors(a, b)
        shape = a.shape[:-1]
        a, b = a.reshape(-1, 5), b.reshape(-1, 5)
        out = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
        nonzero = lambda m: torch.nonzero(m, as_tuple=True)[0]  # noqa: E731
        xp = torch
    else:
        a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, np.float64))
        shape = a.shape[:-1]
        a, b = a.reshape(-1, 5), b.reshape(-1, 5)
        out = np.zeros(a.shape[0], dtype=bool)
        nonzero = np.flatnonzero
        xp = np
    # Broad phase: boxes whose circumscribed circles are apart cannot overlap.
    ra = 0.5 * xp.sqrt(a[:, 3] ** 2 + a[:, 4] ** 2)
    rb = 0.5 * xp.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2)
    d2 = (a[:, 0] - b[:, 0]) ** 2 + (a[:, 1] - b[:, 1]) ** 2
    near = nonzero(d2 <= (ra + rb) ** 2)
    if near.shape[0]:
        out[near] = ~_sat_separated_any(a[near], b[near], xp)
    return out.reshape(shape)


def first_collision(plans, agents, agent_valid):
    """First step at which each plan's box overlaps a valid agent box.

    plans:       (N, T, 5) SDV boxes along each of N plans.
    agents:      (A, T, 5) agent boxes at the same T steps.
    agent_valid: (A, T) bool, boxes to consider.
    Returns (step (N,) int64, agent (N,) int64): the first colliding step and the index
    (into A) of an agent colliding then (the lowest index); T and -1 where a plan never collides.
    """
    is_t = _is_torch(plans)
    if is_t:
        agents, agent_valid = torch.as_tensor(agents), torch.as_tensor(agent_valid)
    else:
        plans, agents = np.asarray(plans, np.float64), np.asarray(agents, np.float64)
        agent_valid = np.asarray(agent_valid, bool)
    n, t = plans.shape[0], plans.shape[1]
    a = agents.shape[0]
    if a == 0:
        if is_t:
            return (
                torch.full((n,), t, dtype=torch.int64),
                torch.full((n,), -1, dtype=torch.int64),
            )
        return np.full(n, t, np.int64), np.full(n, -1, np.int64)
    hit = boxes_overlap(plans[:, None], agents[None]) & agent_valid[None]  # (N, A, T)
    if is_t:
        any_t = hit.any(dim=1)  # (N, T)
        has = any_t.any(dim=1)
        step = torch.where(has, any_t.to(torch.int8).argmax(dim=1), torch.tensor(t))
        at_step = hit[torch.arange(n), :, step.clamp(max=t - 1)]  # (N, A)
        agent = torch.where(has, at_step.to(torch.int8).argmax(dim=1), torch.tensor(-1))
        return step.to(torch.int64), agent.to(torch.int64)
    any_t = hit.any(axis=1)
    has = any_t.any(axis=1)
    step = np.where(has, any_t.argmax(axis=1), t).astype(np.int64)
    at_step = hit[np.arange(n), :, np.minimum(step, t - 1)]
    agent = np.where(has, at_step.argmax(axis=1), -1).astype(np.int64)
    return step, agent


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of boxes (..., 5), counter-clockwise from front-left."""
    boxes = np.asarray(boxes, np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hl, hw = boxes[..., 3] / 2, boxes[..., 4] / 2
    local = np.stack(
        [
            np.stack([hl, hw], -1),
            np.stack([-hl, hw], -1),
            np.stack([-hl, -hw], -1),
            np.stack([hl, -hw], -1),
        ],
        axis=-2,
    )  # (..., 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=-2)  # (..., 2, 2)
    return boxes[..., None, :2] + np.einsum("...ij,...kj->...ki", rot, local)
