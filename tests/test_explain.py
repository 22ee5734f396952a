"""The why at the level of the scene (`core.explain`, `core.edits`), against brute force:
every removal re-predicted alone on the edited scene, every margin checked on both sides,
the input view against `featurize`'s own selection, a re-simulation against the run."""

import dataclasses

import numpy as np
import pytest

from core import explain
from core.edits import (
    AddStoppedVehicle,
    EditError,
    RemoveAgent,
    SetLight,
    SetSdvSpeed,
    ShiftAgent,
    apply_edits,
    edit_scene,
)
from core.features import featurize
from core.planner import Planner
from core.policy import apply_policy
from core.scene import LightState
from core.sim import resimulate, run_input, simulate
from tests.conftest import scene


@pytest.fixture(scope="module")
def planner():
    return Planner.from_pretrained(policy="mincostcc", backend="torch")


@pytest.fixture(scope="module")
def tight(planner):
    """The same network with caps that bite on every scene (3 agents, 12 map pieces)."""
    cfg = dataclasses.replace(planner.features, max_agents=3, max_map=12, agent_radius=40.0)
    return Planner(planner.model, planner.meta, cfg, policy="mincostcc", backend="torch")


def _inp(planner, seed, index, mode="closed_loop", policy=None):
    p = planner if policy is None else planner.with_policy(policy)
    run = simulate(scene(seed), p, mode, end=min(scene(seed).num_frames - 1, 10 + index + 1))
    return run, run_input(run, index, p.features.sdv_history), p


def _brute(planner, inp, element):
    """The decision of the scene with `element` taken out, predicted alone."""
    s = edit_scene(inp.observed, inp.frame, element.edit())
    pred = planner.predict(s, [inp.frame], sdv_states=[inp.sdv], sdv_speeds=[inp.speeds])[0]
    return apply_policy(planner.policy, s, pred)


@pytest.mark.parametrize(
    "seed,index,which",
    [(0, 40, "tight"), (5, 30, "tight"), (12, 35, "full"), (8, 60, "full"), (36, 20, "full")],
)
def test_removal_attribution_equals_single_removals_one_by_one(planner, tight, seed, index, which):
    p = tight if which == "tight" else planner
    _, inp, p = _inp(p, seed, index)
    att = explain.attribute(p, inp)
    kinds = {e.kind for e in att.elements}
    assert "agent" in kinds and len(att.elements) >= 3
    if seed in (0, 8):
        assert "light" in kinds
    if seed in (12, 36):
        assert "obstacle" in kinds
    for k, e in enumerate(att.elements):
        d = _brute(p, inp, e)
        np.testing.assert_allclose(att.probs[k], d.plan_probs, atol=1e-5, err_msg=e.label)
        assert att.steps[k].tolist() == d.first_collision_step.tolist(), e.label
        gap = abs(np.sort(d.costs)[1] - np.sort(d.costs)[0])
        assert att.selected[k] == d.selected or gap < 1e-5, e.label
        if e.kind != "obstacle":  # (an obstacle's removal renumbers the later ones)
            assert att.colliders[k].tolist() == d.colliding_agent.tolist(), e.label
    base = p.decide(inp.observed, inp.predict(p))
    np.testing.assert_allclose(att.base_probs, base.plan_probs, atol=1e-5)
    assert att.base_selected == base.selected


def test_a_cut_agent_moves_up_when_one_in_the_input_is_taken_out(tight):
    _, inp, p = _inp(tight, 5, 30)
    view = explain.input_view(p, inp)
    assert len(view.cut_cap) >= 1  # the caps bite here
    att = explain.attribute(p, inp)
    k = next(k for k, e in enumerate(att.elements) if e.kind == "agent")
    s = edit_scene(inp.observed, inp.frame, att.elements[k].edit())
    f = featurize(s, inp.frame, p.features, p._pieces(s), inp.sdv, inp.speeds)
    assert int(view.cut_cap[0]) in s.agents.ids[f.agent_index].tolist()


def test_removing_the_agent_the_chosen_plan_first_collides_with_removes_that_collision(planner):
    # MinCost takes colliding plans: look for frames whose chosen plan meets an agent
    found = 0
    for seed in (3, 11, 2, 19, 4):
        run = simulate(scene(seed), planner.with_policy("mincost"), "closed_loop")
        p = planner.with_policy("mincost")
        for i, pred in enumerate(run.predictions):
            aid = int(pred.colliding_agent[pred.selected])
            if aid < 0 or found >= 3 or i % 5:
                continue
            inp = run_input(run, i, p.features.sdv_history)
            att = explain.attribute(p, inp)
            ks = [k for k, e in enumerate(att.elements) if e.kind == "agent" and e.ref == aid]
            assert len(ks) == 1
            k = ks[0]
            assert att.base_colliders[pred.selected] == aid
            assert att.colliders[k, pred.selected] != aid
            found += 1
    assert found >= 2


