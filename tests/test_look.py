"""spn_viz.look: the one description of how a run looks, checked against independent oracles
(shapely for the collision boxes, a brute-force sweep of α for the selection window)."""

import numpy as np
import pytest
import shapely

from core.planner import Planner
from core.policy import apply_policy
from core.scene import LightState, PolylineKind
from spn_viz import look
from tests.conftest import delta_e as de
from tests.conftest import scene


@pytest.fixture(scope="module")
def frames():
    s = scene(7)  # curved road: predicted collisions at early frames
    planner = Planner.from_pretrained("mincostcc")
    preds = planner.plan_frames(s, list(range(10, 200, 9)))
    return s, preds


@pytest.fixture(scope="module")
def colliding():
    """Frames with predicted collisions: the first parked-truck scene whose plans meet the
    truck or another agent (most do: the plans' check against the parked truck)."""
    planner = Planner.from_pretrained("mincostcc")
    for seed in range(8):
        s = scene(seed, "parked_truck")
        preds = planner.plan_frames(s, list(range(10, s.num_frames - 1, 9)))
        if any(len(look.collisions(s, p)) for p in preds):
            return s, preds
    raise AssertionError("no predicted collision in 8 parked-truck scenes")


def _poly(box):
    return shapely.Polygon(look.box_corners(box))


def test_collision_pairs_are_the_checked_boxes_and_overlap(colliding):
    s, preds = colliding
    seen = 0
    for p in preds:
        for c in look.collisions(s, p):
            seen += 1
            assert (
                c.step == p.first_collision_step[c.plan] and c.agent_id == p.colliding_agent[c.plan]
            )
            assert _poly(c.sdv_box).intersects(_poly(c.agent_box))  # shapely agrees
            from core.policy import checked_agent_boxes, plan_boxes

            j = int(np.flatnonzero(p.agent_ids == c.agent_id)[0])
            agent = checked_agent_boxes(s, p)[j]
            np.testing.assert_allclose(c.agent_box, agent[c.step])
            if c.step > 0:  # one step earlier this plan touched no agent at all
                sdv_before = plan_boxes(s, p)[c.plan, c.step - 1]
                others = checked_agent_boxes(s, p)[:, c.step - 1]
                assert not any(_poly(sdv_before).intersects(_poly(o)) for o in others)
            if c.step >= 30:  # beyond the 30 predicted steps: constant velocity of the last one
                m = p.agent_probs[j].argmax()
                last, prev = p.agent_xy[j, m, -1], p.agent_xy[j, m, -2]
                np.testing.assert_allclose(c.agent_box[:2], last + (last - prev) * (c.step - 29))
    assert seen > 0


def test_every_expert_has_its_own_colour_and_opacity_follows_probability(frames):
    s, preds = frames
    pl = look.plans_look(s, preds[0], s.sdv.xy[0, 10])
    assert len({tuple(c) for c in pl.rgb}) == preds[0].num_plans
    assert not any((c == look.ROLE_RGB["collision"]).all() for c in pl.rgb)
    order = np.argsort(preds[0].plan_probs)
    assert np.all(np.diff(pl.alpha[order]) >= -1e-12) and pl.alpha.max() == pytest.approx(1.0)
    assert pl.xy.shape == (preds[0].num_plans, 46, 2) and pl.dots.shape[1] == 4


