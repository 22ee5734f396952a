"""The closed-loop simulator: a pure step, the three modes, and reactive agents."""

import numpy as np
import pytest

from core.collision import boxes_overlap
from core.planner import Planner
from core.planning import PlannerBase
from core.prediction import FramePrediction
from core.sim import Limits, sdv_step, simulate, track_plan
from tests.conftest import scene


@pytest.fixture(scope="module")
def planner():
    return Planner.from_pretrained(policy="mincostcc")


def test_sdv_step_is_pure_and_within_limits():
    s = np.array([1.0, 2.0, 0.3, 10.0, 0.0])
    lim = Limits()
    a = sdv_step(s, 50.0, 1.0, 0.1, lim)
    b = sdv_step(s, 50.0, 1.0, 0.1, lim)
    assert np.array_equal(a, b) and s[3] == 10.0  # no mutation
    assert a[4] <= lim.max_accel + 1e-9
    assert a[4] == pytest.approx(0.0 + lim.max_jerk * 0.1)
    yaw_rate = (a[2] - s[2]) / 0.1
    assert yaw_rate == pytest.approx(lim.max_curvature * a[3])
    stopped = s.copy()
    for _ in range(50):
        stopped = sdv_step(stopped, -100.0, 0.0, 0.1, lim)
        assert stopped[4] >= -lim.max_brake - 1e-9 and stopped[3] >= 0.0
    assert stopped[3] == 0.0


def test_tracker_follows_a_plan():
    lim = Limits()
    t = np.arange(1, 46) * 0.1
    # a plan along y = 2 at 8 m/s, from an SDV at the origin heading along x
    plan_xy = np.stack([8.0 * t, np.full_like(t, 2.0)], -1)
    state = np.array([0.0, 0.0, 0.0, 8.0, 0.0])
    for _ in range(30):
        j, k = track_plan(state, plan_xy, np.zeros(45), 0.1, lim)
        state = sdv_step(state, j, k, 0.1, lim)
    assert abs(state[1] - 2.0) < 0.3 and abs(state[2]) < 0.1 and abs(state[3] - 8.0) < 0.5


def test_open_loop_replays_the_log(planner):
    s = scene(2)
    run = simulate(s, planner, "open_loop", start=20, end=60)
    assert list(run.frames) == list(range(20, 61)) and len(run.predictions) == 41
    np.testing.assert_allclose(run.sdv[:, :2], s.sdv.xy[0, 20:61])
    assert [p.frame for p in run.predictions] == list(range(20, 61))


def test_closed_loop_is_deterministic_and_physical(planner):
    s = scene(3)
    a = simulate(s, planner, "closed_loop", start=10, end=80)
    b = simulate(s, planner, "closed_loop", start=10, end=80)
    assert np.array_equal(a.sdv, b.sdv) and np.array_equal(a.selected, b.selected)
    assert np.isfinite(a.sdv).all() and (a.sdv[:, 3] >= 0).all()
    assert (a.sdv[:, 4] <= 4.0 + 1e-6).all() and (a.sdv[:, 4] >= -8.0 - 1e-6).all()
    step = np.linalg.norm(np.diff(a.sdv[:, :2], axis=0), axis=-1)
    assert (step <= a.sdv[1:, 3] * 0.1 + 1e-6).all()  # moved by its speed
    for p in a.predictions:
        assert p.policy == "mincostcc:0.05:0.1" and 0 <= p.selected < 10
        assert p.first_collision_step.shape == (10,)


def test_fixed_expert_always_selects_it():
    p = Planner.from_pretrained(policy="fixed:7")
    run = simulate(scene(4), p, "closed_loop", start=10, end=40)
    assert (run.selected == 7).all()