def test_the_decision_margin_is_tight(planner):
    run, inp, p = _inp(planner, 5, 60)
    chosen = run.predictions[60].selected
    att = explain.attribute(p, inp)
    agents = [e.ref for e in att.elements if e.kind == "agent"][:3]
    checked = 0
    for aid in agents:
        for m in explain.decision_margin(p, inp, aid, chosen):
            assert m.chosen == chosen
            if m.amount is None:
                continue
            assert abs(m.amount) > abs(m.below) and abs(m.amount - m.below) <= 0.05 + 1e-9
            at, below = explain.choices_with(
                p,
                inp,
                [explain._shift(m.kind, aid, m.amount), explain._shift(m.kind, aid, m.below)],
            )
            assert at.selected == m.plan != chosen  # just above: another plan
            assert below.selected == chosen  # just below: the same
            assert m.text().startswith(f"the choice changes to plan {m.plan} if agent {aid}")
            checked += 1
    assert checked >= 1


def test_the_input_view_lists_exactly_what_featurize_used(tight):
    for seed, index in ((5, 30), (0, 40), (29, 50)):
        _, inp, p = _inp(tight, seed, index)
        view = explain.input_view(p, inp)
        f = featurize(
            inp.observed, inp.frame, p.features, p._pieces(inp.observed), inp.sdv, inp.speeds
        )
        ag = inp.observed.agents
        assert view.agent_ids.tolist() == ag.ids[f.agent_index].tolist()
        assert view.pieces.tolist() == f.map_index.tolist()
        assert view.agent_history.tolist() == f.agents_mask[:, 1:].sum(1).tolist()
        # every agent observed now is in the input or cut, once
        now = set(ag.ids[ag.valid[:, inp.frame]].tolist())
        parts = [view.agent_ids, view.cut_cap, view.cut_far]
        assert sorted(np.concatenate(parts).tolist()) == sorted(now)
        d = np.linalg.norm(ag.xy[:, inp.frame] - inp.sdv[:2], axis=-1)
        by_id = dict(zip(ag.ids.tolist(), d))
        assert all(by_id[a] >= p.features.agent_radius for a in view.cut_far)
        assert all(by_id[a] < p.features.agent_radius for a in view.cut_cap)
        assert len(view.agent_ids) == p.features.max_agents or not len(view.cut_cap)
        total = p._pieces(inp.observed).xy.shape[0]
        assert len(view.pieces) + len(view.pieces_cap) + view.pieces_far == total
        assert " in" in view.summary() and "map pieces in" in view.summary()


def test_a_cut_agent_in_the_chosen_plans_way_is_named(planner):
    run, inp, p = _inp(planner, 5, 30)
    cfg = dataclasses.replace(p.features, agent_radius=4.0)
    near = Planner(p.model, p.meta, cfg, policy="mincostcc", backend="torch")
    sdv = inp.sdv
    ahead = sdv[:2] + 6.0 * np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    edited = apply_edits(inp, [AddStoppedVehicle(*ahead, sdv[2])])
    pred = near.decide(edited.observed, edited.predict(near))
    view = explain.input_view(near, edited, pred)
    new_id = int(edited.observed.agents.ids[-1])
    assert new_id in view.cut_far.tolist() and new_id not in view.agent_ids.tolist()
    assert new_id in view.cut_in_path.tolist()


def test_attention_rows_are_distributions_over_the_input(planner):
    _, inp, p = _inp(planner, 0, 40)
    w, f = explain.plan_attention(p, inp)
    assert w.shape == (p.model.cfg.num_plans, 1 + len(f.agent_index) + len(f.map_index))
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
    att = explain.attribute(p, inp)
    rho = explain.attention_agreement(p, inp, att)
    assert np.isnan(rho) or -1.0 <= rho <= 1.0


