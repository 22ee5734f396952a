"""`FramePrediction`: what the planner predicts at one frame, in the world frame."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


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
    Decision fields (filled by a policy; see core.policy): costs (N,), selected, policy,
    first_collision_step (N,) (45 where none), colliding_agent (N,) (an agent id, or -1).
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
    costs: np.ndarray | None = None
    selected: int = -1
    first_collision_step: np.ndarray | None = None
    colliding_agent: np.ndarray | None = None
    policy: str = ""

    def replace(self, **changes) -> FramePrediction:
        return dataclasses.replace(self, **changes)

    @property
    def num_plans(self) -> int:
        return int(self.plans_xy.shape[0])
