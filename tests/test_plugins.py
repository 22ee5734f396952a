"""Planners other than SafePathNet: the seam's contract, the IDM baseline, plug-ins named by
`--planner`, and every front end driven by them (eval, record, the debugger in Chromium)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from core.errors import PlannerError
from core.idm import IdmPlanner, route_path
from core.planning import MultiPlanPlanner, PlannerBase, prediction_from_plans
from core.plugins import installed_planners, load_planner, planner_label
from core.prediction import FramePrediction
from core.scene import LightState
from core.sim import simulate, simulate_policies
from tests.conftest import scene
from tests.test_ui import needs_browser

EXAMPLE = str(Path(__file__).parent.parent / "examples" / "five_speeds.py") + ":make"


# --- loading by name ------------------------------------------------------------------


def test_every_form_of_a_planner_source_loads():
    assert installed_planners()["idm"] == "core.idm:idm_planner"  # the entry point
    idm = load_planner("idm", "mincostcc")
    assert isinstance(idm, IdmPlanner) and str(idm.policy).startswith("mincostcc")
    assert isinstance(load_planner("core.idm:idm_planner"), IdmPlanner)  # module:factory
    ex = load_planner(EXAMPLE, "mincost")  # file.py:factory
    assert ex.name == "five speeds" and ex.num_plans == 5 and str(ex.policy) == "mincost"
    assert isinstance(ex, MultiPlanPlanner)
    spn = load_planner("pretrained")
    assert spn.name.startswith("SafePathNet") and isinstance(spn, MultiPlanPlanner)
    assert [planner_label(s) for s in (None, "idm", EXAMPLE, "runs/v5.safetensors")] == [
        "pretrained", "idm", "make", "v5",
    ]  # fmt: skip


@pytest.mark.parametrize(
    "source, says",
    [
        ("nosuch", "known: idm"),
        ("no_such_module:make", "importing no_such_module failed"),
        ("core.idm:nope", "has no 'nope'"),
        ("core.idm:IdmConfig", "is not a planner (missing: name"),
        ("/no/such/file.py:make", "no file"),
        ("examples/five_speeds.py", "name its factory too"),
    ],
)
def test_a_source_that_names_no_planner_says_why_in_one_line(source, says):
    with pytest.raises(PlannerError) as e:
        load_planner(source)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_a_factory_that_raises_and_a_broken_prediction_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text(
        "from core.planning import PlannerBase\n"
        "def boom():\n    raise RuntimeError('no GPU')\n"
        "class Short(PlannerBase):\n    name, num_plans = 'short', 3\n"
        "    def predict_frame(self, scene, frame, sdv, speeds):\n"
        "        from core.planning import prediction_from_plans\n        import numpy as np\n"
        "        return prediction_from_plans(frame, sdv, np.zeros((3, 10, 2)), np.ones(3) / 3, 0.1)\n"
        "def short():\n    return Short()\n"
    )
    with pytest.raises(PlannerError, match="the factory failed: RuntimeError: no GPU"):
        load_planner(f"{bad}:boom")
    planner = load_planner(f"{bad}:short")
    with pytest.raises(PlannerError, match=r"short at frame 10: plans_xy has shape \(3, 10, 2\)"):
        simulate(scene(0), planner, "closed_loop", start=10, end=12)


# --- the contract's helpers ---------------------------------------------------------------


def test_prediction_from_plans_derives_heading_speed_and_acceleration():
    sdv = np.array([0.0, 0.0, 0.3, 5.0, 0.0])
    t = np.arange(1, 46) * 0.1
    straight = np.stack([np.cos(0.5) * 5 * t, np.sin(0.5) * 5 * t], -1)  # 5 m/s at 0.5 rad
    stand = np.zeros((45, 2))  # standing still where the SDV is
    p = prediction_from_plans(10, sdv, np.stack([straight, stand]), np.array([0.7, 0.3]), 0.1)
    np.testing.assert_allclose(p.plans_yaw[0], 0.5, atol=1e-9)
    np.testing.assert_allclose(p.plans_speed[0], 5.0, atol=1e-9)
    np.testing.assert_allclose(p.plans_accel[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(p.plans_yaw[1], 0.3)  # a standing plan keeps the SDV's heading
    assert p.plans_accel[1, 0] == pytest.approx(-50.0) and p.plans_speed[1].max() == 0
    assert p.agent_ids.shape == (0,) and p.agent_xy.shape == (0, 1, 30, 2)


# --- the IDM baseline ---------------------------------------------------------------------


def test_idm_nominal_plan_keeps_to_the_route_from_where_the_sdv_is():
    s = scene(7, "curved_road")
    planner = IdmPlanner("mincost")
    for f in (10, 60, 120):
        p = planner.plan(s, f)
        sdv = s.sdv.xy[0, f]
        assert np.linalg.norm(p.plans_xy[0, 0] - sdv) < 2.0  # starts where the SDV is
        path = route_path(s, np.r_[sdv, s.sdv.yaw[0, f], s.sdv.speed[0, f], 0.0])
        d = np.linalg.norm(p.plans_xy[0][:, None] - path[None], axis=-1).min(1)
        assert d.max() < 0.3  # on the route's centreline
        assert p.selected == 0 and p.plan_probs.argmax() == 0  # MinCost: plain IDM
        np.testing.assert_allclose(p.plan_probs.sum(), 1.0)


def _stopped_ahead(s, f, metres):
    """Scene `s` with its first agent parked `metres` ahead of the SDV on the route."""
    from dataclasses import replace

    sdv = np.r_[s.sdv.xy[0, f], s.sdv.yaw[0, f], s.sdv.speed[0, f], 0.0]
    path = route_path(s, sdv)
    spot = path[int(metres / 0.5)]
    ag = s.agents
    xy, vel, valid = ag.xy.copy(), ag.velocity.copy(), ag.valid.copy()
    xy[0, :], vel[0, :], valid[0, :] = spot, 0.0, True
    yaw = ag.yaw.copy()
    yaw[0, :] = sdv[2]
    return s.replace(agents=replace(ag, xy=xy, velocity=vel, valid=valid, yaw=yaw))


def test_idm_stops_behind_a_stopped_vehicle_and_at_a_red_light():
    s = _stopped_ahead(scene(2, "lead_vehicle_brakes"), 10, 40.0)
    run = simulate(s, IdmPlanner("mincost"), "closed_loop", start=10, end=150)
    gap = np.linalg.norm(run.agents_xy[0, -1] - run.sdv[-1, :2])
    assert run.sdv[-1, 3] < 0.3 and 4.0 < gap < 12.0  # stopped, a few metres behind it
    # every light red: it waits before the stop line of the light on its route
    sig = scene(0, "signalised_intersection")
    lights = sig.lights
    red = sig.replace(
        lights=type(lights)(lights.lane_ids, np.full_like(lights.state, LightState.RED))
    )
    run = simulate(red, IdmPlanner("mincost"), "closed_loop")
    sdv0 = run.sdv[0]
    path = route_path(red, sdv0)
    mp = red.map
    ends = [mp.polyline(int(np.flatnonzero(mp.lane_id == lane)[0]))[-1] for lane in lights.lane_ids]
    d = [np.linalg.norm(path - e, axis=-1).min() for e in ends]
    line = ends[int(np.argmin(d))]  # the stop line on the route
    assert min(d) < 2.0
    along = np.linalg.norm(path - line, axis=-1).argmin() * 0.5  # m from the start
    reached = np.linalg.norm(path[None] - run.sdv[:, None, :2], axis=-1).argmin(1) * 0.5
    front = reached + red.sdv.size[0, 0] / 2
    assert run.sdv[-1, 3] < 0.3 and front.max() < along  # stopped, its front before the line
    assert along - front[-1] < 8.0  # and near it


def test_idm_policies_in_lockstep_are_each_run_alone():
    s = scene(3, "cut_in")
    planners = [IdmPlanner("mincost"), None]
    planners[1] = planners[0].with_policy("mincostcc")
    assert planners[0].shares_forward(planners[1])
    together = simulate_policies(s, planners, "closed_loop", start=10, end=80)
    for p, run in zip(planners, together):
        alone = simulate(s, IdmPlanner(str(p.policy)), "closed_loop", start=10, end=80)
        np.testing.assert_array_equal(alone.sdv, run.sdv)
        assert [q.selected for q in alone.predictions] == [q.selected for q in run.predictions]


def test_attribution_of_a_planner_whose_input_is_not_known():
    """Removal attribution on IDM: the scene within SafePathNet's radii, each element taken
    out of the scene; taking out the vehicle it stops behind changes its plan's cost."""
    from core import explain
    from core.sim import run_input

    s = _stopped_ahead(scene(2, "lead_vehicle_brakes"), 10, 25.0)
    planner = IdmPlanner("mincostcc")
    run = simulate(s, planner, "closed_loop", start=10, end=20)
    inp = run_input(run, 0, planner.sdv_history)
    view = explain.input_view(planner, inp, run.predictions[0])
    assert not view.network and "not known" in view.summary()
    att = explain.attribute(planner, inp)
    agents = [k for k, e in enumerate(att.elements) if e.kind == "agent"]
    parked = next(k for k in agents if att.elements[k].ref == int(s.agents.ids[0]))
    assert {"route", "agent"} <= {e.kind for e in att.elements}
    # the vehicle it stops behind is what its plan depends on most among the agents: its
    # cost does not change (a fixed prior, no collision either way) but its shape does
    moved = att.moved_m[:, att.base_selected]
    assert moved[parked] > 1.0 and moved[parked] == moved[agents].max()
    assert [k for k in att.ranked() if att.elements[k].kind == "agent"][0] == parked
    # and the same removal, as an edit of the scene, gives the same choice
    from core.edits import RemoveAgent

    (alone,) = explain.choices_with(planner, inp, [RemoveAgent(int(s.agents.ids[0]))])
    np.testing.assert_allclose(alone.costs, att.costs[parked])
    with pytest.raises(PlannerError, match="no attention"):
        explain.plan_attention(planner, inp)