class _StandStill(PlannerBase):
    """A planner whose every plan brakes to a stop where the SDV is."""

    name, num_plans = "stand still", 2

    def __init__(self):
        super().__init__("mincost")

    def predict_frame(self, scene, frame, sdv, speeds):
        x, y, yaw, v, _ = sdv
        n, t = 2, 45
        return FramePrediction(
            frame=frame,
            plans_xy=np.broadcast_to([x, y], (n, t, 2)).copy(),
            plans_yaw=np.full((n, t), yaw),
            plans_speed=np.zeros((n, t)),
            plans_accel=np.full((n, t), -8.0),
            plans_controls=np.zeros((n, t, 2)),
            plan_probs=np.array([0.5, 0.5]),
            agent_ids=np.zeros(0, np.int64),
            agent_xy=np.zeros((0, 5, 30, 2)),
            agent_yaw=np.zeros((0, 5, 30)),
            agent_probs=np.zeros((0, 5)),
        )


def _rear_gap(run, agent):
    """Whether the agent's box ever overlaps the SDV's box."""
    sdv = np.concatenate(
        [run.sdv[:, :3], np.broadcast_to(run.scene.sdv.size[0], (len(run.frames), 2))], -1
    )
    ag = np.concatenate(
        [
            run.agents_xy[agent],
            run.agents_yaw[agent, :, None],
            np.broadcast_to(run.scene.agents.size[agent], (len(run.frames), 2)),
        ],
        -1,
    )
    return (boxes_overlap(sdv, ag) & run.agents_valid[agent]).any()


def test_reactive_agents_stop_behind_a_stopped_sdv():
    s = scene(6, "stop_and_go")  # the SDV sits in a queue: someone follows it
    first = simulate(s, _StandStill(), "closed_loop", start=10, end=120)
    hit = [a for a in range(s.agents.num_objects) if _rear_gap(first, a)]
    assert hit, "log replay should run into a stopped SDV"
    react = simulate(s, _StandStill(), "closed_loop_reactive", start=10, end=120)
    assert not [a for a in range(s.agents.num_objects) if _rear_gap(react, a)]
    # agents not in the way keep to their logs
    moved = np.abs(react.agents_xy - first.agents_xy).max(axis=(1, 2))
    assert (moved < 1e-6).sum() >= s.agents.num_objects // 3


def test_bad_mode_and_range(planner):
    with pytest.raises(ValueError, match="unknown mode"):
        simulate(scene(1), planner, "teleport")
    with pytest.raises(ValueError, match="start < end"):
        simulate(scene(1), planner, "closed_loop", start=50, end=40)


class _Watching(_StandStill):
    """_StandStill that keeps the agent speeds the planner was shown at each frame."""

    def __init__(self):
        super().__init__()
        self.seen = {}

    def predict_frame(self, scene, frame, sdv, speeds):
        self.seen[frame] = np.linalg.norm(scene.agents.velocity[:, frame], axis=-1)
        return super().predict_frame(scene, frame, sdv, speeds)


def test_reactive_agents_are_shown_to_the_planner_at_their_simulated_speed():
    s = scene(6, "stop_and_go")
    w = _Watching()
    react = simulate(s, w, "closed_loop_reactive", start=10, end=120)
    sim_speed = np.linalg.norm(np.gradient(react.agents_xy, s.dt, axis=1), axis=-1)  # (A, F)
    logged = np.linalg.norm(s.agents.velocity[:, react.frames], axis=-1)
    slowed = react.agents_valid & (logged - sim_speed > 2.0)  # held back by the SDV
    assert slowed.any()
    shown = np.stack([w.seen[int(f)] for f in react.frames], 1)
    # what the planner saw is the simulated speed, not the log's
    assert np.abs(shown - sim_speed)[slowed].mean() < 0.5
    assert np.abs(shown - logged)[slowed].mean() > 2.0
    # and the run's scene carries the simulated velocities too
    v = np.linalg.norm(react.sim_scene().agents.velocity, axis=-1)
    assert np.abs(v - sim_speed)[slowed].max() < 1e-6