def test_the_expert_colours_are_told_apart_from_each_other_and_the_roles():
    """CIEDE2000 (coloraide, an independent implementation): no two of the ten plan colours
    closer than Tableau 10's own closest pair (purple and pink, 17.3), the last two at least
    23 from every other plan colour and role colour, the sky blue in Tableau's brown's place
    at least 20 from those and from the lights', the map's and the agent kinds' colours (the
    brown was 18.9 from a red light's, 11.2 from a static agent's), every plan colour at least
    23 from the red, yellow and green lights' (a plan's dots past a stop line must not read
    as a light: Tableau's green, olive and the mint were 13.9, 12.6 and 11.8 from them),
    every plan colour at a 3:1 contrast or more on the dark background, and the Why tab's
    highlighted map element 20 or more from every plan (its teal was 3.5 from plan 7's
    cyan: a highlighted lane looked like a plan)."""
    import itertools

    def lum(rgb):
        c = np.asarray(rgb, float) / 255
        c = np.where(c <= 0.03928, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]

    rgb = look.expert_rgb(10)
    pairs = {(i, j): de(rgb[i], rgb[j]) for i, j in itertools.combinations(range(10), 2)}
    assert min(pairs.values()) >= 17.0, min(pairs.items(), key=lambda kv: kv[1])
    roles = [look.ROLE_RGB[k] for k in ("sdv", "collision", "selected_agent", "inspect_sdv",
                                        "compare_ghost", "prediction", "log_ghost")]  # fmt: skip
    for k in (8, 9):
        others = [rgb[j] for j in range(10) if j != k] + roles
        assert min(de(rgb[k], o) for o in others) >= 23.0, k
    scene = [*look.LIGHT_RGB.values(), *look.MAP_RGB.values(), *look.KIND_RGB.values()]
    others = [rgb[j] for j in range(10) if j != 4] + roles + scene
    assert min(de(rgb[4], o) for o in others) >= 20.0
    lights = [look.LIGHT_RGB[s] for s in (LightState.RED, LightState.YELLOW, LightState.GREEN)]
    near = {k: round(min(de(rgb[k], c) for c in lights), 1) for k in range(10)}
    assert min(near.values()) >= 23.0, near
    bg = lum((33, 33, 33))
    low = [k for k in range(10) if (lum(rgb[k]) + 0.05) / (bg + 0.05) < 3.0]
    assert low == [], low
    from spn_viz.debugger.drawables import WHY_RGB

    assert min(de(WHY_RGB["highlight"], c) for c in rgb) >= 20.0
    # the crosswalks: 30 or more from every light's colour (their pale yellow was 13.5 from
    # the yellow light's), 12 or more from every plan, role, agent kind and map colour
    walk = look.MAP_RGB[PolylineKind.CROSSWALK]
    assert min(de(walk, c) for c in lights) >= 30.0
    rest = [*rgb, *roles, look.ROLE_RGB["selected_plan"], *look.KIND_RGB.values()]
    rest += [c for k, c in look.MAP_RGB.items() if k != PolylineKind.CROSSWALK]
    assert min(de(walk, c) for c in rest) >= 12.0


def test_alpha_window_matches_a_brute_force_sweep(frames):
    s, preds = frames
    for p in preds:
        for alpha in (0.0, 0.01, 0.05, 0.2):
            q = apply_policy(f"mincostcc:{alpha}", s, p)
            lo, hi, below, above = look.alpha_window(q, alpha)
            assert lo <= alpha <= hi

            def pick(a, q=q):
                return int(np.argmin(-q.plan_probs - a * q.first_collision_step))

            grid = np.linspace(lo, min(hi, lo + 1.0), 50)[1:-1]
            assert all(pick(a) == q.selected for a in grid if a > 0)
            if below >= 0:
                assert pick(lo * 0.999) == below != q.selected
            if np.isfinite(hi):
                assert pick(hi * 1.001 + 1e-9) == above != q.selected


def test_cost_split_adds_up_to_the_policy_cost(frames):
    s, preds = frames
    q = apply_policy("mincostcc:0.05", s, preds[3])
    np.testing.assert_allclose(look.cost_split(q, 0.05).sum(1), q.costs)


def test_prediction_filter_and_light_bars(frames):
    s, preds = frames
    p = preds[0]
    assert len(look.predictions_look(p).prob) == p.agent_probs.size
    best = look.predictions_look(p, "most probable")
    assert len(best.prob) == len(p.agent_ids) and np.unique(best.agent_id).size == len(p.agent_ids)
    assert (look.predictions_look(p, floor=0.3).prob >= 0.3).all()
    sig = scene(0)  # the signalised intersection
    bars, rgb = look.light_bars(sig, 50)
    assert len(bars) == len(sig.lights.lane_ids) > 0
    states = {LightState(int(v)) for v in sig.lights.state[:, 50]}
    assert {tuple(c) for c in rgb} <= {look.LIGHT_RGB[x] for x in states}


def test_st_curves_are_distance_along_each_plan(frames):
    s, preds = frames
    p = preds[2]
    c = look.st_curves(p, s.sdv.xy[0, 28], s.dt)
    assert c["s"].shape == (p.num_plans, 46) and (np.diff(c["s"], axis=1) >= 0).all()
    assert c["t"][-1] == pytest.approx(4.5)


def test_quaternions_agree_between_orders():
    yaw = np.array([0.0, 0.5, -2.0])
    w, x = look.quat_wxyz(yaw), look.quat_xyzw(yaw)
    np.testing.assert_allclose(w[:, [1, 2, 3, 0]], x)
    np.testing.assert_allclose(2 * np.arctan2(w[:, 3], w[:, 0]), yaw, atol=1e-6)


def test_ghost_offset_is_in_the_sdvs_frame():
    # the SDV at the origin heading north (+y); the ghost 10 m north and 2 m west: ahead, left
    sdv = np.array([0.0, 0.0, np.pi / 2, 8.0, 0.0])
    ghost = np.array([-2.0, 10.0, np.pi / 2, 11.0, 0.0])
    ahead, left, dv = look.ghost_offset(sdv, ghost)
    assert (ahead, left, dv) == pytest.approx((10.0, 2.0, 3.0))
    # swapped: behind and to the right, slower
    ahead, left, dv = look.ghost_offset(ghost, sdv)
    assert (ahead, left, dv) == pytest.approx((-10.0, -2.0, -3.0))


