"""The planner seam: what any multi-plan planner gives the simulator, the evaluation, the
recordings and the debugger, and what it is given.

A planner is anything that, at a frame of a scene, predicts N candidate plans for the SDV
with a probability each and, where it has them, M trajectories with probabilities for the
other agents (`FramePrediction`). A selection policy (`core.policy`: MinCost, MinCostCC,
a fixed expert) then chooses one plan. SafePathNet (`core.planner.Planner`) is one
implementation, the rule-based IDM baseline (`core.idm.IdmPlanner`) another; a user's own
planner is a third, brought by `--planner module:factory` (`core.plugins`).

What a planner is given at each frame:
- the scene as it has been observed so far (`Scene`; the agents' poses up to `frame` are
  what the simulation showed, later ones are the log's and must not be read: a planner
  that looks ahead in the log cheats),
- the frame index,
- the SDV's state `sdv` (5,): world x, y (m), yaw (rad), speed (m/s), acceleration (m/s^2)
  (closed loop: the simulated one; open loop: the log's),
- the SDV's past speeds `speeds` (Ks,) m/s, 1..Ks steps ago, newest first.

What it returns per frame: a `FramePrediction` (see `core.prediction`) with
- plans_xy (N, T, 2) m, plans_yaw (N, T) rad, plans_speed (N, T) m/s, plans_accel (N, T)
  m/s^2 at steps 1..T of 0.1 s (T = 45, 4.5 s), plans_controls (N, T, 2) jerk, curvature
  (zeros where a planner has none), plan_probs (N,) summing to 1;
- agent_ids (A',), agent_xy (A', M, 30, 2), agent_yaw (A', M, 30), agent_probs (A', M):
  the agents it predicted (A' = 0 where it predicts none: MinCostCC then checks the map's
  static obstacles only; `constant_velocity_agents` is the simplest prediction to give).
`prediction_from_plans` fills every field from plan positions alone.

To write one: subclass `PlannerBase` and implement `predict_frame` (or `predict`, to batch
frames). Everything else (policies, `plan_frames`, `with_policy`) comes with it.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from core.features import AGENT_HORIZON, SDV_HORIZON
from core.policy import Policy, apply_policy, parse_policy
from core.prediction import FramePrediction
from core.scene import Scene

PLAN_STEPS = SDV_HORIZON  # plan horizon, steps of 0.1 s (SPEC: 4.5 s)
AGENT_STEPS = AGENT_HORIZON  # agent prediction horizon, steps of 0.1 s (SPEC: 3 s)
SDV_HISTORY = 10  # past SDV speeds a planner is given by default (1 s)

# what a planner can give beyond plans, for the panels that need it
AGENT_PREDICTIONS = "agent predictions"  # agent trajectories with probabilities
ATTENTION = "attention"  # cross-attention to read (SafePathNet)
NETWORK_INPUT = "network input"  # a vectorised, capped input to show (SafePathNet)


@runtime_checkable
class MultiPlanPlanner(Protocol):
    """What every front end and `core.sim` rely on (see the module for the contract).

    name:        a short label for tables and legends, e.g. "SafePathNet v4", "IDM".
    num_plans:   N, the plans predicted per frame (fixed per planner).
    sdv_history: Ks, the past SDV speeds it is given.
    policy:      the selection policy its decisions use.
    capabilities: which of AGENT_PREDICTIONS, ATTENTION, NETWORK_INPUT it gives.
    """

    name: str
    num_plans: int
    sdv_history: int
    policy: Policy
    capabilities: frozenset[str]

    def predict(
        self,
        scene: Scene,
        frames: Sequence[int],
        sdv_states: Sequence[np.ndarray] | None = None,
        sdv_speeds: Sequence[np.ndarray] | None = None,
    ) -> list[FramePrediction]:
        """Raw predictions (no decision) for each frame; sdv_states / sdv_speeds per frame
        replace the log's (closed loop)."""
        ...

    def predict_frames(self, scene: Scene, frames: Sequence[int], batch: int = 64, **kw): ...

    def plan(self, scene: Scene, frame: int, **kw) -> FramePrediction: ...

    def plan_frames(self, scene: Scene, frames: Sequence[int], batch: int = 64, **kw): ...

    def decide(self, scene: Scene, pred: FramePrediction) -> FramePrediction: ...

    def with_policy(self, policy: str | Policy) -> MultiPlanPlanner: ...

    def shares_forward(self, other: MultiPlanPlanner) -> bool:
        """Whether `other`'s raw predictions are this planner's (the same network under
        another policy): the simulator then predicts once for both."""
        ...


