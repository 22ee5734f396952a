"""The debugger's frame model without a browser: what a frame draws, in which colours,
which boxes the inspector outlines, where each label sits, and what a hidden plan leaves
out (`spn_viz.debugger.drawables.frame_drawables` on real runs of the shipped planner)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.planner import Planner
from core.policy import checked_boxes, plan_boxes
from core.sim import simulate
from core.sources import load_scene
from spn_viz import look
from spn_viz.debugger.drawables import PLAN_Z, frame_drawables
from spn_viz.debugger.geometry import BACKGROUND, blend, clear_of
from spn_viz.debugger.state import State, ViewOptions
from spn_viz.display import line_rgb


@pytest.fixture(scope="module")
def runs():
    planner = Planner.from_pretrained("mincostcc")
    return {
        uri: simulate(load_scene(uri), planner, "closed_loop") for uri in ("synth:7", "synth:0")
    }


def state_at(run, i, **kw) -> State:
    return State(run=run, scene=run.scene, frame=int(run.frames[i]), **kw)


def colliding_frame(run) -> int:
    hits = [i for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()]
    assert hits
    return hits[len(hits) // 2]


def origin_of(run):
    return run.scene.sdv.xy[0, 0]


def test_each_plan_in_its_experts_colour_and_the_chosen_one_on_white(runs):
    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    d = frame_drawables(state_at(run, i), p, ViewOptions.everything(10), origin_of(run))
    pl = look.plans_look(run.scene, p, run.sdv[i, :2])
    t1 = pl.xy.shape[1] - 1
    cols = d.plans.colors.reshape(10, t1, 2, 3)
    for k in range(10):
        assert (cols[k] == blend(pl.rgb[k : k + 1], pl.alpha[k : k + 1])[0]).all()
    assert (d.selected.colors == pl.rgb[p.selected]).all() and len(d.selected.points) == t1
    assert (d.selected_under.colors == 255).all()
    assert np.allclose(d.plans.points[..., 2], PLAN_Z)
    # a plan's segments are its polyline, in scene coordinates
    want = pl.xy[3] - origin_of(run)
    assert np.allclose(d.plans.points.reshape(10, t1, 2, 3)[3, :, 0, :2], want[:-1], atol=1e-4)
    # what is sent to viser is what shows as these colours (spn_viz.display)
    sent = frame_drawables(state_at(run, i), p, ViewOptions.everything(10), origin_of(run),
                           line_colour=line_rgb)  # fmt: skip
    assert (sent.plans.colors == line_rgb(d.plans.colors)).all()


def test_the_inspector_outlines_exactly_the_boxes_the_check_used(runs):
    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    k = int(np.flatnonzero(p.first_collision_step < 45)[0])
    step = int(p.first_collision_step[k])
    view = dataclasses.replace(ViewOptions.everything(10), inspect_plan=k, inspect_step=step)
    d = frame_drawables(state_at(run, i), p, view, origin_of(run))
    boxes, ids = checked_boxes(run.scene, p)
    j = int(np.flatnonzero(ids == p.colliding_agent[k])[0])
    assert [o.role for o in d.outlined] == ["inspect_sdv", "inspect_agent"]
    assert np.allclose(d.outlined[0].box, plan_boxes(run.scene, p)[k, step])
    assert np.allclose(d.outlined[1].box, boxes[j, step])
    # the overlay holds each box's 4 sides, cyan then red
    for o in d.outlined:
        corners = look.box_corners(o.box.reshape(1, 5))[0] - origin_of(run)
        starts = d.overlays.points[:, 0, :2]
        at = [
            s for s in range(len(starts) - 3) if np.allclose(starts[s : s + 4], corners, atol=1e-3)
        ]
        assert at and (d.overlays.colors[at[0]] == look.ROLE_RGB[o.role]).all()
    # a plan with no collision: its SDV box only
    clear = int(np.flatnonzero(p.first_collision_step >= 45)[0])
    d = frame_drawables(
        state_at(run, i), p, dataclasses.replace(view, inspect_plan=clear), origin_of(run)
    )
    assert [o.role for o in d.outlined] == ["inspect_sdv"]


def test_labels_sit_at_their_own_agents_and_the_chosen_plans_end(runs):
    run = runs["synth:7"]
    for i in range(0, len(run.frames), 7):
        p = run.predictions[i]
        ok = np.flatnonzero(run.agents_valid[:, i])
        sel = int(run.scene.agents.ids[ok[len(ok) // 2]])
        d = frame_drawables(
            state_at(run, i, selected_agent=sel), p, ViewOptions.everything(10), origin_of(run)
        )
        assert d.labels[0].agent == -1 and d.labels[0].text.startswith(f"chosen: plan {p.selected}")
        assert np.allclose(d.labels[0].world_xy, p.plans_xy[p.selected, -1])
        named = {lab.agent: lab for lab in d.labels[1:]}
        assert sel in named and named[sel].text == f"{sel} selected"
        for c in d.collisions:
            assert named[c.agent_id].text.endswith("collides") or c.agent_id == sel
        for aid, lab in named.items():
            a = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
            assert np.allclose(lab.world_xy, run.agents_xy[a, i]), (i, lab.text)


def test_a_hidden_plan_draws_nothing(runs):
    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    k = p.selected
    hit = [c.plan for c in look.collisions(run.scene, p)]
    hide = {k, *hit}
    shown = tuple(j not in hide for j in range(10))
    view = dataclasses.replace(ViewOptions.everything(10), shown=shown, inspect_plan=hit[0])
    d = frame_drawables(state_at(run, i), p, view, origin_of(run))
    t1 = p.plans_xy.shape[1]
    assert len(d.selected.points) == 0 and len(d.selected_under.points) == 0
    assert len(d.plans.points) == (10 - len(hide)) * t1
    assert d.collisions == () and len(d.hits) == 0 and d.outlined == ()
    assert not any(lab.text.endswith("collides") for lab in d.labels)


def test_light_bars_in_their_lights_colours_frame_by_frame(runs):
    run = runs["synth:0"]
    bars, rows = look.light_geometry(run.scene)
    for i in (0, 100, 150):
        d = frame_drawables(
            state_at(run, i), run.predictions[i], ViewOptions.everything(10), origin_of(run)
        )
        want = look.light_colours(run.scene, rows, int(run.frames[i]))
        assert len(d.lights.points) == len(bars)
        assert (d.lights.colors == want[:, None]).all()
        assert np.allclose(d.lights.points[:, :, :2], bars - origin_of(run))


def test_predictions_violet_by_probability_and_filtered(runs):
    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    view = ViewOptions.everything(10)
    d = frame_drawables(state_at(run, i), p, view, origin_of(run))
    pr = look.predictions_look(p, "all", view.floor)
    rgb = BACKGROUND + (np.array(look.ROLE_RGB["prediction"]) - BACKGROUND) * pr.alpha[:, None]
    per = pr.xy.shape[1] - 1
    # the blend's opacity in 1/64 steps (off by 1/128 at most) and its colours cut to
    # integers (by less than 1): at most span / 128 + 1 from the exact blend, where span is
    # the largest channel gap between the colour and the background (231: 1.8 + 1)
    span = np.abs(np.array(look.ROLE_RGB["prediction"]) - BACKGROUND).max()
    got = d.predictions.colors.reshape(-1, per, 2, 3)[:, 0, 0]
    assert np.abs(got - rgb).max() < span / 128 + 1
    off = frame_drawables(
        state_at(run, i), p, dataclasses.replace(view, predictions=False), origin_of(run)
    )
    assert len(off.predictions.points) == 0
    top = frame_drawables(
        state_at(run, i), p, dataclasses.replace(view, modes="most probable"), origin_of(run)
    )
    assert len(top.predictions.points) < len(d.predictions.points)


def test_the_frames_that_matter_are_found_and_stepped_to(runs):
    from spn_viz.debugger.moments import moments, step_to

    for run in runs.values():
        m = moments(run)
        t = run.predictions[0].plans_xy.shape[1]
        for i, (f, p) in enumerate(zip(run.frames, run.predictions)):  # brute force, frame by frame
            assert (f in m["overrides"]) == (p.selected != int(np.argmax(p.plan_probs)))
            assert (f in m["collides"]) == bool((p.first_collision_step < t).any())
            assert (f in m["changes"]) == (i > 0 and p.selected != run.predictions[i - 1].selected)
            red = look.red_crossing_s(run.scene, p, p.selected) is not None
            assert (f in m["runs_red"]) == red
            green = look.hold_text(run.scene, p, p.selected).endswith("the green light")
            assert (f in m["holds_green"]) == green
    frames = np.array([3, 8, 20])
    assert step_to(frames, 8, True) == 20 and step_to(frames, 8, False) == 3
    assert step_to(frames, 20, True) is None and step_to(frames, 0, True) == 3


def test_an_agents_card_agrees_with_its_track_and_the_prediction(runs):
    from shapely import Polygon

    from spn_viz.debugger.agent_card import agent_card

    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    aid = int(p.agent_ids[0])
    a = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
    c = agent_card(run, i, aid, p)
    dt = run.scene.dt
    v = np.linalg.norm(run.agents_xy[a, i] - run.agents_xy[a, i - 1]) / dt
    v0 = np.linalg.norm(run.agents_xy[a, i - 1] - run.agents_xy[a, i - 2]) / dt
    assert np.isclose(c.speed_mps, v) and np.isclose(c.accel_mps2, (v - v0) / dt)
    assert c.kind == look.AgentKind(int(run.scene.agents.kind[a])).name.lower()
    assert np.allclose(sorted(c.mode_probs, reverse=True), c.mode_probs)
    assert np.isclose(sum(c.mode_probs), 1.0, atol=1e-6)

    def poly(xy, yaw, size):
        return Polygon(look.box_corners(np.r_[xy, yaw, size].reshape(1, 5))[0])

    gap = poly(run.agents_xy[a, i], run.agents_yaw[a, i], run.scene.agents.size[a]).distance(
        poly(run.sdv[i, :2], run.sdv[i, 2], run.scene.sdv.size[0])
    )
    assert np.isclose(c.gap_m, gap)
    assert (c.ttc_s is None) == (c.closing_mps is None or c.closing_mps <= 1e-6)
    if c.ttc_s is not None:
        assert np.isclose(c.ttc_s, c.gap_m / c.closing_mps)
    text = c.markdown()
    assert f"agent {aid}" in text and "predicted modes p:" in text and "gap to the SDV" in text


def test_the_inspector_outlines_its_boxes_only_while_its_tab_is_open(runs):
    run = runs["synth:7"]
    i = colliding_frame(run)
    p = run.predictions[i]
    k = int(np.flatnonzero(p.first_collision_step < 45)[0])
    view = dataclasses.replace(ViewOptions.everything(10), inspect_plan=k,
                               inspect_step=int(p.first_collision_step[k]))  # fmt: skip
    opened = frame_drawables(state_at(run, i), p, view, origin_of(run))
    assert [o.role for o in opened.outlined] == ["inspect_sdv", "inspect_agent"]
    closed = frame_drawables(
        state_at(run, i), p, dataclasses.replace(view, inspecting=False), origin_of(run)
    )
    assert closed.outlined == ()
    # nothing else changes: the outlines are the overlays' only difference (4 segments a box)
    assert len(opened.overlays.points) - len(closed.overlays.points) == 8
    assert np.array_equal(opened.dots, closed.dots)
    assert [(lb.text, lb.agent) for lb in opened.labels] == [
        (lb.text, lb.agent) for lb in closed.labels
    ]


def test_clear_of_a_path_agrees_with_shapely():
    from shapely.geometry import LineString, Point

    rng = np.random.default_rng(3)
    for _ in range(20):
        path = np.cumsum(rng.normal(0, 2, (12, 2)), 0)
        dots = path.mean(0) + rng.normal(0, 4, (6, 5, 2))
        within = float(rng.uniform(0.3, 3))
        got = clear_of(dots, path, within)
        line = LineString(path)
        want = np.array([[line.distance(Point(d)) > within for d in row] for row in dots])
        assert (got == want).all()
    assert not clear_of(path[None], path).any()  # the path's own points are on it


def _thinned_by_hand(dots, order, path, within):
    """The dots to draw, one at a time with shapely: a plan's dot is drawn when it is the
    first plan's, or farther than `within` from the chosen path and from every dot of an
    earlier plan already drawn."""
    from shapely.geometry import LineString, Point

    line = LineString(path) if path is not None else None
    drawn, keep = [], set()
    for i, k in enumerate(order):
        mine = []
        for j, dot in enumerate(dots[k]):
            p = Point(dot)
            ok = i == 0 or (
                (line is None or line.distance(p) > within)
                and all(p.distance(Point(q)) > within for q in drawn)
            )
            if ok:
                keep.add((k, j))
                mine.append(dot)
        drawn += mine
    return keep


def test_where_plans_run_together_one_dot_shows_per_place(runs):
    """synth:0 at frame 80: the plans run along one line and, past the chosen plan's end,
    pile up. The chosen plan's dots all show; another plan's dot shows only clear of the
    chosen path and of every dot already drawn of a more probable plan, so no two plans'
    dots sit within OVERLAP_M and the plans that part from the rest still show; the same
    by hand with shapely. With the chosen plan hidden, the most probable shown plan leads."""
    from spn_viz.debugger.geometry import OVERLAP_M

    run = runs["synth:0"]
    i = int(np.flatnonzero(run.frames == 80)[0])
    p = run.predictions[i]
    origin = origin_of(run)
    pl = look.plans_look(run.scene, p, run.sdv[i, :2])
    dots = pl.dots - origin
    by_prob = [int(k) for k in np.argsort(-p.plan_probs, kind="stable")]

    def check(view, order, path):
        d = frame_drawables(state_at(run, i), p, view, origin)
        want = _thinned_by_hand(dots, order, path, OVERLAP_M)
        drawn = d.dots[:, :2]
        assert len(drawn) == len(want)
        for k, j in want:  # each dot drawn is one the hand's rule keeps, in its plan's colour
            at = np.flatnonzero(np.linalg.norm(drawn - dots[k, j], axis=1) < 1e-4)
            assert len(at) and (d.dot_rgb[at] == pl.rgb[k]).all(axis=1).any()
        plan_of = np.array([k for k, _ in sorted(want)])
        pos = np.array([dots[k, j] for k, j in sorted(want)])
        gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        assert (gap[plan_of[:, None] != plan_of[None]] > OVERLAP_M).all()
        return want

    chosen = [p.selected] + [k for k in by_prob if k != p.selected]
    want = check(ViewOptions.everything(10), chosen, pl.xy[p.selected] - origin)
    n_all = dots.shape[0] * dots.shape[1]
    assert {j for k, j in want if k == p.selected} == set(range(dots.shape[1]))
    assert len(want) < n_all - 8  # the plans run together here: most dots are one place
    assert len({k for k, _ in want}) >= 2  # a plan that parts from the chosen one shows
    # the chosen plan hidden: the most probable shown plan's dots all show
    shown = tuple(k != p.selected for k in range(10))
    rest = [k for k in by_prob if k != p.selected]
    hidden = dataclasses.replace(ViewOptions.everything(10), shown=shown)
    want = check(hidden, rest, None)
    assert {j for k, j in want if k == rest[0]} == set(range(dots.shape[1]))
    assert not any(k == p.selected for k, _ in want)


def test_a_click_ray_meets_the_ground_and_a_measurement_draws_its_points():
    from spn_viz.debugger.geometry import ground_point, measure_segments

    p = ground_point((1.0, 2.0, 50.0), (0.0, 0.6, -0.8))
    assert np.allclose(p, (1.0, 2.0 + 0.6 * 62.5, 0.0))
    assert ground_point((0, 0, 10), (1, 0, 0)) is None  # parallel
    assert ground_point((0, 0, 10), (0, 0, 1)) is None  # away from the ground
    one = measure_segments(np.array([[3.0, 4.0]]), 2.0)
    assert one.shape == (2, 2, 3) and np.allclose(one.mean((0, 1)), (3.0, 4.0, 2.0))
    two = measure_segments(np.array([[0.0, 0.0], [3.0, 4.0]]), 2.0)
    assert two.shape == (5, 2, 3) and np.allclose(two[-1, :, :2], [[0, 0], [3, 4]])
