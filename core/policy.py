"""Inference-time selection policies (Sec. 3.3): small pure functions over a FramePrediction.

- MinCost:        c_i = -p_i.
- MinCostCC(a):   c_i = -p_i - a * t_i, t_i the step of plan i's first predicted collision
                  with any agent's most probable trajectory (SAT box check), the full horizon
                  (45) when none.
- FixedExpert(k): always plan k (c_i = 0 for k, 1 otherwise).
Ties go to the lowest index (np.argmin). A policy is a frozen value (`MinCost`,
`MinCostCC(alpha)`, `FixedExpert(k)`) parsed once from its name (`parse_policy`); applying
it gives the prediction its `Decision`.

Agents are predicted for 30 steps and plans for 45: over plan steps 31-45 each agent's most
probable trajectory is extended at the constant velocity of its last predicted step.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from core.collision import first_collision
from core.errors import SpnVizError
from core.prediction import Decision, FramePrediction
from core.scene import Scene

DEFAULT_ALPHA = 0.05  # cost per step of earlier collision


def extend_constant_velocity(
    xy: np.ndarray, yaw: np.ndarray, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """(A, T, 2), (A, T) -> (A, steps, 2), (A, steps): continue each track at its last velocity."""
    t = xy.shape[1]
    if steps <= t:
        return xy[:, :steps], yaw[:, :steps]
    vel = xy[:, -1] - xy[:, -2] if t >= 2 else np.zeros_like(xy[:, -1])
    k = np.arange(1, steps - t + 1)[None, :, None]
    ext = xy[:, -1:] + vel[:, None] * k
    return np.concatenate([xy, ext], 1), np.concatenate(
        [yaw, np.repeat(yaw[:, -1:], steps - t, 1)], 1
    )


def plan_boxes(scene: Scene, pred: FramePrediction) -> np.ndarray:
    """(N, T, 5) the SDV's box along each plan (x, y, yaw, length, width)."""
    n, t = pred.plans_xy.shape[:2]
    size = scene.sdv.size[0]
    return np.concatenate(
        [pred.plans_xy, pred.plans_yaw[..., None], np.broadcast_to(size, (n, t, 2))], -1
    )


def checked_agent_boxes(scene: Scene, pred: FramePrediction) -> np.ndarray:
    """(A', T, 5) each predicted agent's box along its most probable trajectory, extended at
    constant velocity to the plans' horizon T: exactly the boxes the collision check uses."""
    t = pred.plans_xy.shape[1]
    a = len(pred.agent_ids)
    if a == 0:
        return np.zeros((0, t, 5))
    best = pred.agent_probs.argmax(-1)  # (A,)
    xy = pred.agent_xy[np.arange(a), best]  # (A, 30, 2)
    yaw = pred.agent_yaw[np.arange(a), best]
    xy, yaw = extend_constant_velocity(xy, yaw, t)
    order = np.argsort(scene.agents.ids)
    sizes = scene.agents.size[
        order[np.searchsorted(scene.agents.ids, pred.agent_ids, sorter=order)]
    ]
    return np.concatenate([xy, yaw[..., None], np.broadcast_to(sizes[:, None], (a, t, 2))], -1)


def collision_steps(scene: Scene, pred: FramePrediction) -> tuple[np.ndarray, np.ndarray]:
    """(first collision step (N,), colliding agent id (N,) or -1) against most probable futures."""
    n, t = pred.plans_xy.shape[:2]
    if len(pred.agent_ids) == 0:
        return np.full(n, t, np.int64), np.full(n, -1, np.int64)
    boxes = checked_agent_boxes(scene, pred)
    step, agent = first_collision(plan_boxes(scene, pred), boxes, np.ones(boxes.shape[:2], bool))
    ids = np.where(agent >= 0, pred.agent_ids[np.clip(agent, 0, None)], -1)
    return step, ids


class PolicyError(SpnVizError):
    """A policy name that does not parse, or names an expert the model lacks."""


@dataclass(frozen=True)
class MinCost:
    """c_i = -p_i: the most probable plan."""

    def __str__(self) -> str:
        return "mincost"


@dataclass(frozen=True)
class MinCostCC:
    """c_i = -p_i - alpha * t_i, t_i the step of plan i's first predicted collision."""

    alpha: float = DEFAULT_ALPHA

    def __str__(self) -> str:
        return f"mincostcc:{self.alpha:g}"


@dataclass(frozen=True)
class FixedExpert:
    """Always plan k."""

    k: int

    def __str__(self) -> str:
        return f"fixed:{self.k}"


Policy = MinCost | MinCostCC | FixedExpert
"""A selection policy: a frozen value, parsed once from its name at the edge."""

_ALPHA = re.compile(r"[0-9]+(\.[0-9]*)?([eE][-+]?[0-9]+)?|\.[0-9]+([eE][-+]?[0-9]+)?")
_INDEX = re.compile(r"[0-9]{1,6}")


def parse_policy(name: str | Policy, num_plans: int | None = None) -> Policy:
    """`mincost`, `mincostcc`, `mincostcc:ALPHA` (a finite ALPHA >= 0), `fixed:K` -> the
    policy value; with `num_plans`, K must also name one of the model's experts."""
    if isinstance(name, (MinCost, MinCostCC, FixedExpert)):
        policy = name
    else:
        policy = _parse(str(name))
    if isinstance(policy, FixedExpert) and num_plans is not None and policy.k >= num_plans:
        raise PolicyError(
            f"policy {str(policy)!r}: the model has experts 0..{num_plans - 1}, there is no {policy.k}"
        )
    return policy


def _parse(name: str) -> Policy:
    kind, _, arg = name.partition(":")
    if kind == "mincost" and not arg:
        return MinCost()
    if kind == "mincostcc" and not arg:
        return MinCostCC()
    if kind == "mincostcc":
        alpha = float(arg) if _ALPHA.fullmatch(arg) else float("nan")
        if not (np.isfinite(alpha) and alpha >= 0):
            raise PolicyError(f"policy {name!r}: ALPHA must be a finite number >= 0, got {arg!r}")
        return MinCostCC(alpha)
    if kind == "fixed" and _INDEX.fullmatch(arg):
        return FixedExpert(int(arg))
    raise PolicyError(f"unknown policy {name!r} (known: mincost, mincostcc[:ALPHA], fixed:K)")


def apply_policy(policy: Policy | str, scene: Scene, pred: FramePrediction) -> FramePrediction:
    """The prediction with its `Decision`: costs, selected plan, collision steps, policy."""
    policy = parse_policy(policy, pred.num_plans)
    step, agent = collision_steps(scene, pred)
    p = pred.plan_probs
    if isinstance(policy, MinCost):
        costs = -p
    elif isinstance(policy, MinCostCC):
        costs = -p - policy.alpha * step
    else:
        costs = np.ones_like(p)
        costs[policy.k] = 0.0
    return pred.replace(
        decision=Decision(
            costs=costs,
            selected=int(np.argmin(costs)),
            first_collision_step=step,
            colliding_agent=agent,
            policy=str(policy),
        )
    )
