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
