"""The Planner seam and the shipped checkpoint's learned behaviour on unseen seeds."""

import dataclasses
import json

import numpy as np
import pytest

from core.checkpoint import PRETRAINED
from core.planner import Planner
from core.policy import FixedExpert, MinCost, MinCostCC, PolicyError, apply_policy, parse_policy
from core.prediction import Decision, FramePrediction
from core.training import TrainConfig, build_samples, evaluate
from spn_viz.cli import main
from tests.conftest import scene

HELD_OUT = (300_000, 300_024)  # never used in training or validation


@pytest.fixture(scope="module")
def planner():
    return Planner.from_pretrained(policy="mincost")


def test_pretrained_loads_with_no_argument():
    p = Planner.from_pretrained()
    assert p.policy == MinCostCC(0.05) and p.model.cfg.name == "small"
    assert PRETRAINED.stat().st_size <= 10 * 2**20


def test_plan_is_in_the_world_frame(planner):
    s = scene(2)
    f = 60
    pred = planner.plan(s, f)
    n = planner.model.cfg.num_plans
    assert pred.plans_xy.shape == (n, 45, 2) and pred.plans_yaw.shape == (n, 45)
    assert pred.plans_speed.shape == (n, 45) and pred.plan_probs.shape == (n,)
    assert pred.plan_probs.sum() == pytest.approx(1.0)
    a = len(pred.agent_ids)
    assert pred.agent_xy.shape == (a, 5, 30, 2) and pred.agent_probs.shape == (a, 5)
    np.testing.assert_allclose(pred.agent_probs.sum(-1), 1.0)
    assert set(pred.agent_ids) <= set(s.agents.ids.tolist())
    # the first step of every plan is next to the SDV, one step away at its speed
    d = np.linalg.norm(pred.plans_xy[:, 0] - s.sdv.xy[0, f], axis=-1)
    assert (d <= s.sdv.speed[0, f] * 0.1 + 0.5).all()
    # an agent's first predicted step is next to where it is
    idx = [int(np.flatnonzero(s.agents.ids == i)[0]) for i in pred.agent_ids]
    d = np.linalg.norm(pred.agent_xy[:, :, 0] - s.agents.xy[idx, f][:, None], axis=-1)
    assert np.median(d) < 1.5
    assert pred.selected == int(np.argmax(pred.plan_probs)) and pred.policy == "mincost"
    assert isinstance(pred.decision, Decision) and pred.decision.selected == pred.selected


def test_batched_equals_one_by_one(planner):
    s = scene(5)
    frames = [20, 21, 90, 150]
    batched = planner.plan_frames(s, frames)
    for f, b in zip(frames, batched):
        one = planner.plan(s, f)
        np.testing.assert_allclose(b.plans_xy, one.plans_xy, atol=1e-3)
        np.testing.assert_allclose(b.plan_probs, one.plan_probs, atol=1e-4)
        np.testing.assert_array_equal(b.agent_ids, one.agent_ids)


def test_permuting_scene_agents_gives_the_same_predictions_by_id(planner):
    s = scene(6)
    perm = np.random.default_rng(0).permutation(s.agents.num_objects)
    p = s.replace(agents=s.agents.select(perm))
    a, b = planner.plan(s, 80), planner.plan(p, 80)
    np.testing.assert_allclose(a.plans_xy, b.plans_xy, atol=1e-3)
    order_a, order_b = np.argsort(a.agent_ids), np.argsort(b.agent_ids)
    np.testing.assert_array_equal(a.agent_ids[order_a], b.agent_ids[order_b])
    np.testing.assert_allclose(a.agent_xy[order_a], b.agent_xy[order_b], atol=1e-3)


def test_learned_behaviour_on_unseen_seeds(planner):
    """The bars of the learned-behaviour issue, open loop on seeds training never saw:
    minADE@3s <= 0.3 x constant velocity (SDV, 10 plans) and <= 0.5 x (agents, 5 modes), the
    most probable plan's ADE <= 0.6 x, probabilities that carry information (mean p_max >=
    0.25), plans that still spread >= 3 m when moving, and every expert the winner of the
    paper's matcher in >= 2 % of the samples (no expert dead on the log's own states)."""
    cfg = TrainConfig(features=planner.features)
    samples = build_samples(range(*HELD_OUT), cfg, None)
    m = evaluate(planner.model, samples)
    assert m["sdv_min_ade_3s"] <= 0.3 * m["sdv_cv_ade_3s"], m
    assert m["agent_min_ade_3s"] <= 0.5 * m["agent_cv_ade_3s"], m
    assert m["sdv_top_ade_3s"] <= 0.6 * m["sdv_cv_ade_3s"], m
    assert m["plan_p_max"] >= 0.25, m
    assert m["sdv_endpoint_spread_m"] >= 3.0, m
    assert min(m["winner_share"]) >= 0.02, m["winner_share"]