# --- the front ends ------------------------------------------------------------------------


def test_eval_puts_the_baseline_and_a_plug_in_beside_safepathnet(tmp_path):
    from core.results import Report
    from spn_viz.cli import main

    out = tmp_path / "eval.json"
    args = ["eval", "--scenes", "synth:910000..910002", "--policies", "mincost,mincostcc,log",
            "--planner", "pretrained", "--planner", "idm", "--planner", EXAMPLE,
            "--json", str(out), "--report", str(tmp_path / "r.html")]  # fmt: skip
    assert main(args) == 0
    rep = Report.read(out)
    assert set(rep.policies) == {
        "log",
        *(f"{lb}/{p}" for lb in ("pretrained", "idm", "make") for p in ("mincost", "mincostcc")),
    }
    html = (tmp_path / "r.html").read_text()
    assert "planners: " in html and "planner idm" in html


def test_record_names_the_planner(tmp_path):
    from spn_viz.cli import main

    out = tmp_path / "idm.rrd"
    assert main(["record", "--scene", "synth:5", "--planner", "idm", "--out", str(out)]) == 0
    text = out.read_bytes()
    assert b"planner IDM (idm)" in text
    assert main(["record", "--scene", "synth:5", "--planner", "nosuch", "--out", str(out)]) == 1


