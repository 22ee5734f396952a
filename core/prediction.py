"""`FramePrediction`: what the planner predicts at one frame, in the world frame."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Decision:
    """A policy's decision at one frame, beside the prediction it was made from.

    costs:                (N,) float64, the policy's cost per plan (lowest wins).
    selected:             the chosen plan.
    first_collision_step: (N,) int64, step index 0..T-1 of each plan's first predicted
                          collision, T (the horizon) where none.
    colliding_agent:      (N,) int64, the agent id of that collision, or -1.
    policy:               the policy's name, e.g. `mincostcc:0.05:0.1` (alpha, check margin).
    """

    costs: np.ndarray
    selected: int
    first_collision_step: np.ndarray
    colliding_agent: np.ndarray
    policy: str


@dataclass(frozen=True, eq=False)
class FramePrediction:
    """The network's plans and agent predictions at one frame, world frame.

    frame:        the scene frame predicted from.
    plans_xy:     (N, 45, 2) float64, metres, SDV centre along each plan (steps 1..45).
    plans_yaw:    (N, 45) float64, radians.
    plans_speed:  (N, 45) float64, m/s.
    plans_accel:  (N, 45) float64, m/s^2.
    plans_controls: (N, 45, 2) float64, jerk (m/s^3) and curvature (1/m) per step, the
                  network's output that the unicycle model rolled out.
    plan_probs:   (N,) float64, softmax over the plans.
    agent_ids:    (A',) int64, ids from scene.agents.ids of the agents predicted.
    agent_xy:     (A', M, 30, 2) float64, metres.
    agent_yaw:    (A', M, 30) float64, radians.
    agent_probs:  (A', M) float64, softmax per agent.
    decision:     what a policy made of it (`Decision`, see core.policy), or None before one
                  is applied; `costs`, `selected`, `first_collision_step`, `colliding_agent`
                  and `policy` read through to it.
    """

    frame: int
    plans_xy: np.ndarray
    plans_yaw: np.ndarray
    plans_speed: np.ndarray
    plans_accel: np.ndarray
    plans_controls: np.ndarray
    plan_probs: np.ndarray
    agent_ids: np.ndarray
    agent_xy: np.ndarray
    agent_yaw: np.ndarray
    agent_probs: np.ndarray
    decision: Decision | None = None

    def replace(self, **changes) -> FramePrediction:
        return dataclasses.replace(self, **changes)

    @property
    def costs(self) -> np.ndarray | None:
        return None if self.decision is None else self.decision.costs

    @property
    def selected(self) -> int:
        return -1 if self.decision is None else self.decision.selected

    @property
    def first_collision_step(self) -> np.ndarray | None:
        return None if self.decision is None else self.decision.first_collision_step

    @property
    def colliding_agent(self) -> np.ndarray | None:
        return None if self.decision is None else self.decision.colliding_agent

    @property
    def policy(self) -> str:
        return "" if self.decision is None else self.decision.policy

    @property
    def num_plans(self) -> int:
        return int(self.plans_xy.shape[0])
