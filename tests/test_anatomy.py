"""The anatomy of a contact (`core.anatomy`): the counterfactual brake against the motion
by hand, and the causes on staged runs whose decisions are set frame by frame."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.anatomy import braked_along, contact_anatomy
from core.evaluation import log_run
from core.metrics import estimated_contacts
from core.prediction import Decision, FramePrediction
from tests.conftest import scene

T = 45


def test_a_brake_on_a_straight_path_follows_the_motion_by_hand():
    f, dt, v0, d = 60, 0.1, 10.0, 4.0
    t = np.arange(f) * dt
    sdv = np.zeros((f, 5))
    sdv[:, 0], sdv[:, 3] = v0 * t, v0
    out = braked_along(sdv, 10, d, dt)
    assert np.array_equal(out[:10], sdv[:10])  # nothing before the brake moves
    tb = np.minimum(t[10:] - t[10], v0 / d)
    assert out[10:, 0] == pytest.approx(sdv[10, 0] + v0 * tb - d * tb**2 / 2)
    assert out[10:, 1] == pytest.approx(0.0) and out[10:, 2] == pytest.approx(0.0)
    assert out[-1, 3] == 0.0 and out[10, 4] == -d and out[-1, 4] == 0.0
    assert out[-1, 0] == pytest.approx(sdv[10, 0] + v0**2 / (2 * d))  # the stopping distance


def test_a_brake_keeps_to_the_path_taken_and_runs_on_straight_past_its_end():
    f, dt, r, v = 40, 0.1, 20.0, 5.0
    th = v * np.arange(f) * dt / r  # a circle of radius r at 5 m/s
    sdv = np.stack([r * np.sin(th), r * (1 - np.cos(th)), th, np.full(f, v), np.zeros(f)], -1)
    out = braked_along(sdv, 5, 2.0, dt)
    radius = np.hypot(out[5:, 0], out[5:, 1] - r)
    assert radius == pytest.approx(r, abs=0.02)  # on the arc (chords of 0.5 m)
    assert np.all(np.diff(out[5:, 2]) >= -1e-12)  # heading turns the same way, never back
    # braking at 0 is driving on at v0: past the path's end it goes straight on its heading
    on = braked_along(sdv[:10], 5, 0.0, dt)
    assert on[5:, 3] == pytest.approx(v)
    assert np.hypot(*np.diff(on[5:, :2], axis=0).T) == pytest.approx(v * dt, abs=1e-3)


def _staged(agent_x, agent_v, warn: int, none_clear: int, taken_clear_before=True):
    """A run of `scene(0)` restaged: the SDV at 10 m/s along +x from x = 0 (logged at 12 m/s
    along the same line, from x = 0 at the scene's first frame), one vehicle on
    the x axis from `agent_x` at `agent_v` m/s (every other agent gone), and two plans a
    frame: plan 0 (taken) predicted to collide from run frame `warn` on, plan 1 (braking
    to 2 m/s) collision-free before run frame `none_clear`."""
    run = log_run(scene(0))
    f, dt = len(run.frames), run.scene.dt
    log = run.scene.sdv
    t_all = np.arange(log.xy.shape[1]) * dt
    xy_log = np.stack([12.0 * t_all, np.zeros_like(t_all)], -1)[None]
    log = dataclasses.replace(
        log, xy=xy_log, yaw=np.zeros_like(log.yaw), velocity=np.gradient(xy_log, dt, axis=1)
    )
    run = dataclasses.replace(run, scene=run.scene.replace(sdv=log))
    t = np.arange(f) * dt
    sdv = np.zeros((f, 5))
    sdv[:, 0], sdv[:, 3] = 10.0 * t, 10.0
    a = run.agents_xy.shape[0]
    xy, valid = np.zeros((a, f, 2)), np.zeros((a, f), bool)
    xy[0, :, 0], valid[0] = agent_x + agent_v * t, True
    yaw = np.zeros((a, f))
    yaw[0] = 0.0 if agent_v >= 0 else np.pi
    preds = []
    for i in range(f):
        steps = np.array([20 if i >= warn else T, 25 if i >= none_clear else T])
        if i < warn and not taken_clear_before:
            steps[0] = 30
        speed = np.stack([np.full(T, 10.0), np.linspace(10.0, 2.0, T)])
        preds.append(
            FramePrediction(
                frame=int(run.frames[i]),
                plans_xy=np.zeros((2, T, 2)),
                plans_yaw=np.zeros((2, T)),
                plans_speed=speed,
                plans_accel=np.zeros((2, T)),
                plans_controls=np.zeros((2, T, 2)),
                plan_probs=np.array([0.7, 0.3]),
                agent_ids=np.zeros(0, np.int64),
                agent_xy=np.zeros((0, 5, 30, 2)),
                agent_yaw=np.zeros((0, 5, 30)),
                agent_probs=np.zeros((0, 5)),
                decision=Decision(np.zeros(2), 0, steps, np.full(2, -1), "mincostcc:0.05:0.1"),
            )
        )
    return dataclasses.replace(
        run, sdv=sdv, agents_xy=xy, agents_yaw=yaw, agents_valid=valid, predictions=tuple(preds)
    )


def _contact_index(run) -> int:
    (e,) = estimated_contacts(run).events
    return int(np.flatnonzero(run.frames == e.start)[0])


def test_the_causes_of_a_contact_with_a_vehicle_standing_ahead():
    probe = _staged(60.0, 0.0, 10**6, 10**6)
    i = _contact_index(probe)  # the SDV's front reaches the vehicle's rear
    assert probe.sdv[i, 0] == pytest.approx(60.0 - (4.9 + 4.53) / 2 - 0.05, abs=1.0)
    # warned 2 s before, every plan colliding from then: a 6 m/s^2 brake stops in 8.3 m;
    # the slowest plan within 2 s (its steps 1..20, of 0.1 s) is at 10 - 8 * 19 / 44 m/s
    a = contact_anatomy(_staged(60.0, 0.0, i - 20, i - 20))
    assert (a.foreseen, a.no_way_out) == (int(probe.frames[i - 20]),) * 2
    assert a.lead_s == pytest.approx(2.0) and a.clear_taken is True
    assert a.avoided == (True, True) and a.cause == "unbraked"
    assert a.where == "ahead" and a.kind == "vehicle" and a.speed == pytest.approx(10.0)
    assert a.slowest == pytest.approx(10.0 - 8.0 * 19 / 44) and a.slowest_p == 0.3
    # warned 1 s before: 4 m/s^2 needs 12.5 m, 6 m/s^2 8.3 m, and 10 m are left
    a = contact_anatomy(_staged(60.0, 0.0, i - 10, i - 10))
    assert a.avoided == (False, True) and a.cause == "unbraked"
    # a clear plan was there for 1.5 s after the warning, not taken
    a = contact_anatomy(_staged(60.0, 0.0, i - 20, i - 5))
    assert a.cause == "chose" and a.no_way_out == int(probe.frames[i - 5])
    # warned 0.3 s before: nothing foresaw it
    assert contact_anatomy(_staged(60.0, 0.0, i - 3, i - 3)).cause == "unforeseen"
    # never warned: the plan taken was predicted clear at the contact
    a = contact_anatomy(_staged(60.0, 0.0, 10**6, 10**6))
    assert a.foreseen is None and a.no_way_out is None and a.cause == "unforeseen"
    # the plan taken collided before the last clear frame too
    assert contact_anatomy(_staged(60.0, 0.0, i - 20, i - 20, False)).clear_taken is False


def test_an_oncoming_replayed_vehicle_corners_the_sdv():
    # head on at 10 m/s from 80 m: warned 2 s before, braking still meets it (it does not
    # yield), and the stopped SDV is struck from ahead, which counts
    probe = _staged(80.0, -10.0, 10**6, 10**6)
    i = _contact_index(probe)
    a = contact_anatomy(_staged(80.0, -10.0, i - 20, i - 20))
    assert a.avoided == (False, False) and a.cause == "cornered"
    # the log at 12 m/s from the scene's first frame, the SDV at 10 from the run's first
    assert a.behind_log == pytest.approx(12.0 * probe.frames[i] * 0.1 - probe.sdv[i, 0])
    assert a.behind_log > 0 and a.where == "ahead"


def test_no_anatomy_without_a_contact_or_without_decisions():
    run = log_run(scene(0))
    assert contact_anatomy(run) is None  # log replay: no contact, no decisions
    staged = _staged(60.0, 0.0, 10**6, 10**6)
    assert contact_anatomy(dataclasses.replace(staged, predictions=())) is None


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ('{"policies": ', "not an eval JSON"),
        ('{"format": "something-else"}', "not an spn-viz eval JSON"),
    ],
)
def test_contact_anatomy_script_bad_report_is_one_line(tmp_path, content, problem):
    """benchmarks/contact_anatomy.py, as a person runs it on a broken or foreign file: one
    line naming the file and the problem, no traceback."""
    bad = tmp_path / "eval.json"
    bad.write_text(content)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "contact_anatomy.py"
    res = subprocess.run(
        [sys.executable, str(script), str(bad)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert str(bad) in lines[0] and problem in lines[0]
