"""The debugger's frame model, scene family by scene family, without a browser: on a real
MinCostCC run of each synthetic family, every frame checked drawn as the debugger must
draw it (boxes in their kinds' colours, labels at their own agents, hidden plans leaving
nothing, the inspector's boxes only under its tab, the chosen plan's dots readable, lights
in their colours, predictions above the floor, the follow view on the SDV, a what-if's
agent where it was moved)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.planner import Planner
from core.policy import apply_policy, checked_boxes, plan_boxes
from core.sim import simulate
from core.sources import load_scene
from core.synth import FAMILIES
from spn_viz import look
from spn_viz.debugger.drawables import KIND_TABLE, frame_drawables
from spn_viz.debugger.geometry import OVERLAP_M, clear_of
from spn_viz.debugger.state import State, ViewOptions

SCENES = [f"synth:{k}" for k in range(len(FAMILIES))]


@pytest.fixture(scope="module")
def planner():
    return Planner.from_pretrained("mincostcc")


@pytest.fixture(scope="module")
def runs(planner):
    return {uri: simulate(load_scene(uri), planner, "closed_loop") for uri in SCENES}


def frames(run, n: int = 8) -> list[int]:
    """`n` run indices spread over the run."""
    return sorted({int(i) for i in np.linspace(0, len(run.frames) - 1, n)})


def draw(run, i, view=None, **state):
    st = State(run=run, scene=run.scene, frame=int(run.frames[i]), **state)
    p = st.prediction()
    return frame_drawables(
        st, p, view or ViewOptions.everything(p.num_plans), run.scene.sdv.xy[0, 0]
    )


def some_agent(run, i) -> int:
    ok = np.flatnonzero(run.agents_valid[:, i])
    return int(run.scene.agents.ids[ok[len(ok) // 2]]) if len(ok) else -1


@pytest.mark.parametrize("uri", SCENES)
def test_every_box_in_its_kind_or_role_colour(runs, uri):
    run = runs[uri]
    for i in frames(run):
        sel = some_agent(run, i)
        d = draw(run, i, selected_agent=sel)
        ok = run.agents_valid[:, i]
        kinds = run.scene.agents.kind[ok]
        n = int(ok.sum())
        assert np.array_equal(d.agent_ids, run.scene.agents.ids[ok])
        want = KIND_TABLE[kinds].copy()
        want[d.agent_ids == sel] = look.ROLE_RGB["selected_agent"]
        assert (d.box_rgb[:n] == want).all()
        assert (d.box_rgb[n] == look.ROLE_RGB["sdv"]).all()  # then the SDV, then the log's
        assert (d.box_rgb[n + 1] == look.ROLE_RGB["log_ghost"]).all() and d.box_opacity[n + 1] < 1
        # each box where its agent is (scene coordinates), the SDV where the run has it
        origin = run.scene.sdv.xy[0, 0]
        assert np.allclose(d.box_positions[:n, :2], run.agents_xy[ok, i] - origin, atol=1e-3)
        assert np.allclose(d.box_positions[n, :2], run.sdv[i, :2] - origin, atol=1e-3)


@pytest.mark.parametrize("uri", SCENES)
def test_every_label_sits_at_its_own_agent(runs, uri):
    run = runs[uri]
    for i in frames(run):
        sel = some_agent(run, i)
        d = draw(run, i, selected_agent=sel)
        p = run.predictions[i]
        assert d.labels[0].agent == -1 and np.allclose(
            d.labels[0].world_xy, p.plans_xy[p.selected, -1]
        )
        # the plan's text below its end, each agent's above its box: apart where they meet
        assert d.labels[0].anchor == "top-left"
        assert all(lab.anchor == "bottom-left" for lab in d.labels[1:])
        named = {lab.agent: lab for lab in d.labels[1:]}
        if sel >= 0:
            assert named[sel].text == f"{sel} selected" or sel in {c.agent_id for c in d.collisions}
        for c in d.collisions:
            assert c.agent_id in named
        for e in run.events:  # this frame's events name their agents
            if e.agent >= 0 and e.start <= run.frames[i] <= e.end and e.agent in d.agent_ids:
                assert e.agent in named
        for aid, lab in named.items():
            a = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
            assert np.allclose(lab.world_xy, run.agents_xy[a, i]), (i, lab.text)


@pytest.mark.parametrize("uri", SCENES)
def test_hidden_plans_draw_nothing(runs, uri):
    run = runs[uri]
    rng = np.random.default_rng(len(uri))
    for i in frames(run, 5):
        p = run.predictions[i]
        n, t1 = p.num_plans, p.plans_xy.shape[1]
        shown = tuple(bool(x) for x in rng.random(n) < 0.5)
        d = draw(run, i, dataclasses.replace(ViewOptions.everything(n), shown=shown))
        assert len(d.plans.points) == sum(shown) * t1
        pl = look.plans_look(run.scene, p, run.sdv[i, :2])
        allowed = {tuple(pl.rgb[k]) for k in range(n) if shown[k]}
        assert {tuple(c) for c in d.dot_rgb} <= allowed
        assert all(shown[c.plan] for c in d.collisions)
        assert (len(d.selected.points) > 0) == shown[p.selected]


@pytest.mark.parametrize("uri", SCENES)
def test_the_inspector_outlines_the_checked_boxes_only_under_its_tab(runs, uri):
    run = runs[uri]
    rng = np.random.default_rng(7)
    for i in frames(run, 5):
        p = run.predictions[i]
        k, step = int(rng.integers(p.num_plans)), int(rng.integers(p.plans_xy.shape[1]))
        view = dataclasses.replace(
            ViewOptions.everything(p.num_plans), inspect_plan=k, inspect_step=step
        )
        d = draw(run, i, view)
        assert d.outlined[0].role == "inspect_sdv"
        assert np.allclose(d.outlined[0].box, plan_boxes(run.scene, p)[k, step])
        if p.colliding_agent[k] != -1:
            boxes, ids = checked_boxes(run.scene, p)
            j = int(np.flatnonzero(ids == p.colliding_agent[k])[0])
            assert d.outlined[1].role == "inspect_agent" and np.allclose(
                d.outlined[1].box, boxes[j, step]
            )
        else:
            assert len(d.outlined) == 1
        assert draw(run, i, dataclasses.replace(view, inspecting=False)).outlined == ()


@pytest.mark.parametrize("uri", SCENES)
def test_the_chosen_plans_dots_read_and_one_dot_shows_per_place(runs, uri):
    run = runs[uri]
    origin = run.scene.sdv.xy[0, 0]
    for i in frames(run):
        p = run.predictions[i]
        d = draw(run, i)
        pl = look.plans_look(run.scene, p, run.sdv[i, :2])
        mine = (d.dot_rgb == pl.rgb[p.selected]).all(axis=1)
        assert mine.sum() >= pl.dots.shape[1]  # all the chosen plan's dots
        path = pl.xy[p.selected] - origin
        assert clear_of(d.dots[~mine, :2][None], path, OVERLAP_M - 1e-6).all()
        # one dot per place: two plans' dots (two colours) never sit within OVERLAP_M
        gap = np.linalg.norm(d.dots[:, None, :2] - d.dots[None, :, :2], axis=-1)
        other = (d.dot_rgb[:, None] != d.dot_rgb[None]).any(-1)
        assert (gap[other] > OVERLAP_M - 1e-5).all()


@pytest.mark.parametrize("uri", SCENES)
def test_light_bars_in_their_lights_colours(runs, uri):
    run = runs[uri]
    bars, rows = look.light_geometry(run.scene)
    for i in frames(run):
        d = draw(run, i)
        assert len(d.lights.points) == len(bars)
        if len(bars):
            want = look.light_colours(run.scene, rows, int(run.frames[i]))
            assert (d.lights.colors == want[:, None]).all()


@pytest.mark.parametrize("uri", SCENES)
def test_predictions_drawn_above_the_floor_and_one_a_agent_when_asked(runs, uri):
    run = runs[uri]
    for i in frames(run, 5):
        p = run.predictions[i]
        for floor in (0.05, 0.3):
            view = dataclasses.replace(ViewOptions.everything(p.num_plans), floor=floor)
            pr = look.predictions_look(p, "all", floor)
            assert (pr.prob >= floor).all()
            per = pr.xy.shape[1] - 1 if len(pr.xy) else 0
            assert len(draw(run, i, view).predictions.points) == len(pr.xy) * per
            top = look.predictions_look(p, "most probable", floor)
            assert len(top.xy) <= len(p.agent_ids)
            d = draw(run, i, dataclasses.replace(view, modes="most probable"))
            assert len(d.predictions.points) == len(top.xy) * per


@pytest.mark.parametrize("uri", SCENES)
def test_the_follow_view_holds_the_sdv_and_the_plans_reach(runs, uri):
    run = runs[uri]
    for i in frames(run):
        d = draw(run, i)
        centre, heading, height = d.follow
        sdv = run.sdv[i]
        assert heading == pytest.approx(float(sdv[2]))
        ahead = np.array([np.cos(heading), np.sin(heading)])
        off = float((sdv[:2] - centre) @ ahead)  # the SDV behind the centre: the lower part
        assert -height / 2 < off < 0
        reach = np.linalg.norm(run.predictions[i].plans_xy[:, -1] - sdv[:2], axis=-1).max()
        assert height >= min(reach, 120.0)  # the plans' reach fits top to bottom


@pytest.mark.parametrize("uri", SCENES)
def test_a_whatif_draws_the_moved_agent_and_its_label_there(runs, planner, uri):
    """An agent moved 4 m sideways and re-predicted (as the what-if gizmo does): its box and
    its label are where it was moved, and the plans are the new prediction's."""
    run = runs[uri]
    i = len(run.frames) // 2
    f = int(run.frames[i])
    aid = some_agent(run, i)
    if aid < 0:
        pytest.skip("no agent at this frame")
    ag = run.scene.agents
    a = int(np.flatnonzero(ag.ids == aid)[0])
    xy = ag.xy.copy()
    xy[a, max(0, f - 10) : f + 1] += [0.0, 4.0]
    scene = run.scene.replace(agents=dataclasses.replace(ag, xy=xy))
    sdv = run.sdv[i].copy()
    pred = apply_policy(planner.policy, scene, planner.predict(scene, [f], sdv_states=[sdv])[0])
    d = draw(run, i, whatif=pred, whatif_scene=scene, whatif_sdv=sdv, selected_agent=aid)
    j = int(np.flatnonzero(d.agent_ids == aid)[0])
    assert np.allclose(d.agent_boxes[j, :2], xy[a, f])
    (lab,) = [lab for lab in d.labels if lab.agent == aid]
    assert np.allclose(lab.world_xy, xy[a, f])
    assert np.allclose(d.labels[0].world_xy, pred.plans_xy[pred.selected, -1])