def test_a_collision_is_marked_where_the_boxes_meet():
    """The marker lies inside the overlap of the two boxes (shapely the oracle), for random
    rotated pairs, computed for all pairs at once; apart, midway between the centres."""
    from shapely import Point, Polygon

    from spn_viz.look import contact_point, contact_points

    rng = np.random.default_rng(0)
    a = np.c_[
        rng.normal(0, 1, (300, 2)), rng.uniform(-np.pi, np.pi, 300), rng.uniform(2, 5, (300, 2))
    ]
    b = np.c_[a[:, :2] + rng.normal(0, 1.2, (300, 2)), rng.uniform(-np.pi, np.pi, 300),
              rng.uniform(0.5, 5, (300, 2))]  # fmt: skip
    got = contact_points(a, b)
    overlapping = 0
    for k in range(300):
        pa, pb = (Polygon(look.box_corners(x.reshape(1, 5))[0]) for x in (a[k], b[k]))
        inter = pa.intersection(pb)
        if inter.area > 1e-9:
            overlapping += 1
            assert inter.buffer(1e-7).contains(Point(got[k])), k
            assert np.allclose(contact_point(a[k], b[k]), got[k])
        elif not pa.intersects(pb):
            assert np.allclose(got[k], (a[k, :2] + b[k, :2]) / 2)
    assert overlapping > 150
    # axis-aligned: inside the overlap x in [1, 2], y in [-1, 1]
    got = contact_point(np.array([0, 0, 0, 4, 2.0]), np.array([3, 0.5, 0, 4, 3.0]))
    assert 1 < got[0] < 2 and -1 < got[1] < 1


def test_a_collision_is_named_by_what_when_and_where_on_the_sdv():
    from spn_viz.look import Collision, collision_text, contact_side

    sdv = np.array([0.0, 0.0, np.pi / 2, 4.0, 2.0])  # heading +y: front is +y, left is -x
    assert contact_side(sdv, [0.0, 1.9]) == "front"
    assert contact_side(sdv, [0.2, -1.9]) == "rear"
    assert contact_side(sdv, [-0.95, 0.5]) == "left side"
    assert contact_side(sdv, [0.95, -0.5]) == "right side"
    sc = scene(7)
    aid = int(sc.agents.ids[0])
    kind = look.AgentKind(int(sc.agents.kind[0])).name.lower()
    agent = np.array([0.0, 4.5, np.pi / 2, 4.0, 2.0])  # just ahead: the SDV's front meets it
    c = Collision(plan=2, step=41, agent_id=aid, sdv_box=sdv, agent_box=agent + [0, -0.1, 0, 0, 0])
    assert collision_text(sc, c, 0.1) == f"agent {aid} ({kind}) at 4.2 s, front"


@pytest.fixture(scope="module")
def at_a_light():
    """A signalised intersection, the pretrained network's prediction at frame 20, and the
    stop line of the light its log drives through first (its index in `stop_lines`)."""
    from core.rules import crossings, stop_lines

    s = scene(3_000_000, "signalised_intersection")
    lines = stop_lines(s)
    k, j = crossings(lines, s.sdv.xy[0])
    assert len(k), "the log crosses no stop line"
    (pred,) = Planner.from_pretrained("mincostcc").plan_frames(s, [20])
    return s, pred, lines, int(j[0])


def _resting(s, pred, lines, j, gap, speed=0.0, k=0):
    """`pred` with plan k ending at rest, along line j's lane, its front `gap` m behind it."""
    u = lines.directions[j]
    end = lines.points[j] - (gap + s.sdv.size[0, 0] / 2) * u
    xy, yaw, v = pred.plans_xy.copy(), pred.plans_yaw.copy(), pred.plans_speed.copy()
    xy[k] = end - np.linspace(10, 0, xy.shape[1])[:, None] * u
    yaw[k] = np.arctan2(u[1], u[0])
    v[k, -1] = speed
    return pred.replace(plans_xy=xy, plans_yaw=yaw, plans_speed=v)


def _lit(s, lines, j, state):
    """`s` with line j's light in `state` at every frame and no agents there."""
    import dataclasses

    st = s.lights.state.copy()
    st[lines.rows[j]] = state
    ag = dataclasses.replace(s.agents, valid=np.zeros_like(s.agents.valid))
    return s.replace(lights=dataclasses.replace(s.lights, state=st), agents=ag)


