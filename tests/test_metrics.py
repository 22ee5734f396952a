"""Metric contract and the Poisson confidence intervals."""

import pytest

from core.evaluation import log_run
from core.metrics import EVENT_METRICS, VALUE_METRICS, evaluate_run, poisson_ci, rate
from tests.conftest import scene


@pytest.mark.parametrize("k, lo, hi", [(0, 0.0, 3.689), (1, 0.0253, 5.572), (10, 4.795, 18.39)])
def test_exact_poisson_ci(k, lo, hi):
    a, b = poisson_ci(k)
    assert a == pytest.approx(lo, abs=2e-3) and b == pytest.approx(hi, abs=2e-3)


def test_rate_scales_to_1k_miles():
    r = rate(3, 2.0)
    assert r["count"] == 3 and r["per_1k_miles"] == pytest.approx(1500.0)
    assert r["ci95"][0] < 1500.0 < r["ci95"][1]


def test_log_replay_has_no_contacts_and_full_progress():
    for seed in range(8):
        m = evaluate_run(log_run(scene(seed)))
        assert not [e for e in m.events if e.kind == "estimated_contacts"], seed
        assert not [e for e in m.events if e.kind in ("passiveness", "aggressiveness")]
        assert m.values["progress"] == pytest.approx(1.0, abs=1e-6)
        assert m.miles > 0


def test_every_metric_has_the_same_contract():
    run = log_run(scene(2))
    for fn in list(EVENT_METRICS.values()) + list(VALUE_METRICS.values()):
        res = fn(run)
        assert isinstance(res.events, tuple) and len(res.events) <= 1
        for e in res.events:
            assert run.frames[0] <= e.start <= e.end <= run.frames[-1]


def _staged(sdv_xy, sdv_v, agent_xy, agent_yaw=0.0):
    """A log run of a synthetic scene restaged: the SDV on `sdv_xy` (F, 2) heading +x at
    `sdv_v` (F,), one agent on `agent_xy` (F, 2), every other agent gone."""
    import dataclasses

    import numpy as np

    run = log_run(scene(0))
    f = len(run.frames)
    sdv = np.zeros((f, 5))
    sdv[:, :2], sdv[:, 3] = sdv_xy, sdv_v
    a = run.agents_xy.shape[0]
    xy = np.zeros((a, f, 2))
    xy[0] = agent_xy
    valid = np.zeros((a, f), bool)
    valid[0] = True
    yaw = np.zeros((a, f))
    yaw[0] = agent_yaw
    return dataclasses.replace(run, sdv=sdv, agents_xy=xy, agents_yaw=yaw, agents_valid=valid)


def _contacts(run):
    return [e for e in evaluate_run(run).events if e.kind == "estimated_contacts"]


def test_contact_from_behind_is_decided_at_first_contact():
    import numpy as np

    from core.metrics import estimated_contacts

    f = len(log_run(scene(0)).frames)
    t = np.arange(f) * 0.1
    stopped = np.zeros((f, 2))
    # a log-replayed agent runs into the stopped SDV from behind and drives on through it:
    # its centre passes the SDV's rear, yet the contact began at the SDV's rear
    behind = np.stack([-20.0 + 5.0 * t, np.zeros(f)], -1)
    assert not estimated_contacts(_staged(stopped, np.zeros(f), behind)).events
    # the SDV drives into a stopped agent ahead: counted
    ahead = np.broadcast_to([15.0, 0.0], (f, 2))
    moving = np.stack([5.0 * t, np.zeros(f)], -1)
    (e,) = _contacts(_staged(moving, np.full(f, 5.0), ahead))
    assert e.agent == int(scene(0).agents.ids[0])
    # a side swipe at the SDV's rear quarter by an agent crossing (not closing along the
    # SDV's heading): counted
    crossing = np.stack([np.full(f, -1.8), -10.0 + 3.0 * t], -1)
    assert _contacts(_staged(stopped, np.zeros(f), crossing, agent_yaw=np.pi / 2))


def test_progress_is_not_capped_at_the_log():
    import dataclasses

    import numpy as np

    run = log_run(scene(0))
    log = run.scene.sdv.xy[0]
    seg = np.linalg.norm(np.diff(log, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    ahead = (log[-1] - log[-2]) / np.linalg.norm(log[-1] - log[-2])
    s0 = s[run.frames[0]]
    target = s0 + 1.5 * (s[run.frames] - s0)  # 1.5 x the log's distance, past its end
    beyond = np.clip(target - s[-1], 0, None)
    xy = np.stack([np.interp(target, s, log[:, k]) for k in range(2)], -1)
    xy += beyond[:, None] * ahead[None]
    fast = dataclasses.replace(run, sdv=np.concatenate([xy, run.sdv[:, 2:]], -1))
    assert evaluate_run(fast).values["progress"] == pytest.approx(1.5, rel=0.02)