def test_plans_stay_within_the_speed_bound_and_hold_still(planner):
    """Nothing in the decoder let plans reach 74-119 m/s on real scenes; now 40 m/s bounds
    them, and a plan from standstill never carries a negative acceleration."""
    s = scene(6, "stop_and_go")
    preds = planner.plan_frames(s, list(range(10, s.num_frames - 1, 7)))
    for p in preds:
        assert p.plans_speed.max() <= 40.0 + 1e-9
        stopped = p.plans_speed <= 0.0
        assert (p.plans_accel[stopped] >= -1e-9).all()


def test_model_info_json(capsys):
    assert main(["model", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert {"parameters", "config", "checkpoint", "trained_on"} <= set(info)
    assert info["config"]["name"] == "small" and info["trained_on"].startswith("synth:")
    assert main(["model", "info", "--config", "paper", "--json"]) == 0
    assert abs(json.loads(capsys.readouterr().out)["parameters"] - 5.7e6) < 0.285e6


def test_model_info_refuses_a_pickle(tmp_path, capsys):
    bad = tmp_path / "x.safetensors"
    import pickle

    bad.write_bytes(pickle.dumps({"a": 1}))
    assert main(["model", "info", "--checkpoint", str(bad)]) == 1
    assert "pickle" in capsys.readouterr().err


def test_policies_are_values_parsed_once():
    assert parse_policy("mincostcc:0.2") == MinCostCC(0.2)
    assert parse_policy("mincostcc") == MinCostCC(0.05) and parse_policy("mincost") == MinCost()
    assert parse_policy("fixed:3") == FixedExpert(3)
    for p in (MinCost(), MinCostCC(0.125), FixedExpert(7)):
        assert parse_policy(str(p)) == p  # the name round-trips
        with pytest.raises(dataclasses.FrozenInstanceError):
            p.x = 1  # frozen
    with pytest.raises(PolicyError, match="experts 0..9"):
        parse_policy("fixed:10", num_plans=10)


def test_the_decision_sits_beside_the_prediction(planner):
    from tests.conftest import scene

    pred = planner.predict(scene(3), [40])[0]
    assert pred.decision is None and pred.selected == -1 and pred.costs is None
    d = apply_policy(MinCostCC(0.05), scene(3), pred)
    assert d.plans_xy is pred.plans_xy and d.decision.policy == "mincostcc:0.05:0.1"
    np.testing.assert_allclose(d.costs, -pred.plan_probs - 0.05 * d.first_collision_step)


def standing_plans(xy: np.ndarray, yaw: float, probs) -> FramePrediction:
    """A prediction of plans standing still at `xy` (N, T, 2), heading `yaw`, no agents."""
    n, t = xy.shape[:2]
    return FramePrediction(
        frame=20,
        plans_xy=xy,
        plans_yaw=np.full((n, t), yaw),
        plans_speed=np.zeros((n, t)),
        plans_accel=np.zeros((n, t)),
        plans_controls=np.zeros((n, t, 2)),
        plan_probs=np.asarray(probs, float),
        agent_ids=np.zeros(0, np.int64),
        agent_xy=np.zeros((0, 5, 30, 2)),
        agent_yaw=np.zeros((0, 5, 30)),
        agent_probs=np.zeros((0, 5)),
    )


def test_mincostcc_checks_static_obstacles_and_the_paper_variant_does_not():
    from core.policy import checked_boxes, collision_name, obstacle_id, obstacle_index

    s = next(sc for sc in (scene(k, "parked_truck") for k in range(40)) if len(sc.map.obstacles))
    cone = s.map.obstacles[0]
    # two plans at standstill: plan 0 on the cone, plan 1 well clear of it, no agents
    t = 45
    xy = np.stack([np.broadcast_to(cone[:2], (t, 2)), np.broadcast_to(cone[:2] + 30, (t, 2))])
    pred = standing_plans(xy, 0.0, [0.6, 0.4])
    d = apply_policy("mincostcc", s, pred)
    assert d.first_collision_step.tolist() == [0, t] and d.selected == 1
    assert d.colliding_agent[0] == obstacle_id(0) and obstacle_index(d.colliding_agent[0]) == 0
    assert collision_name(int(d.colliding_agent[0])) == "static obstacle 0"
    paper = apply_policy("mincostcc-agents:0.05", s, pred)
    assert paper.first_collision_step.tolist() == [t, t] and paper.selected == 0
    # the boxes the inspector outlines are each decision's check's
    assert obstacle_id(0) in checked_boxes(s, d)[1].tolist()
    assert obstacle_id(0) not in checked_boxes(s, paper)[1].tolist()
    assert parse_policy("mincostcc-agents") == MinCostCC(0.05, obstacles=False)
    assert parse_policy(str(MinCostCC(0.1, obstacles=False))) == MinCostCC(0.1, obstacles=False)


def test_the_check_margin_catches_a_plan_that_grazes():
    """A plan passing 0.1 m beside a cone is clear for the exact check (margin 0) and a
    collision for a 0.2 m margin (shapely's distance between the boxes is the oracle); the boxes the
    inspector draws are the ones the decision was checked with."""
    from shapely.geometry import Polygon

    from core.collision import box_corners
    from core.policy import DEFAULT_MARGIN, plan_boxes

    s = next(sc for sc in (scene(k, "parked_truck") for k in range(40)) if len(sc.map.obstacles))
    cone = s.map.obstacles[0]
    width = float(s.sdv.size[0, 1])
    gap = 0.1
    t = 45
    side = cone[4] / 2 + width / 2 + gap  # to the cone's left, the same heading: side by side
    beside = cone[:2] + side * np.array([-np.sin(cone[2]), np.cos(cone[2])])
    xy = np.stack([np.broadcast_to(beside, (t, 2)), np.broadcast_to(cone[:2] + 30, (t, 2))])
    pred = standing_plans(xy, cone[2], [0.6, 0.4])
    sdv0 = plan_boxes(s, apply_policy("mincostcc:0.05:0", s, pred))[0, 0]
    dist = Polygon(box_corners(sdv0)).distance(Polygon(box_corners(cone)))
    assert dist == pytest.approx(gap, abs=1e-6)
    exact = apply_policy("mincostcc:0.05:0", s, pred)
    assert exact.first_collision_step.tolist() == [t, t] and exact.selected == 0
    wide = apply_policy("mincostcc:0.05:0.2", s, pred)
    assert wide.first_collision_step.tolist() == [0, t] and wide.selected == 1
    # the check is made once per prediction and margin: the same again after the wide one,
    # MinCost's (the default margin) its own, and the arrays the decisions share read-only
    assert apply_policy("mincostcc:0.05:0", s, pred).first_collision_step.tolist() == [t, t]
    assert apply_policy("mincost", s, pred).first_collision_step.tolist() == [t, t]
    assert apply_policy("mincostcc:0.05:0.2", s, pred).first_collision_step.tolist() == [0, t]
    assert not wide.first_collision_step.flags.writeable
    grown = plan_boxes(s, wide)[0, 0]  # the decision's own margin
    assert grown[3:].tolist() == pytest.approx((s.sdv.size[0] + 0.4).tolist())
    assert parse_policy("mincostcc:0.05:0.2") == MinCostCC(0.05, True, 0.2)
    assert parse_policy("mincostcc") == MinCostCC(0.05, True, DEFAULT_MARGIN)
    assert str(MinCostCC(0.05, True, 0.0)) == "mincostcc:0.05:0"  # the margin always named
    assert str(MinCostCC(0.05, False, 0.25)) == "mincostcc-agents:0.05:0.25"
    assert parse_policy(str(MinCostCC(0.05, False, 0.25))) == MinCostCC(0.05, False, 0.25)
    for bad in ("mincostcc:0.05:-1", "mincostcc:0.05:3", "mincostcc:0.05:x", "mincostcc:0.05:nan"):
        with pytest.raises(PolicyError, match="MARGIN"):
            parse_policy(bad)


def test_model_info_reads_as_a_summary_and_names_the_shipped_version(capsys):
    """`model info`: the shipped checkpoint by the name the README and its model card give
    it, the network, its input, what it was trained on and its validation, each a labelled
    line within the terminal's width; `--json` for machines."""
    from core.checkpoint import PRETRAINED, PRETRAINED_VERSION
    from spn_viz.cli import main

    assert main(["model", "info"]) == 0
    out = capsys.readouterr().out
    labels = [ln.split()[0] for ln in out.splitlines() if not ln.startswith(" ")]
    assert labels == ["checkpoint", "network", "input", "trained", "validation"]
    assert f"the shipped one, {PRETRAINED_VERSION}" in out and "parameters" in out
    assert all(len(ln) <= 120 for ln in out.splitlines()) and "{" not in out
    card = (PRETRAINED.parent / "MODEL_CARD.md").read_text().splitlines()[0]
    assert f"({PRETRAINED_VERSION})" in card
    assert main(["model", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["version"] == PRETRAINED_VERSION and len(info["sha256"]) == 64


def _lit(sc, state):
    """`sc` with every light in `state` throughout."""
    st = np.full_like(sc.lights.state, state)
    return sc.replace(lights=dataclasses.replace(sc.lights, state=st))


def test_mincostcc_lights_walls_a_red_light_where_some_plan_stops_short():
    """`mincostcc-lights`: a plan running a red light collides with the light's wall at the
    step its box (grown by the margin) first touches the stop line (shapely the oracle),
    so a less probable plan that stops short is chosen; no wall on green or yellow, none
    behind the SDV or across its way, and none where every plan runs the red."""
    from shapely.geometry import Polygon

    from core.collision import box_corners
    from core.features import sdv_state_at
    from core.policy import (
        DEFAULT_MARGIN,
        checked_boxes,
        collision_name,
        plan_boxes,
        red_walls,
        stop_line_id,
        stop_line_index,
    )
    from core.rules import crossings, stop_lines
    from core.scene import LightState

    s0 = scene(0, "signalised_intersection")
    lines = stop_lines(s0)
    front = s0.sdv.size[0, 0] / 2
    log = np.array([sdv_state_at(s0, f) for f in range(s0.num_frames)])
    heads = np.stack([np.cos(log[:, 2]), np.sin(log[:, 2])], -1)
    k, j = crossings(lines, log[:, :2] + front * heads)
    line, u = lines.points[j[0]], lines.directions[j[0]]
    # where the log's front is 15 m short of that line: plans straight along the lane from there
    short = (line - log[:, :2] - front * heads) @ u
    f0 = int(np.argmin(np.abs(np.where(np.arange(len(log)) <= k[0], short, np.inf) - 15.0)))
    start = line - (short[f0] + front) * u  # the SDV's centre, on the lane's line
    t = np.arange(1, 46) * s0.dt
    run_on = np.minimum(8.0 * t, 40.0)  # over the line at 8 m/s
    stop = np.minimum(8.0 * t, short[f0] - 3.0)  # 3 m short of it
    yaw = float(np.arctan2(u[1], u[0]))
    pred = standing_plans(start + np.stack([run_on, stop])[..., None] * u, yaw, [0.6, 0.4])
    pred = pred.replace(frame=f0)
    red = _lit(s0, LightState.RED)
    assert apply_policy("mincostcc", red, pred).selected == 0  # collisions only: it runs it
    d = apply_policy("mincostcc-lights", red, pred)
    assert d.selected == 1 and d.first_collision_step[1] == 45
    walls, at = red_walls(red, pred)
    assert j[0] in at.tolist()
    wid = int(d.colliding_agent[0])
    assert stop_line_index(wid) in at.tolist() and wid == stop_line_id(stop_line_index(wid))
    assert collision_name(wid) == f"the red light at stop line {stop_line_index(wid)}"
    # the step: the first the grown box touches a wall (shapely), the front then past the line
    boxes = plan_boxes(red, d)[0]
    polys = [Polygon(box_corners(w)) for w in walls]
    touch = [any(Polygon(box_corners(b)).intersects(w) for w in polys) for b in boxes]
    assert d.first_collision_step[0] == touch.index(True)
    s = int(d.first_collision_step[0])
    assert run_on[s] - short[f0] >= -DEFAULT_MARGIN - 1e-6 > run_on[s - 1] - short[f0]
    # green or yellow: no wall, MinCostCC's choice
    for state in (LightState.GREEN, LightState.YELLOW):
        lit = _lit(s0, state)
        assert len(red_walls(lit, pred)[0]) == 0
        assert apply_policy("mincostcc-lights", lit, pred).selected == 0
    # heading the other way (the line behind the SDV, its lane against it): no wall
    back = pred.replace(plans_yaw=pred.plans_yaw + np.pi)
    assert len(red_walls(red, back)[0]) == 0
    # both plans run the red: the walls left out, MinCostCC's steps and choice
    both = pred.replace(plans_xy=start + np.stack([run_on, run_on * 0.9])[..., None] * u)
    plain = apply_policy("mincostcc", red, both)
    lit = apply_policy("mincostcc-lights", red, both)
    assert lit.first_collision_step.tolist() == plain.first_collision_step.tolist() == [45, 45]
    assert lit.selected == plain.selected == 0
    # the boxes the inspector outlines are the check's: the walls where it counted them
    wall_ids = set(stop_line_id(at).tolist())
    assert wall_ids <= set(checked_boxes(red, d)[1].tolist())
    assert not wall_ids & set(checked_boxes(red, lit)[1].tolist())
    # the name
    assert parse_policy("mincostcc-lights") == MinCostCC(0.05, True, DEFAULT_MARGIN, True)
    assert str(parse_policy("mincostcc-lights:0.1:0.2")) == "mincostcc-lights:0.1:0.2"
    with pytest.raises(ValueError, match="static obstacles"):
        MinCostCC(obstacles=False, lights=True)