def test_a_plan_at_rest_before_a_stop_line_holds_there_in_its_lights_state(at_a_light):
    s, pred, lines, j = at_a_light
    for state, name in (
        (LightState.RED, "the red light"),
        (LightState.YELLOW, "the yellow light"),
        (LightState.GREEN, "the green light"),  # a wait the light does not ask for: said
        (LightState.UNKNOWN, "a light of unknown state"),
    ):
        lit = _lit(s, lines, j, state)
        text = look.hold_text(lit, _resting(lit, pred, lines, j, 2.3), 0)
        assert text == f", holds 2.3 m before {name}"
        assert look.hold_text(lit, _resting(lit, pred, lines, j, 2.3), 1) == ""  # another plan
    red = _lit(s, lines, j, LightState.RED)
    assert look.hold_text(red, _resting(red, pred, lines, j, 0.2), 0).startswith(", holds 0.2")


def test_no_hold_moving_too_far_past_the_line_facing_away_or_behind_a_waiting_car(at_a_light):
    import dataclasses

    s, pred, lines, j = at_a_light
    red = _lit(s, lines, j, LightState.RED)
    assert look.hold_text(red, _resting(red, pred, lines, j, 2, speed=3.0), 0) == ""  # moving
    assert look.hold_text(red, _resting(red, pred, lines, j, look.HOLD_REACH_M + 1), 0) == ""
    assert look.hold_text(red, _resting(red, pred, lines, j, -1.0), 0) == ""  # over the line
    back = _resting(red, pred, lines, j, 2)
    yaw = back.plans_yaw.copy()
    yaw[0] += np.pi  # the same place, facing away from the line: not its lane's way
    assert look.hold_text(red, back.replace(plans_yaw=yaw), 0) == ""
    # a car standing between the SDV's front and the line: the plan waits behind it
    ag = red.agents
    xy, valid = ag.xy.copy(), ag.valid.copy()
    xy[0, :] = lines.points[j] - 2.0 * lines.directions[j]
    valid[0, :] = True
    queued = red.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))
    assert look.hold_text(queued, _resting(queued, pred, lines, j, 6.0), 0) == ""
    # one past the line, in the junction, does not stand between
    xy[0, :] = lines.points[j] + 3.0 * lines.directions[j]
    past = red.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))
    assert look.hold_text(past, _resting(past, pred, lines, j, 6.0), 0).startswith(", holds 6.0")


def test_a_plan_through_a_red_line_runs_it_when_its_front_crosses(at_a_light):
    s, pred, lines, j = at_a_light
    u, half = lines.directions[j], s.sdv.size[0, 0] / 2
    xy, yaw = pred.plans_xy.copy(), pred.plans_yaw.copy()
    lon = np.linspace(-12.05, 10.0, xy.shape[1])  # the front's place along the lane, steps 1..45
    xy[0] = lines.points[j] + (lon - half)[:, None] * u
    yaw[0] = np.arctan2(u[1], u[0])
    through = pred.replace(plans_xy=xy, plans_yaw=yaw)
    first = int(np.argmax(lon >= 0))  # the first step (0-based) on or past the line
    for state in LightState:
        t = look.red_crossing_s(_lit(s, lines, j, state), through, 0)
        assert t == (pytest.approx((first + 1) * s.dt) if state == LightState.RED else None)
    yaw[0] += np.pi / 3  # the same front path, 60 degrees off the lane's heading
    xy[0] = lines.points[j] + lon[:, None] * u - half * np.c_[np.cos(yaw[0]), np.sin(yaw[0])]
    askew = pred.replace(plans_xy=xy, plans_yaw=yaw)
    assert look.red_crossing_s(_lit(s, lines, j, LightState.RED), askew, 0) is None


def test_the_plans_table_has_a_light_column_where_the_scene_has_stop_lines(at_a_light, frames):
    from spn_viz.debugger.panels.plans import plans_table

    s, pred, lines, j = at_a_light
    red = _lit(s, lines, j, LightState.RED)
    lon = np.linspace(-12.05, 10.0, pred.plans_xy.shape[1])
    xy, yaw = pred.plans_xy.copy(), pred.plans_yaw.copy()
    xy[0] = lines.points[j] + (lon - s.sdv.size[0, 0] / 2)[:, None] * lines.directions[j]
    yaw[0] = np.arctan2(lines.directions[j, 1], lines.directions[j, 0])
    through = pred.replace(plans_xy=xy, plans_yaw=yaw)
    html = plans_table(red, through, {})
    assert "<th align=left>light</th>" in html
    t = look.red_crossing_s(red, through, 0)
    assert (
        html.count("runs red at")
        == sum(look.red_crossing_s(red, through, k) is not None for k in range(through.num_plans))
        and f"runs red at {t:.1f} s" in html
    )
    curved, preds = frames  # synth:7, no lights
    assert not look.has_stop_lines(curved)
    assert "light</th>" not in plans_table(curved, preds[0], {})
