"""The open-loop evaluation (core/openloop.py): calibration against a brute force over every
forecast, the displacement errors and spread against hand-built predictions, and the
section as `spn-viz eval --open-loop` writes it."""

from __future__ import annotations

import numpy as np
import pytest

from core.openloop import (
    STEPS_4_5S,
    calibration,
    eval_frames,
    plan_spread,
    scene_samples,
    summarize,
)
from core.prediction import FramePrediction
from tests.conftest import scene


def _brute(probs, outcome, bins=10):
    """ECE, Brier and NLL by loops over every single forecast."""
    cells = {}
    for s in range(len(probs)):
        for k in range(probs.shape[1]):
            b = min(int(probs[s, k] * bins), bins - 1)
            cells.setdefault(b, []).append((probs[s, k], 1.0 if k == outcome[s] else 0.0))
    total = sum(len(v) for v in cells.values())
    ece = sum(len(v) / total * abs(np.mean([h for _, h in v]) - np.mean([p for p, _ in v]))
              for v in cells.values())  # fmt: skip
    brier = np.mean([sum((probs[s, k] - (k == outcome[s])) ** 2 for k in range(probs.shape[1]))
                     for s in range(len(probs))])  # fmt: skip
    nll = np.mean([-np.log(probs[s, outcome[s]]) for s in range(len(probs))])
    return ece, brier, nll


@pytest.mark.parametrize("seed", range(5))
def test_calibration_agrees_with_a_brute_force(seed):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(200, 10)) * rng.uniform(0.5, 3)
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    outcome = np.array([rng.choice(10, p=p) for p in probs])
    got = calibration(probs, outcome)
    ece, brier, nll = _brute(probs, outcome)
    assert got.ece == pytest.approx(ece) and got.brier == pytest.approx(brier)
    assert got.nll == pytest.approx(nll)
    assert sum(b.count for b in got.bins) == probs.size
    for b in got.bins:
        assert b.low <= b.p_mean <= b.high + 1e-12


def test_calibration_of_a_sure_and_right_forecaster_and_of_a_calibrated_one():
    outcome = np.arange(50) % 4
    sure = np.eye(4)[outcome]
    got = calibration(sure, outcome)
    assert got.ece == 0 and got.brier == 0 and got.nll == pytest.approx(0, abs=1e-9)
    # outcomes drawn from the forecasts themselves: the ECE goes to 0 with more samples
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(5), size=20_000)
    drawn = np.array([rng.choice(5, p=p) for p in probs])
    assert calibration(probs, drawn).ece < 0.01
    # an overconfident one: always sure of a random option
    wrong = np.eye(5)[rng.integers(0, 5, 20_000)]
    assert calibration(wrong, drawn).ece == pytest.approx(0.32, abs=0.02)  # 0.8·0.2 + 0.2·0.8


def test_plan_spread_by_hand():
    ends = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 2.0]])  # pairwise 5, 2, sqrt(9 + 4)
    got = plan_spread(ends, np.array([1.0, 3.0, 5.0]), yaw=0.0)
    assert got[0] == pytest.approx((5 + 2 + np.sqrt(13)) / 3)
    assert got[1] == pytest.approx(np.std([0.0, 4.0, 2.0]))  # lateral = y when heading +x
    assert got[2] == pytest.approx(np.std([1.0, 3.0, 5.0]))


class _Oracle:
    """A stand-in planner whose plan k is the log's future shifted k metres to the SDV's left, with
    probabilities favouring plan `favour`, and whose agents' mode 0 is their logged future."""

    def __init__(self, n=4, m=3, favour=0):
        self.num_plans = n
        self.n, self.m, self.favour = n, m, favour

    def predict(self, sc, frames):
        out = []
        for f in frames:
            fut = sc.sdv.xy[0, f + 1 : f + 1 + STEPS_4_5S]
            yaw = sc.sdv.yaw[0, f]
            side = np.array([-np.sin(yaw), np.cos(yaw)])  # the SDV's left
            plans = np.stack([fut + k * side for k in range(self.n)])
            p = np.full(self.n, 0.1 / (self.n - 1))
            p[self.favour] = 0.9
            ok = np.flatnonzero(sc.agents.valid[:, f : f + 31].all(1))
            axy = np.stack([np.stack([sc.agents.xy[a, f + 1 : f + 31] + [j, 0.0] for j in range(self.m)])
                            for a in ok]) if len(ok) else np.zeros((0, self.m, 30, 2))  # fmt: skip
            out.append(FramePrediction(
                f, plans, np.zeros((self.n, 45)), np.full((self.n, 45), 5.0), np.zeros((self.n, 45)),
                np.zeros((self.n, 45, 2)), p, sc.agents.ids[ok], axy, np.zeros(axy.shape[:3]),
                np.tile(np.r_[0.8, np.full(self.m - 1, 0.2 / (self.m - 1))], (len(ok), 1)),
            ))  # fmt: skip
        return out


def test_scene_samples_against_an_oracle():
    """Plan 0 is the log's future: minADE and minFDE 0, plan 0 always the closest; favouring
    it, the most probable plan's errors are 0 too, and favouring plan 2, 2 m; the agents'
    mode 0 is theirs: their minADE is 0."""
    sc = scene(3)
    s = scene_samples(sc, _Oracle(favour=0), "x")
    assert len(s.plan_probs) == len(eval_frames(sc.num_frames))
    sec = summarize([s])
    assert sec.sdv.min_ade_3s == pytest.approx(0) and sec.sdv.min_fde_4_5s == pytest.approx(0)
    assert sec.sdv.top_ade_4_5s == pytest.approx(0)
    assert sec.sdv.closest_share == (1.0, 0.0, 0.0, 0.0)
    assert sec.agents.min_ade_3s == pytest.approx(0) and sec.agents.agent_states > 0
    off = summarize([scene_samples(sc, _Oracle(favour=2), "x")])
    assert off.sdv.top_ade_3s == pytest.approx(2.0) and off.sdv.top_share[2] == 1.0
    assert off.sdv.calibration.nll > sec.sdv.calibration.nll
    assert set(sec.families) == {"x"}
    assert sec.sdv.spread_3s.lateral_m == pytest.approx(np.std(np.arange(4.0)))
