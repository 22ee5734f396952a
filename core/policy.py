"""Inference-time selection policies (Sec. 3.3): small pure functions over a FramePrediction.

- MinCost:        c_i = -p_i.
- MinCostCC(a):   c_i = -p_i - a * t_i, t_i the step of plan i's first predicted collision
                  with any agent's most probable trajectory (SAT box check), the full horizon
                  (45) when none. This project's extension (the default, `mincostcc`) also
                  checks the map's static obstacles (cones, barriers: boxes that never move,
                  which the paper's check leaves out); `mincostcc-agents` is the paper's
                  agents-only check.
- MinCostCC(a, margin=m): the check with the SDV's box grown by m metres on every side
                  (this project's extension, 0.1 m by default: the contact metric counts
                  5 cm as contact and the tracker strays a few cm from the plan, so a plan
                  that clears an agent by 1 cm is no safe plan; `mincostcc:A:M`;
                  `mincostcc-agents:A:0` is the paper's exact, agents-only check).
- MinCostCC(a, lights=True): also a wall at each stop line whose light is red at the frame
                  predicted from, ahead of the SDV along its way (`red_walls`: a box across
                  the lane from the line on, held over the horizon), so that running the
                  red counts as a collision at the step the plan reaches the line, where
                  some plan stops short of every wall (where all ten run it, the walls
                  are left out: no choice keeps the SDV short of the line)
                  (`mincostcc-lights[:ALPHA[:MARGIN]]`; this project's extension: the
                  paper's selector weighs collisions only, and a plan that runs a red light
                  cost it nothing).
- FixedExpert(k): always plan k (c_i = 0 for k, 1 otherwise).
Ties go to the lowest index (np.argmin). A policy is a frozen value (`MinCost`,
`MinCostCC(alpha)`, `FixedExpert(k)`) parsed once from its name (`parse_policy`); applying
it gives the prediction its `Decision`.

Agents are predicted for 30 steps and plans for 45: over plan steps 31-45 each agent's most
probable trajectory is extended at the constant velocity of its last predicted step.
A collision's "agent" is the agent's id, or `obstacle_id(o)` (-2, -3, ...) for the map's
static obstacle o, or `stop_line_id(j)` (WALL_ID0, WALL_ID0 - 1, ...) for the red light's
wall at stop line j of `core.rules.stop_lines`, or -1 for none.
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
# m the SDV's box grows on every side in the check: the contact metric's 5 cm
# (`core.metrics.CONTACT_AGENT_M`) and about as much again for the tracker, which strays a
# mean of at most 5 cm from the plan over 0.5 s (measured on v2, 18 cm at worst)
DEFAULT_MARGIN = 0.1
MAX_MARGIN = 2.0  # m
# a red light's wall (`red_walls`): from the stop line on across its lane, this deep so that
# no plan steps over it between two steps (a step at 40 m/s is 4 m), this wide so that the
# SDV's box (2 m wide) touches it wherever its front would cross the line by the red-light
# metric's reach (`core.rules.STOP_LINE_LATERAL_M`, 2.5 m from the lane's centre)
RED_WALL_DEPTH_M = 4.0
RED_WALL_HALF_WIDTH_M = 1.5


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


def decision_check(pred: FramePrediction) -> MinCostCC:
    """The collision check of `pred`'s decision: its MinCostCC's (obstacles, lights and
    margin), or for a decision that is no MinCostCC's (or none) the shipped check's."""
    policy = None if pred.decision is None else parse_policy(pred.decision.policy)
    return policy if isinstance(policy, MinCostCC) else MinCostCC()


def check_margin(pred: FramePrediction) -> float:
    """The margin (m) the collision check of `pred`'s decision grew the SDV's box by."""
    return decision_check(pred).margin


def plan_boxes(scene: Scene, pred: FramePrediction, margin: float | None = None) -> np.ndarray:
    """(N, T, 5) the SDV's box along each plan (x, y, yaw, length, width), grown by `margin`
    m on every side (None: the margin `pred`'s decision was checked with)."""
    n, t = pred.plans_xy.shape[:2]
    margin = check_margin(pred) if margin is None else margin
    size = scene.sdv.size[0] + 2.0 * margin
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


def obstacle_id(o: int | np.ndarray):
    """The collision id of the map's static obstacle o (ids -2, -3, ...; -1 is "none")."""
    return -2 - o


WALL_ID0 = -1_000_000_000
"""The collision id of the red light's wall at stop line 0; line j's is WALL_ID0 - j (below
every static obstacle's)."""


def stop_line_id(j: int | np.ndarray):
    """The collision id of the red light's wall at stop line j (`core.rules.stop_lines`)."""
    return WALL_ID0 - j


def obstacle_index(collision_id: int) -> int | None:
    """The static obstacle a collision id names, None for an agent, a red light or none."""
    return -2 - int(collision_id) if WALL_ID0 < collision_id <= -2 else None


def stop_line_index(collision_id: int) -> int | None:
    """The stop line whose red light's wall a collision id names, None for anything else."""
    return WALL_ID0 - int(collision_id) if collision_id <= WALL_ID0 else None


def collision_name(collision_id: int) -> str:
    """`agent 12`, `static obstacle 3`, `the red light at stop line 1` or `nothing`, for a
    collision id."""
    o = obstacle_index(collision_id)
    if o is not None:
        return f"static obstacle {o}"
    j = stop_line_index(collision_id)
    if j is not None:
        return f"the red light at stop line {j}"
    return "nothing" if collision_id == -1 else f"agent {collision_id}"


def red_walls(scene: Scene, pred: FramePrediction) -> tuple[np.ndarray, np.ndarray]:
    """(W, 5) a wall box (x, y, yaw, length, width) at each stop line whose light is red at
    the frame `pred` is predicted from and that lies ahead of the SDV along its way (the
    line's lane within `core.rules.ALONG_RAD` of the SDV's heading, its front behind the
    line, where the plans start), and (W,) each wall's line index in
    `core.rules.stop_lines`. A wall runs RED_WALL_DEPTH_M on from the line, 2 x
    RED_WALL_HALF_WIDTH_M across it."""
    from core.rules import ALONG_RAD, stop_lines
    from core.scene import LightState

    lines = stop_lines(scene)
    if not len(lines):
        return np.zeros((0, 5)), np.zeros(0, np.int64)
    f = min(pred.frame, scene.num_frames - 1)
    yaw = float(pred.plans_yaw[0, 0])
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    front = pred.plans_xy[0, 0] + scene.sdv.size[0, 0] / 2 * heading
    lon = ((front - lines.points) * lines.directions).sum(-1)
    keep = np.flatnonzero(
        (scene.lights.state[lines.rows, f] == LightState.RED)
        & (lon < 0)
        & (lines.directions @ heading > np.cos(ALONG_RAD))
    )
    d = lines.directions[keep]
    centre = lines.points[keep] + RED_WALL_DEPTH_M / 2 * d
    boxes = np.concatenate(
        [
            centre,
            np.arctan2(d[:, 1], d[:, 0])[:, None],
            np.broadcast_to([RED_WALL_DEPTH_M, 2 * RED_WALL_HALF_WIDTH_M], (len(keep), 2)),
        ],
        -1,
    )
    return boxes.reshape(-1, 5), keep.astype(np.int64)


def checked_boxes(
    scene: Scene,
    pred: FramePrediction,
    obstacles: bool | None = None,
    lights: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(K, T, 5) every box the collision check tests the plans against, and (K,) their ids:
    the agents' (`checked_agent_boxes`); with `obstacles`, the static obstacles' held over
    the horizon (ids `obstacle_id(o)`); with `lights`, the red lights' walls held over it
    where the check counts them (`counted_walls`, ids `stop_line_id(j)`). None, for either:
    as `pred`'s decision checked them (`decision_check`)."""
    t = pred.plans_xy.shape[1]
    boxes, ids = checked_agent_boxes(scene, pred), pred.agent_ids.astype(np.int64)
    held = []
    check = decision_check(pred)
    obs = scene.map.obstacles
    if (check.obstacles if obstacles is None else obstacles) and len(obs):
        held.append((obs, obstacle_id(np.arange(len(obs)))))
    if check.lights if lights is None else lights:
        walls, lines, _ = counted_walls(scene, pred, plan_boxes(scene, pred))
        held.append((walls, stop_line_id(lines)))
    for b, i in held:
        if len(b):
            boxes = np.concatenate([boxes, np.broadcast_to(b[:, None, :], (len(b), t, 5))], 0)
            ids = np.concatenate([ids, i.astype(np.int64)])
    return boxes, ids


def collision_steps(
    scene: Scene,
    pred: FramePrediction,
    obstacles: bool = True,
    margin: float = DEFAULT_MARGIN,
    lights: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(first collision step (N,), its collision id (N,), -1 for none) of each plan, its box
    grown by `margin`, against the agents' most probable futures and, with `obstacles`, the
    static obstacles; with `lights`, the red lights' walls too (`red_walls`), where some
    plan stops short of them all (where every plan runs the red, no choice keeps the SDV
    short of it, and the walls would hide the collisions that still tell the plans apart)."""
    sdv = plan_boxes(scene, pred, margin)
    step, agent = _first_hits(sdv, *checked_boxes(scene, pred, obstacles, lights=False))
    if lights:
        walls, lines, (wall_step, wall) = counted_walls(scene, pred, sdv)
        if len(walls):
            sooner = wall_step < step
            step, agent = np.where(sooner, wall_step, step), np.where(sooner, wall, agent)
    return step, agent


def _first_hits(
    sdv: np.ndarray, boxes: np.ndarray, ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N,) each plan's first step whose box in `sdv` (N, T, 5) overlaps one of `boxes`
    (K, T, 5), T for none, and (N,) that box's id in `ids` (K,), -1 for none."""
    n, t = sdv.shape[:2]
    if len(boxes) == 0:
        return np.full(n, t, np.int64), np.full(n, -1, np.int64)
    step, k = first_collision(sdv, boxes, np.ones(boxes.shape[:2], bool))
    return step, np.where(k >= 0, ids[np.clip(k, 0, None)], -1)


def counted_walls(
    scene: Scene, pred: FramePrediction, sdv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The red lights' walls (`red_walls`: (W, 5) boxes, (W,) line indices) that a check of
    the plans' boxes `sdv` (N, T, 5) counts, and each plan's first step against them and
    the wall's collision id (`_first_hits`): all of them where some plan stops short of
    every wall, none where every plan runs the red (no choice then keeps the SDV short of
    it, and the walls would hide the collisions that still tell the plans apart)."""
    t = sdv.shape[1]
    walls, lines = red_walls(scene, pred)
    ids = stop_line_id(lines).astype(np.int64)
    hits = _first_hits(sdv, np.broadcast_to(walls[:, None, :], (len(walls), t, 5)), ids)
    if len(walls) and not (hits[0] >= t).any():
        walls, lines = walls[:0], lines[:0]
    return walls, lines, hits


class PolicyError(SpnVizError):
    """A policy name that does not parse, or names an expert the model lacks."""


@dataclass(frozen=True)
class MinCost:
    """c_i = -p_i: the most probable plan."""

    def __str__(self) -> str:
        return "mincost"


@dataclass(frozen=True)
class MinCostCC:
    """c_i = -p_i - alpha * t_i, t_i the step of plan i's first predicted collision (with
    agents; with `obstacles`, the map's static obstacles; with `lights` too, the red
    lights' walls) of the SDV's box grown by `margin` m on every side."""

    alpha: float = DEFAULT_ALPHA
    obstacles: bool = True
    margin: float = DEFAULT_MARGIN
    lights: bool = False

    def __post_init__(self) -> None:
        if self.lights and not self.obstacles:
            raise ValueError("MinCostCC: the red lights' walls come with the static obstacles")

    def __str__(self) -> str:
        kind = "mincostcc-lights" if self.lights else "mincostcc"
        kind = kind if self.obstacles else "mincostcc-agents"
        return f"{kind}:{self.alpha:g}:{self.margin:g}"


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
    """`mincost`, `mincostcc[:ALPHA[:MARGIN]]` (a finite ALPHA >= 0, a MARGIN in metres in
    [0, 2]; agents and static obstacles), `mincostcc-agents[:ALPHA[:MARGIN]]` (agents only,
    the paper's), `mincostcc-lights[:ALPHA[:MARGIN]]` (agents, static obstacles and red
    lights' walls), `fixed:K` -> the policy value;
    with `num_plans`, K must also name one of the model's experts."""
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
    if kind in ("mincostcc", "mincostcc-agents", "mincostcc-lights"):
        obstacles, lights = kind != "mincostcc-agents", kind == "mincostcc-lights"
        if not arg:
            return MinCostCC(obstacles=obstacles, lights=lights)
        arg, _, marg = arg.partition(":")
        alpha = float(arg) if _ALPHA.fullmatch(arg) else float("nan")
        if not (np.isfinite(alpha) and alpha >= 0):
            raise PolicyError(f"policy {name!r}: ALPHA must be a finite number >= 0, got {arg!r}")
        if not marg:
            return MinCostCC(alpha, obstacles, lights=lights)
        margin = float(marg) if _ALPHA.fullmatch(marg) else float("nan")
        if not (np.isfinite(margin) and 0 <= margin <= MAX_MARGIN):
            raise PolicyError(
                f"policy {name!r}: MARGIN must be a number of metres in [0, {MAX_MARGIN:g}], got {marg!r}"
            )
        return MinCostCC(alpha, obstacles, margin, lights)
    if kind == "fixed" and _INDEX.fullmatch(arg):
        return FixedExpert(int(arg))
    raise PolicyError(
        f"unknown policy {name!r} (known: mincost, mincostcc[:ALPHA[:MARGIN]], "
        "mincostcc-agents[:ALPHA[:MARGIN]], mincostcc-lights[:ALPHA[:MARGIN]], fixed:K)"
    )


# the last prediction's collision check, by identity (strong references, so no other object
# takes its id): the policies of one lockstep (`core.sim.simulate_policies`) decide on one
# prediction, and MinCost's check is the shipped MinCostCC's, so it is made once
_LAST_CHECK: tuple = ()


def _collision_steps_once(
    scene: Scene, pred: FramePrediction, obstacles: bool, margin: float, lights: bool
):
    """`collision_steps`, reusing the last result for the same scene, prediction and check
    (read-only arrays, shared by the decisions that read them)."""
    global _LAST_CHECK
    hit, key = _LAST_CHECK, (obstacles, margin, lights)
    if hit and hit[0] is scene and hit[1] is pred and hit[2] == key:
        return hit[3]
    out = collision_steps(scene, pred, obstacles, margin, lights)
    for a in out:
        a.setflags(write=False)
    _LAST_CHECK = (scene, pred, key, out)
    return out


def apply_policy(policy: Policy | str, scene: Scene, pred: FramePrediction) -> FramePrediction:
    """The prediction with its `Decision`: costs, selected plan, collision steps, policy."""
    policy = parse_policy(policy, pred.num_plans)
    cc = isinstance(policy, MinCostCC)
    step, agent = _collision_steps_once(
        scene,
        pred,
        policy.obstacles if cc else True,
        policy.margin if cc else DEFAULT_MARGIN,
        policy.lights if cc else False,
    )
    p = pred.plan_probs
    if isinstance(policy, MinCost):
        costs = -p
    elif isinstance(policy, MinCostCC):
        costs = -p - policy.alpha * step
    else:
        costs = np.ones_like(p)
        costs[policy.k] = 0.0
    return decided(pred, costs, step, agent, str(policy))


def decided(
    pred: FramePrediction, costs: np.ndarray, step: np.ndarray, agent: np.ndarray, policy: str
) -> FramePrediction:
    """`pred` with the `Decision` of (N,) `costs` (the cheapest plan chosen, ties to the
    lowest index), each plan's first collision step and collision id, and the policy's
    name."""
    return pred.replace(
        decision=Decision(
            costs=costs,
            selected=int(np.argmin(costs)),
            first_collision_step=step,
            colliding_agent=agent,
            policy=policy,
        )
    )