@needs_browser
@pytest.mark.parametrize(
    "source, name, plans", [(EXAMPLE, "five speeds", 5), ("idm", "IDM", 9)], ids=["plug-in", "idm"]
)
def test_serve_drives_a_plug_in_in_the_browser(browser, tmp_path, source, name, plans):
    """`spn-viz serve --planner SOURCE` as a user runs it: the page shows the planner's
    plans as experts, and the Why tab attributes its choice and says it has no attention."""
    from tests.test_ui import VIEW, serve_cli, wait_for

    port = 8808 if plans == 5 else 8810
    with serve_cli(["--scene", "synth:2", "--planner", source], port, tmp_path):
        page = browser.new_page(viewport=VIEW)
        page.goto(f"http://127.0.0.1:{port}")
        page.wait_for_selector("text=Frame", timeout=60000)
        page.get_by_role("tab", name="Plans").click()
        last = f"expert {plans - 1}"
        wait_for(lambda: page.get_by_text(last, exact=True).count() >= 1, 60, f"{plans} experts")
        assert page.get_by_text(f"expert {plans}", exact=True).count() == 0
        page.get_by_role("tab", name="Why").click()
        wait_for(lambda: page.get_by_text(f"{name} has none to read").count() >= 1, 90, "why")
        assert page.get_by_text("this planner's own input is not known", exact=False).count() >= 1
        time.sleep(0.5)
        page.screenshot(path=str(tmp_path / f"why-{plans}.png"))
        page.close()


def test_planner_base_gives_a_prediction_half_its_policies():
    class Still(PlannerBase):
        name, num_plans = "still", 2

        def predict_frame(self, scene, frame, sdv, speeds):
            plans = np.broadcast_to(sdv[:2], (2, 45, 2)).copy()
            return prediction_from_plans(frame, sdv, plans, np.array([0.9, 0.1]), 0.1)

    p = Still("fixed:1")
    got = p.plan_frames(scene(0), [10, 11])
    assert [g.selected for g in got] == [1, 1] and isinstance(got[0], FramePrediction)
    q = p.with_policy("mincost")
    assert q.shares_forward(p) and q.plan(scene(0), 10).selected == 0 and str(p.policy) == "fixed:1"


def test_the_compare_ghost_and_batch_recording_take_planners(tmp_path):
    import json

    from spn_viz.cli import main
    from spn_viz.debugger import serve

    a = serve({"s": "synth:3"}, None, port=8809, block=False, ghosts={"idm": "idm"})
    try:
        assert isinstance(a.shared.planner_for("mincostcc", "idm"), IdmPlanner)
        assert a.shared.planner_for("mincost").name.startswith("SafePathNet")
    finally:
        a.server.stop()
    out = tmp_path / "recs"
    args = [
        "record",
        "--scenes",
        "synth:0..2",
        "--planner",
        "idm",
        "--out-dir",
        str(out),
        "--jobs",
        "2",
    ]
    assert main(args) == 0
    index = json.loads((out / "index.json").read_text())
    assert len(index["recordings"] if isinstance(index, dict) else index) == 2
    assert all(b"planner IDM (idm)" in p.read_bytes() for p in out.glob("*.rrd"))