def test_each_edit_changes_what_the_planner_is_given(planner):
    _, inp, p = _inp(planner, 0, 40)
    a0 = int(inp.observed.agents.ids[inp.observed.agents.valid[:, inp.frame]][0])
    gone = apply_edits(inp, [RemoveAgent(a0)])
    assert a0 not in gone.predict(p).agent_ids.tolist()
    sdv = inp.sdv
    spot = sdv[:2] + 10.0 * np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    added = apply_edits(inp, [AddStoppedVehicle(*spot, sdv[2])])
    new_id = int(added.observed.agents.ids[-1])
    assert new_id in added.predict(p).agent_ids.tolist()
    assert np.allclose(added.observed.agents.speed[-1], 0.0)
    lit = apply_edits(inp, [SetLight(0, LightState.GREEN)])
    assert (lit.observed.lights.state[0, inp.frame :] == LightState.GREEN).all()
    assert (
        lit.observed.lights.state[0, : inp.frame] == inp.observed.lights.state[0, : inp.frame]
    ).all()
    fast = apply_edits(inp, [SetSdvSpeed(12.0)])
    assert fast.sdv[3] == 12.0 and fast.state.sdv[3] == 12.0 and inp.sdv[3] != 12.0
    f = featurize(
        fast.observed, fast.frame, p.features, p._pieces(fast.observed), fast.sdv, fast.speeds
    )
    assert f.sdv_state[3] == pytest.approx(12.0)
    moved = apply_edits(inp, [ShiftAgent(a0, ahead=2.0)])
    r = int(np.flatnonzero(inp.observed.agents.ids == a0)[0])
    yaw = inp.observed.agents.yaw[r, inp.frame]
    d = moved.observed.agents.xy[r, inp.frame] - inp.observed.agents.xy[r, inp.frame]
    np.testing.assert_allclose(d, 2.0 * np.array([np.cos(yaw), np.sin(yaw)]), atol=1e-9)
    with pytest.raises(EditError, match="no agent 99999"):
        apply_edits(inp, [RemoveAgent(99999)])
    with pytest.raises(EditError, match="no light 9"):
        apply_edits(inp, [SetLight(9, LightState.RED)])


@pytest.mark.parametrize("mode", ["closed_loop", "closed_loop_reactive"])
def test_resimulating_an_unedited_frame_reproduces_the_run(planner, mode):
    run = simulate(scene(3), planner, mode)
    i = 40
    inp = run_input(run, i, planner.features.sdv_history)
    again = resimulate(planner, inp, 5.0)
    n = len(again.frames)
    assert n == 51 and again.frames[0] == run.frames[i]
    assert np.array_equal(again.sdv, run.sdv[i : i + n])
    assert np.array_equal(again.agents_xy, run.agents_xy[:, i : i + n])
    assert again.selected.tolist() == run.selected[i : i + n].tolist()
    for a, b in zip(again.predictions, run.predictions[i : i + n]):
        assert np.array_equal(a.plan_probs, b.plan_probs)


def test_resimulating_with_an_agent_removed_runs_without_it(planner):
    run = simulate(scene(3), planner, "closed_loop_reactive")
    inp = run_input(run, 40, planner.features.sdv_history)
    a0 = int(inp.observed.agents.ids[inp.observed.agents.valid[:, inp.frame]][0])
    ghost = resimulate(planner, apply_edits(inp, [RemoveAgent(a0)]), 3.0)
    assert a0 not in ghost.scene.agents.ids.tolist()
    assert all(a0 not in p.agent_ids.tolist() for p in ghost.predictions)
    assert len(ghost.frames) == 31


def test_an_open_loop_frames_input_is_the_logs_and_predicts_as_the_run_did(planner):
    run = simulate(scene(3), planner, "open_loop")
    inp = run_input(run, 30, planner.features.sdv_history)
    assert inp.state is None and np.array_equal(inp.sdv, run.sdv[30])
    pred = planner.decide(inp.observed, inp.predict(planner))
    # (the run predicted its frames in batches: padding moves the floats at 1e-7)
    np.testing.assert_allclose(pred.plan_probs, run.predictions[30].plan_probs, atol=1e-5)
    assert pred.selected == run.predictions[30].selected
    ghost = resimulate(planner, inp, 2.0)  # from the log's state there, closed loop
    assert ghost.mode == "closed_loop" and len(ghost.frames) == 21
    assert np.array_equal(ghost.sdv[0], run.sdv[30])


def test_a_lane_is_removed_with_the_boundaries_beside_it(planner):
    _, inp, p = _inp(planner, 3, 40)
    att = explain.attribute(p, inp)
    lanes = [e for e in att.elements if e.kind == "lane"]
    assert lanes and any(len(e.polylines) > 1 for e in lanes)
    groups = explain.map_groups(inp.observed)
    m = inp.observed.map
    for e in lanes:
        assert e.ref in e.polylines and m.kind[e.ref] == 0  # named by its centreline
        assert all(groups[x] == e.ref for x in e.polylines)
    # every map polyline is in one group at most
    seen = [x for e in att.elements for x in e.polylines]
    assert len(seen) == len(set(seen))
