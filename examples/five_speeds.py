"""An example planner plug-in: five speeds along the route (the README's guide).

spn-viz serve --planner examples/five_speeds.py:make
spn-viz eval --scenes synth:0..8 --planner examples/five_speeds.py:make --planner pretrained
"""

import numpy as np

from core.geometry import arc_length
from core.idm import route_path
from core.planning import PLAN_STEPS, PlannerBase, constant_velocity_agents, prediction_from_plans


class FiveSpeeds(PlannerBase):
    """Keep to the route at 100, 75, 50, 25 and 0 % of the SDV's speed (at least 3 m/s)."""

    name = "five speeds"
    num_plans = 5

    def predict_frame(self, scene, frame, sdv, speeds):
        path = route_path(scene, sdv)  # (S, 2) world m: the route ahead of the SDV
        s = arc_length(path)
        v = max(sdv[3], 3.0) * np.array([1.0, 0.75, 0.5, 0.25, 0.0])  # (5,) m/s
        t = np.arange(1, PLAN_STEPS + 1) * scene.dt  # (45,) s
        ahead = v[:, None] * t[None]  # (5, 45) m along the route
        plans = np.stack([np.interp(ahead, s, path[:, 0]), np.interp(ahead, s, path[:, 1])], -1)
        probs = np.array([0.4, 0.25, 0.15, 0.1, 0.1])  # a fixed prior: the fastest first
        agents = constant_velocity_agents(scene, frame, sdv[:2])  # for MinCostCC's check
        return prediction_from_plans(frame, sdv, plans, probs, scene.dt, agents)


def make():
    """The factory `--planner examples/five_speeds.py:make` calls."""
    return FiveSpeeds()