def sdv_inputs(
    scene: Scene,
    frames: Sequence[int],
    sdv_states: Sequence[np.ndarray] | None,
    sdv_speeds: Sequence[np.ndarray] | None,
    history: int,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame the SDV's (5,) state and (history,) past speeds: the given ones, else the
    log's (as `core.features.featurize` takes them)."""
    from core.features import sdv_state_at

    out = []
    speed = scene.sdv.speed[0].astype(np.float64)
    for k, f in enumerate(frames):
        sdv = sdv_state_at(scene, f) if sdv_states is None else np.asarray(sdv_states[k], float)
        if sdv_speeds is None:
            sp = speed[np.clip(f - np.arange(1, history + 1), 0, None)]
        else:
            sp = np.asarray(sdv_speeds[k], float)
        out.append((sdv, sp))
    return out


class PlannerBase:
    """The policy half of a planner, for any prediction half: a subclass implements
    `predict_frame` (one frame) or `predict` (a batch) and sets `name`, `num_plans`."""

    name: str = "planner"
    num_plans: int = 1
    sdv_history: int = SDV_HISTORY
    capabilities: frozenset[str] = frozenset()

    def __init__(self, policy: str | Policy = "mincostcc"):
        self.policy: Policy = parse_policy(policy, self.num_plans)

    def predict_frame(
        self, scene: Scene, frame: int, sdv: np.ndarray, speeds: np.ndarray
    ) -> FramePrediction:
        """The raw prediction at one frame (see the module for the input)."""
        raise NotImplementedError(
            f"{type(self).__name__} implements neither predict nor predict_frame"
        )

    def predict(
        self,
        scene: Scene,
        frames: Sequence[int],
        sdv_states: Sequence[np.ndarray] | None = None,
        sdv_speeds: Sequence[np.ndarray] | None = None,
    ) -> list[FramePrediction]:
        inputs = sdv_inputs(scene, frames, sdv_states, sdv_speeds, self.sdv_history)
        out = []
        for f, (sdv, sp) in zip(frames, inputs):
            pred = self.predict_frame(scene, int(f), sdv, sp)
            check_prediction(pred, self.num_plans, f"{self.name} at frame {f}")
            out.append(pred)
        return out

    def predict_frames(
        self, scene: Scene, frames: Sequence[int], batch: int = 64, **kw
    ) -> list[FramePrediction]:
        """`predict` over many frames, `batch` at a time (no decision)."""
        out: list[FramePrediction] = []
        frames = list(frames)
        for i in range(0, len(frames), batch):
            sub = {k: v[i : i + batch] for k, v in kw.items() if v is not None}
            out += self.predict(scene, frames[i : i + batch], **sub)
        return out

    def plan(self, scene: Scene, frame: int, **kw) -> FramePrediction:
        return self.plan_frames(scene, [frame], **kw)[0]

    def plan_frames(
        self, scene: Scene, frames: Sequence[int], batch: int = 64, **kw
    ) -> list[FramePrediction]:
        """Predictions with this planner's decisions, `batch` frames at a time."""
        return [self.decide(scene, p) for p in self.predict_frames(scene, frames, batch, **kw)]

    def decide(self, scene: Scene, pred: FramePrediction) -> FramePrediction:
        """Apply the planner's policy (see core.policy)."""
        return apply_policy(self.policy, scene, pred)

    def with_policy(self, policy: str | Policy) -> PlannerBase:
        """The same planner (shared state, no reload) under another policy."""
        other = copy.copy(self)
        other.policy = parse_policy(policy, self.num_plans)
        other._forward = self._forward_key()
        return other

    def _forward_key(self) -> object:
        return getattr(self, "_forward", self)

    def shares_forward(self, other) -> bool:
        return isinstance(other, PlannerBase) and other._forward_key() is self._forward_key()


def check_prediction(pred: FramePrediction, num_plans: int, where: str) -> None:
    """A planner's prediction as the contract has it, or a one-line `PlannerError`."""
    from core.errors import PlannerError

    if not isinstance(pred, FramePrediction):
        raise PlannerError(f"{where}: returned {type(pred).__name__}, not a FramePrediction")
    n = pred.plans_xy.shape[0] if pred.plans_xy.ndim == 3 else -1
    if pred.plans_xy.shape[1:] != (PLAN_STEPS, 2) or n != num_plans:
        raise PlannerError(
            f"{where}: plans_xy has shape {pred.plans_xy.shape}, "
            f"expected ({num_plans}, {PLAN_STEPS}, 2)"
        )
    for name in ("plans_yaw", "plans_speed", "plans_accel"):
        if getattr(pred, name).shape != (n, PLAN_STEPS):
            raise PlannerError(f"{where}: {name} has shape {getattr(pred, name).shape}")
    p = pred.plan_probs
    if p.shape != (n,) or not np.all(np.isfinite(p)) or (p < 0).any() or abs(p.sum() - 1) > 1e-6:
        raise PlannerError(
            f"{where}: plan_probs must be {n} finite non-negative numbers summing to 1"
        )
    if not np.all(np.isfinite(pred.plans_xy)):
        raise PlannerError(f"{where}: plans_xy holds NaN or infinity")
    a = len(pred.agent_ids)
    if pred.agent_xy.shape[:1] != (a,) or pred.agent_probs.shape[:1] != (a,):
        raise PlannerError(f"{where}: agent predictions do not match agent_ids ({a})")


def no_agents() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """No agent predictions: ids (0,), xy (0, 1, 30, 2), yaw (0, 1, 30), probs (0, 1)."""
    return (np.zeros(0, np.int64), np.zeros((0, 1, AGENT_STEPS, 2)),
            np.zeros((0, 1, AGENT_STEPS)), np.zeros((0, 1)))  # fmt: skip


def constant_velocity_agents(
    scene: Scene, frame: int, centre: np.ndarray, radius: float = 60.0, turn: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The simplest agent prediction: each agent valid at `frame` within `radius` m of
    `centre` (2,) keeps its speed and (`turn`) its turn rate, the mean over the last 0.5 s
    it was observed (a vehicle in a curve stays in it), for AGENT_STEPS steps, one mode of
    probability 1. Returns ids (A',), xy (A', 1, 30, 2), yaw (A', 1, 30), probs (A', 1)."""
    ag = scene.agents
    if not ag.num_objects:
        return no_agents()
    ok = ag.valid[:, frame] & (np.linalg.norm(ag.xy[:, frame] - centre, axis=-1) < radius)
    rows = np.flatnonzero(ok)
    vel = ag.velocity[rows, frame]
    speed = np.linalg.norm(vel, axis=-1)
    heading = np.where(speed > 0.5, np.arctan2(vel[:, 1], vel[:, 0]), ag.yaw[rows, frame])
    rate = np.zeros(len(rows))
    back = min(5, frame)
    if turn and back:
        was = ag.valid[rows, frame - back]
        dyaw = np.angle(np.exp(1j * (ag.yaw[rows, frame] - ag.yaw[rows, frame - back])))
        rate = np.where(was & (speed > 1.0), dyaw / (back * scene.dt), 0.0)
    t = np.arange(1, AGENT_STEPS + 1) * scene.dt
    yaw = heading[:, None] + rate[:, None] * t[None]  # (A', T)
    step = speed[:, None, None] * scene.dt * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = ag.xy[rows, frame][:, None] + np.cumsum(step, axis=1)
    body = ag.yaw[rows, frame][:, None] + rate[:, None] * t[None]
    return (
        ag.ids[rows].astype(np.int64),
        xy[:, None].astype(np.float64),
        body[:, None].astype(np.float64),
        np.ones((len(rows), 1)),
    )


def prediction_from_plans(
    frame: int,
    sdv: np.ndarray,
    plans_xy: np.ndarray,
    plan_probs: np.ndarray,
    dt: float,
    agents: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> FramePrediction:
    """A `FramePrediction` from plan positions alone: sdv (5,) the state planned from,
    plans_xy (N, T, 2) world m at steps 1..T, plan_probs (N,); yaw, speed and acceleration
    by finite differences from the SDV's state (a standing plan keeps its heading);
    `agents` as `constant_velocity_agents` gives them, or None for no agent predictions."""
    xy = np.asarray(plans_xy, np.float64)
    n, t = xy.shape[:2]
    path = np.concatenate([np.broadcast_to(sdv[:2], (n, 1, 2)), xy], 1)
    d = np.diff(path, axis=1)  # (N, T, 2)
    step = np.linalg.norm(d, axis=-1)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    moving = step > 1e-3
    # a standing step keeps the heading before it (the SDV's at the start)
    idx = np.where(moving, np.arange(t)[None], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    yaw = np.where(idx >= 0, np.take_along_axis(yaw, np.maximum(idx, 0), 1), sdv[2])
    yaw = sdv[2] + np.angle(np.exp(1j * (yaw - sdv[2])))
    speed = step / dt
    accel = np.diff(np.concatenate([np.full((n, 1), sdv[3]), speed], 1), axis=1) / dt
    ids, axy, ayaw, ap = no_agents() if agents is None else agents
    return FramePrediction(
        frame=int(frame),
        plans_xy=xy,
        plans_yaw=yaw,
        plans_speed=speed,
        plans_accel=accel,
        plans_controls=np.zeros((n, t, 2)),
        plan_probs=np.asarray(plan_probs, np.float64),
        agent_ids=np.asarray(ids, np.int64),
        agent_xy=np.asarray(axy, np.float64),
        agent_yaw=np.asarray(ayaw, np.float64),
        agent_probs=np.asarray(ap, np.float64),
    )
