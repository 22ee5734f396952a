"""The viser debugger, tested the way a person uses it: in Debian's Chromium (software WebGL),
through its own controls (the slider's keys, buttons, tabs, dropdowns, the what-if gizmo
dragged with the mouse). Each page is its own session; assertions read that session's
state on the server."""

from __future__ import annotations

import contextlib
import os
import time
import weakref

import numpy as np
import pytest
import viser

from core.scene import AgentKind, PolylineKind
from spn_viz.debugger import scenes_from, serve
from tests.conftest import CHROMIUM, delta_e

needs_browser = pytest.mark.skipif(
    not os.path.exists(CHROMIUM), reason="Debian's chromium is not installed (.ci/run installs it)"
)
SCENES = {"curved": "synth:7", "stop": "synth:1", "signal": "synth:0"}
VIEW = {"width": 1600, "height": 1000}


OPENED: list = []  # (app, weak ref to its session) of every tab opened, for a failed wait
NOTICES: list[str] = []  # every notification a session showed, in order


@pytest.fixture(scope="module", autouse=True)
def _notices():
    """Record what each session shows as a notification (an error in a spawned thread
    reaches the user only there), for a failed wait's report."""
    from spn_viz.debugger.session import Session

    shown = Session.notify

    def notify(self, text, color="red"):
        NOTICES.append(f"[{self.client.client_id}] {text}")
        shown(self, text, color)

    Session.notify = notify
    yield
    Session.notify = shown


def _report() -> str:
    """What the server held when a wait failed: the tabs opened, whether their sessions are
    still connected, what they show; the last notifications; the threads of spn-viz busy."""
    import sys
    import traceback

    lines = []
    for a, ref in OPENED[-3:]:
        s = ref()
        if s is None:
            continue
        st = s.state
        lines.append(
            f"session {s.client.client_id}: alive {s.alive}, connected "
            f"{s.client.client_id in a.sessions}, generation {st.generation}, frame {st.frame}, "
            f"run {None if st.run is None else (st.run.scene.id, st.run.policy)}, "
            f"sessions now {sorted(a.sessions)}"
        )
    lines += ["notifications: " + " | ".join(NOTICES[-8:])]
    for tid, frame in sys._current_frames().items():
        stack = traceback.extract_stack(frame)
        if any("spn_viz" in f.filename or "/core/" in f.filename for f in stack):
            lines.append(f"thread {tid}:\n" + "".join(traceback.format_list(stack[-8:])))
    return "\n".join(lines)


def wait_for(cond, timeout=30.0, what="condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.05)
    raise AssertionError(f"{what} not met in {timeout} s\n{_report()}")


@pytest.fixture(scope="module")
def app():
    a = serve(SCENES, None, port=8801, block=False)
    yield a
    a.server.stop()


def open_page(app, browser, query: str = ""):
    """A new tab on the debugger (opened by a link's `query`, if given) and its session,
    once its first run is drawn."""
    before = set(app.sessions)
    page = browser.new_page(viewport=VIEW)
    page.goto(f"http://127.0.0.1:{app.server.get_port()}" + (f"/?{query}" if query else ""))
    wait_for(lambda: set(app.sessions) - before, what="a session for the new tab")
    (cid,) = set(app.sessions) - before
    s = app.sessions[cid]
    OPENED.append((app, weakref.ref(s)))
    wait_for(lambda: s.state.run is not None and s.last_update_ms > 0, 90, "the first run")
    page.wait_for_selector("text=Frame", timeout=30000)
    time.sleep(1.0)
    return page, s


def tab(page, name):
    page.get_by_role("tab", name=name).click()
    time.sleep(0.3)


def test_binds_loopback(app):
    assert app.server.get_host() == "127.0.0.1"


def test_scenes_from_a_folder(tmp_path):
    from core.scene_log import write_scene
    from tests.conftest import scene

    write_scene(scene(3), tmp_path / "a.mcap")
    got = scenes_from(["synth:9", "synth:27?family=cut_in", "scenarionet:/x/y/s.pkl"], tmp_path)
    assert got == {
        "synth:9 (stop_intersection)": "synth:9",
        "synth:27 (cut_in)": "synth:27?family=cut_in",
        "s.pkl (scenarionet)": "scenarionet:/x/y/s.pkl",
        "a.mcap": str(tmp_path / "a.mcap"),
    }


@needs_browser
def test_default_view_is_top_down_on_the_first_frame(app, browser):
    page, s = open_page(app, browser)
    run = s.state.run
    assert s.state.label == "curved" and s.state.frame == int(run.frames[0])
    cam = s.client.camera

    def top_down():
        pos, at = np.array(cam.position), np.array(cam.look_at)
        return pos[2] > 20 and np.linalg.norm(pos[:2] - at[:2]) < 0.05  # straight down

    wait_for(top_down, 30, "the camera looking straight down")  # the browser reports it back
    at = np.array(cam.look_at)
    sdv = s.renderer.to_scene(run.sdv[0, :2])
    yaw = run.sdv[0, 2]
    ahead = (at[:2] - sdv) @ np.array([np.cos(yaw), np.sin(yaw)])
    assert ahead > 5  # the view centre lies ahead: the SDV sits in the lower part
    page.close()


@needs_browser
def test_two_tabs_keep_their_own_frame(app, browser):
    pa, sa = open_page(app, browser)
    pb, sb = open_page(app, browser)
    fb = sb.state.frame
    slider = pa.get_by_role("slider").first
    slider.focus()
    for _ in range(6):
        pa.keyboard.press("ArrowRight")
    wait_for(lambda: sa.state.frame == fb + 6, what="tab A scrubbed")
    time.sleep(0.5)
    assert sb.state.frame == fb  # tab B did not move
    assert pb.get_by_role("slider").first.get_attribute("aria-valuenow") == str(fb)
    pa.close()
    pb.close()


@needs_browser
def test_a_frame_set_while_the_slider_is_rebuilt_lands_on_the_new_slider(app, browser):
    """A run's load rebuilds the frame slider on the loader's thread; a frame set meanwhile
    (a test, a link, the keyboard) waits for the new slider instead of writing to the
    removed one (which viser refuses with a RuntimeError)."""
    import threading

    page, s = open_page(app, browser)
    run = s.state.run
    lo, hi = int(run.frames[0]), int(run.frames[-1])
    errors, stop = [], threading.Event()

    def rebuild():
        while not stop.is_set():
            s.top._slider(lo, hi, s.state.frame, None)

    t = threading.Thread(target=rebuild)
    t.start()
    try:
        for k in range(200):
            try:
                s.set_frame(lo + k % (hi - lo))
            except RuntimeError as e:
                errors.append(e)
    finally:
        stop.set()
        t.join()
    assert not errors, errors[:1]
    s.set_frame(lo + 7)
    assert int(s.top.frame_slider.value) == lo + 7
    wait_for(lambda: s.state.frame == lo + 7, 10, "the frame set")
    page.close()


def test_keyboard_shortcuts_step_and_play(app, browser):
    page, s = open_page(app, browser)
    f0 = s.state.frame
    page.mouse.click(300, 500)  # focus the scene, not an input
    page.keyboard.press("ArrowRight")
    wait_for(lambda: s.state.frame == f0 + 1, what="→ steps one frame")
    page.keyboard.press("End")
    wait_for(lambda: s.state.frame == int(s.state.run.frames[-1]), what="End")
    page.keyboard.press("Home")
    wait_for(lambda: s.state.frame == int(s.state.run.frames[0]), what="Home")
    page.keyboard.press(" ")
    wait_for(lambda: s.state.frame > int(s.state.run.frames[0]) + 3, what="space plays")
    page.keyboard.press(" ")
    wait_for(lambda: not s.playing, what="space pauses")
    page.get_by_role("slider").first.focus()  # space plays with the frame slider focused too
    page.keyboard.press(" ")
    wait_for(lambda: s.playing, what="space plays from the slider")
    page.keyboard.press(" ")
    wait_for(lambda: not s.playing, what="space pauses from the slider")
    page.close()


@needs_browser
def test_clicking_an_event_lands_on_its_frame(app, browser):
    page, s = open_page(app, browser)
    run = s.state.run
    if not run.events:
        pytest.skip("no events in this run")
    tab(page, "Events")
    e = sorted(run.events, key=lambda e: e.start)[-1]
    who = f" agent {e.agent}" if e.agent >= 0 else ""
    page.get_by_role("button", name=f"{e.kind.replace('_', ' ')}{who} @ {e.start}").click()
    wait_for(lambda: s.state.frame == e.start, what="the event's frame")
    assert s.state.selected_agent == e.agent
    slider = page.get_by_role("slider").first
    wait_for(lambda: slider.get_attribute("aria-valuenow") == str(e.start), 10, "the slider")
    page.close()


@needs_browser
def test_switching_scenes_quickly_ends_on_the_second(app, browser):
    page, s = open_page(app, browser)

    def pick(label):
        page.get_by_role("combobox", name="Scene").click()
        page.get_by_role("option", name=label, exact=True).click()

    pick("stop")
    time.sleep(0.15)
    pick("signal")
    wait_for(lambda: s.state.run is not None and s.state.label == "signal", 120, "the second run")
    time.sleep(2.0)  # let the first scene's work finish: it must not win
    assert s.state.label == "signal" and s.state.run.scene.id.endswith("signalised_intersection")
    assert s.state.frame == int(s.state.run.frames[0])
    assert page.get_by_role("combobox", name="Scene").input_value() == "signal"
    cached = s.shared.cached_run("synth:1", "closed_loop", s.top.policy())
    assert cached is None or cached.scene.id.endswith("stop_intersection")
    page.close()


@needs_browser
def test_the_default_list_offers_the_parking_lot_and_picking_it_runs_it(browser):
    """`spn-viz demo`'s scene list: the eight families by seed, then the parking lot (a
    family outside the seed cycle), which the Scene dropdown opens."""
    from spn_viz.debugger import default_scenes

    scenes = default_scenes()
    assert list(scenes)[-1] == "synth:8 (parking_lot)"
    assert scenes["synth:8 (parking_lot)"] == "synth:8?family=parking_lot"
    a = serve(scenes, None, port=8809, block=False)
    try:
        page, s = open_page(a, browser)
        page.get_by_role("combobox", name="Scene").click()
        page.get_by_role("option", name="synth:8 (parking_lot)", exact=True).click()
        wait_for(lambda: s.state.run is not None and s.state.label == "synth:8 (parking_lot)",
                 120, "the parking lot's run")  # fmt: skip
        assert s.state.run.scene.id == "synth-000008-parking_lot"
        box = page.get_by_role("combobox", name="Scene")
        assert box.input_value() == "synth:8 (parking_lot)"
        page.close()
    finally:
        a.server.stop()


@needs_browser
def test_plots_show_data(app, browser):
    page, s = open_page(app, browser)
    tab(page, "Plots")
    plot = page.locator(".js-plotly-plot", has_text="plan probability per expert")
    wait_for(lambda: plot.count() == 1, what="the probability chart")
    traces = plot.locator(".scatterlayer .trace")
    wait_for(lambda: traces.count() == 10, what="a trace per expert")
    assert page.locator(".js-plotly-plot", has_text="SDV speed").count() == 1
    # each tick: the scene frame, and under it its time (frames, not dates)
    dt = s.state.run.scene.dt
    ticks = plot.locator(".xtick text")
    assert ticks.count() >= 3
    for t in ticks.all():
        lines = [x.strip() for x in t.locator("tspan").all_text_contents() if x.strip()]
        assert len(lines) == 2 and lines[0].isdigit(), lines
        assert lines[1] == f"{int(lines[0]) * dt:.1f} s", lines
    # the time under the frame slider follows the frame
    f = s.state.frame
    page.get_by_text(f"frame {f} · {f * dt:.1f} s").wait_for(timeout=10000)
    page.get_by_role("button", name="+1", exact=True).click()
    page.get_by_text(f"frame {f + 1} · {(f + 1) * dt:.1f} s").wait_for(timeout=10000)
    page.close()


def _to_screen(s, page, xy_scene, z=0.0):
    """Where a point of the scene (scene coordinates, `z` metres above the ground: a scalar
    or one a point) is drawn on the page, from the camera the session set (top-down, heading
    up). The camera is a perspective one: what is drawn higher sits further from the
    screen's centre (a label at 2.5 m, 230 px from the centre, 10 px further out)."""
    cam = s.client.camera
    c, p, up = np.array(cam.look_at), np.array(cam.position), np.array(cam.up_direction)
    u = up[:2] / np.linalg.norm(up[:2])
    right = np.array([u[1], -u[0]])
    h = p[2] - c[2] - np.asarray(z, np.float64)
    k = VIEW["height"] / (2 * h * np.tan(cam.fov / 2))
    rel = np.asarray(xy_scene) - c[:2]
    return VIEW["width"] / 2 + (rel @ right) * k, VIEW["height"] / 2 - (rel @ u) * k


@needs_browser
def test_whatif_drag_the_gizmo_of_an_agent(app, browser):
    page, s = open_page(app, browser)
    run = s.state.run
    s.set_frame(int(run.frames[0]) + 12)
    wait_for(lambda: s.state.frame == int(run.frames[0]) + 12)
    i = s.state.index()
    pred = run.predictions[i]
    # the agent nearest the SDV ahead of it
    ids = pred.agent_ids
    d = [
        np.linalg.norm(
            run.agents_xy[np.flatnonzero(run.scene.agents.ids == a)[0], i] - run.sdv[i, :2]
        )
        for a in ids
    ]
    aid = int(ids[int(np.argmin(d))])
    tab(page, "Agents")
    page.get_by_role("combobox", name="What-if: drag").click()
    page.get_by_role("option", name=f"{aid} · ").click()
    wait_for(lambda: s.renderer.gizmo is not None, what="the gizmo")
    a = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
    want = s.renderer.to_scene(run.agents_xy[a, i])
    assert np.linalg.norm(np.array(s.renderer.gizmo.position[:2]) - want) < 1e-6  # on the agent
    time.sleep(1.5)
    yaw = run.agents_yaw[a, i]
    axis = np.array([np.cos(yaw), np.sin(yaw)])
    x0, y0 = _to_screen(s, page, want + axis * 4.0 * 0.8)  # on the gizmo's x arrow
    x1, y1 = _to_screen(s, page, want + axis * 4.0 * 0.8 + axis * 6.0)
    before = s.state.prediction().plans_xy.copy()
    page.mouse.move(x0, y0)
    page.mouse.down()
    for t in np.linspace(0, 1, 12)[1:]:
        page.mouse.move(x0 + (x1 - x0) * t, y0 + (y1 - y0) * t)
        time.sleep(0.05)
    page.mouse.up()
    wait_for(lambda: s.state.whatif is not None, 20, "a re-prediction after the drag")
    moved = np.array(s.renderer.gizmo.position[:2]) - want
    assert np.linalg.norm(moved) > 1.0 and abs(moved @ axis) > 0.8 * np.linalg.norm(moved)
    assert not np.allclose(s.state.prediction().plans_xy, before)
    page.get_by_role("button", name="Reset what-if").click()
    wait_for(lambda: s.state.whatif is None, what="reset")
    page.close()


@needs_browser
def test_collision_inspector_draws_the_checked_boxes(app, browser):
    from core.policy import checked_agent_boxes, plan_boxes

    page, s = open_page(app, browser)
    run = s.state.run
    hit = [(i, p) for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()]
    if not hit:
        pytest.skip("no predicted collision in this run")
    i, p = max(
        hit, key=lambda ip: ip[1].first_collision_step[ip[1].first_collision_step < 45].max()
    )
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]))
    k = int(
        np.flatnonzero(p.first_collision_step < 45)[
            np.argmax(p.first_collision_step[p.first_collision_step < 45])
        ]
    )
    tab(page, "Inspect")
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k), exact=True).click()
    step = int(p.first_collision_step[k])
    wait_for(lambda: int(s.inspect.step.value) == step + 1, what="the step of the first collision")
    time.sleep(0.8)
    from spn_viz.look import box_corners

    seg = np.array(s.renderer.overlays.points)[:, 0, :2]  # segment starts
    j = int(np.flatnonzero(p.agent_ids == p.colliding_agent[k])[0])
    for box in (plan_boxes(run.scene, p)[k, step], checked_agent_boxes(run.scene, p)[j, step]):
        want = s.renderer.to_scene(box_corners(box))  # (4, 2): the outline's 4 segments
        found = [i for i in range(len(seg) - 3) if np.allclose(seg[i : i + 4], want, atol=1e-3)]
        assert found, "the box the check used is not outlined"
    assert "first collision at step" in s.inspect.md.content
    page.close()


@needs_browser
def test_the_red_lights_policy_walls_the_stop_line_and_the_inspector_outlines_it(app, browser):
    """Policy "MinCostCC + red lights" at the signalised intersection: the run is driven by
    `mincostcc-lights`, and a plan that would run the red collides with the light's wall;
    the Inspect tab names the light and outlines the wall as the check saw it."""
    from core.policy import checked_boxes, plan_boxes, stop_line_index
    from spn_viz.look import box_corners

    page, s = open_page(app, browser, "scene=synth%3A0")
    page.get_by_role("combobox", name="Policy").click()
    page.get_by_role("option", name="MinCostCC + red lights", exact=True).click()
    wait_for(lambda: s.top.policy_dd.value == "MinCostCC + red lights", what="the policy chosen")
    page.get_by_role("button", name="Run").click()
    wait_for(
        lambda: s.state.run is not None and s.state.run.policy.startswith("mincostcc-lights"),
        240,
        "the run under the red lights' walls",
    )
    run = s.state.run
    walled = [
        (i, int(k))
        for i, p in enumerate(run.predictions)
        for k in np.flatnonzero(p.colliding_agent <= -1_000_000_000)
    ]
    assert walled, "some of the shipped model's plans run the red at synth:0 (v19 frames 12-150)"
    i, k = walled[len(walled) // 2]
    p = run.predictions[i]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]))
    tab(page, "Inspect")
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k), exact=True).click()
    step = int(p.first_collision_step[k])
    wait_for(lambda: int(s.inspect.step.value) == step + 1, what="the step the plan hits the wall")
    line = stop_line_index(int(p.colliding_agent[k]))
    page.get_by_text(f"with the red light at stop line {line}").wait_for(timeout=10000)
    time.sleep(0.8)
    seg = np.array(s.renderer.overlays.points)[:, 0, :2]  # segment starts
    boxes, ids = checked_boxes(run.scene, p)
    wall = boxes[int(np.flatnonzero(ids == p.colliding_agent[k])[0]), step]
    for box in (plan_boxes(run.scene, p)[k, step], wall):
        want = s.renderer.to_scene(box_corners(box))  # (4, 2): the outline's 4 segments
        found = [i for i in range(len(seg) - 3) if np.allclose(seg[i : i + 4], want, atol=1e-3)]
        assert found, "the box the check used is not outlined"
    page.close()


@needs_browser
def test_the_scene_labels_the_chosen_plan_at_its_end(app, browser):
    """In the 3D view, a label at the end of the chosen plan says which plan, its
    probability and whether it is predicted to collide; it follows the frame (+1)."""
    page, s = open_page(app, browser)
    run = s.state.run

    def label_of(i):
        p = run.predictions[i]
        k = p.selected
        return f"chosen: plan {k}, p {p.plan_probs[k]:.2f}", s.renderer.to_scene(p.plans_xy[k, -1])

    def shown():
        return [(lab.text, lab.position) for lab in s.renderer.labels if lab.visible]

    def matches(i):
        text, xy = label_of(i)
        return any(t.startswith(text) and np.allclose(pos[:2], xy, atol=1e-3) for t, pos in shown())

    i = s.state.index()
    wait_for(lambda: matches(i), what="the chosen plan's label")
    page.get_by_role("button", name="+1", exact=True).click()
    wait_for(lambda: s.state.index() == i + 1 and matches(i + 1), what="the label follows")
    page.close()


@needs_browser
def test_the_chosen_plans_label_says_where_it_holds_before_a_light(app, browser):
    """At the signalised intersection the chosen plan comes to rest before the SDV's stop
    line on red: its label on the canvas, and the Plans tab, say how far before it and in
    which light, and the Plans table which plans would run the red (opened by a link at
    frame 140); the label follows the frame to the end
    (the slider's End key): v19 has gone by then and holds before no light (v17 still waited
    there on green and said so)."""
    from spn_viz import look

    page, s = open_page(app, browser, "scene=synth%3A0&frame=140")
    wait_for(lambda: s.state.frame == 140 and s.rendered[0] == 140, 90, "frame 140")
    run = s.state.run

    def chosen_label():
        texts = [lab.text for lab in s.renderer.labels if lab.visible]
        return next((t for t in texts if t.startswith("chosen: plan")), "")

    def expected():
        p = run.predictions[s.state.index()]
        return look.hold_text(run.scene, p, p.selected)

    red = expected()
    assert red.startswith(", holds ") and red.endswith(" before the red light"), red
    wait_for(lambda: chosen_label().endswith(red), what="the red light in the label")
    page.get_by_text(red[2:]).wait_for(timeout=10000)  # the Plans tab, in words
    # the Plans table's light column: the plans that would run the red, and when
    p = run.predictions[s.state.index()]
    runs = [look.red_crossing_s(run.scene, p, k) for k in range(p.num_plans)]
    cells = sorted(f"runs red at {t:.1f} s" for t in runs if t is not None)
    shown = page.get_by_text("runs red at ")
    wait_for(lambda: shown.count() == len(cells), what="one light cell per plan running red")
    assert sorted(shown.all_inner_texts()) == cells
    page.get_by_role("slider").first.focus()
    page.keyboard.press("End")
    wait_for(lambda: s.state.frame == int(run.frames[-1]), what="the last frame")
    end = expected()
    want = (lambda t: t.endswith(end)) if end else (lambda t: t and "holds" not in t)
    wait_for(lambda: want(chosen_label()), what=f"the label at the end ({end or 'no hold'})")
    page.close()


@needs_browser
def test_inspector_step_follows_the_collision_until_the_user_moves_it(app, browser):
    """Choose a plan in the Inspect tab: its step sits at the plan's first collision and
    stays on it as the frame steps on (+1); move the step and it holds across frames; choose
    the plan again and it follows again."""
    page, s = open_page(app, browser)
    run = s.state.run
    n = len(run.predictions)
    # a plan that collides at two frames in a row, at steps apart
    pick = [
        (i, k)
        for i in range(n - 1)
        for k in range(10)
        if 0 < run.predictions[i].first_collision_step[k] < 44
        and 0 < run.predictions[i + 1].first_collision_step[k] < 44
        and run.predictions[i + 1].first_collision_step[k]
        - run.predictions[i].first_collision_step[k]
        not in (0, 1)  # so that the step held (one less than frame i + 1's) is not frame i's
    ]
    if not pick:
        pytest.skip("no plan collides at two frames in a row here")
    i, k = pick[0]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]))
    tab(page, "Inspect")
    other = (k + 1) % 10  # choose another plan first, so that choosing k is a change
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(other), exact=True).click()
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k), exact=True).click()
    first = lambda j: int(run.predictions[j].first_collision_step[k]) + 1  # noqa: E731
    wait_for(lambda: int(s.inspect.step.value) == first(i), what="the plan's collision step")
    page.get_by_role("button", name="+1", exact=True).click()
    wait_for(lambda: s.state.frame == int(run.frames[i + 1]), what="one frame on")
    wait_for(lambda: int(s.inspect.step.value) == first(i + 1), what="the step follows")
    assert "follows the first collision" in s.inspect.md.content
    # the user moves the step (the slider, by keyboard) once the page shows it at the
    # collision (the server's value is set before its message reaches the page; a key
    # press on the page's older value would move from there): it holds as the frame moves
    step = page.locator('[role="slider"][aria-valuemax="45"]').first
    wait_for(
        lambda: step.get_attribute("aria-valuenow") == str(first(i + 1)),
        what="the page shows the step",
    )
    step.focus()
    page.keyboard.press("ArrowLeft")
    wait_for(lambda: not s.inspect.follow, what="the step moved by the user")
    wait_for(lambda: int(s.inspect.step.value) == first(i + 1) - 1, what="one step back")
    time.sleep(0.5)
    held = int(s.inspect.step.value)
    page.get_by_role("button", name="-1", exact=True).click()
    wait_for(lambda: s.state.frame == int(run.frames[i]), what="one frame back")
    time.sleep(0.5)
    assert int(s.inspect.step.value) == held
    wait_for(lambda: "the step holds" in s.inspect.md.content, what="the inspector says so")
    # choosing the plan again follows its collision again
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(other), exact=True).click()
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k), exact=True).click()
    wait_for(lambda: int(s.inspect.step.value) == first(i) and s.inspect.follow, what="again")
    page.close()


@needs_browser
def test_check_margin_typed_in_the_controls_reruns_with_a_wider_check(app, browser):
    """Type a check margin in the Scene-and-run controls and press Run: the run is
    MinCostCC with that margin, and from the same first state every plan's first predicted
    collision comes no later than under the exact check (a grown box overlaps sooner)."""
    page, s = open_page(app, browser)
    before = s.state.run
    assert before.policy == "mincostcc:0.05:0.1"
    box = page.get_by_label("Check margin (m)")
    box.fill("0.3")
    box.press("Enter")
    page.get_by_role("button", name="Run").click()
    wait_for(lambda: s.state.run is not before and s.state.run.policy == "mincostcc:0.05:0.3", 120,
             "the run with a 0.3 m margin")  # fmt: skip
    a, b = before.predictions[0], s.state.run.predictions[0]
    assert (b.first_collision_step <= a.first_collision_step).all()
    page.close()


PANEL_X = 1190  # the control panel covers the canvas right of this (at VIEW's width)


def screenshot(page) -> np.ndarray:
    """The page as Chromium shows it: (H, W, 3) int RGB."""
    import io

    from PIL import Image

    return np.array(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)


def box_tops(s) -> dict[int, float]:
    """Each drawn agent's box top (metres up) as the page was last sent it: where the
    camera above sees the box, and where a click lands on it."""
    sent = s.renderer._sent[id(s.renderer.boxes)]
    tops = sent["batched_positions"][:, 2] + sent["batched_scales"][:, 2] / 2
    return {int(a): float(t) for a, t in zip(s.renderer._agent_ids, tops)}


def along(s, page, polyline_world: np.ndarray, px: float = 6.0, z: float = 0.0) -> np.ndarray:
    """Screen points every `px` pixels along a world polyline drawn `z` metres up, where the
    page shows it."""
    xy = s.renderer.to_scene(np.asarray(polyline_world, np.float64))
    sx, sy = _to_screen(s, page, xy, z)
    pts = np.c_[sx, sy]
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.linalg.norm(b - a) // px))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def label_rects(s, page) -> list[tuple[float, float, float, float]]:
    """Screen rectangles (x0, y0, x1, y1) the scene's labels may cover: from each visible
    label's point, about 170 px of text to the right, 16 px up (a label hung above its
    point, `bottom-left`) or down, and a few pixels to spare."""
    out = []
    for lab in s.renderer.labels:
        if lab.visible:
            x, y = _to_screen(s, page, np.array(lab.position[:2]), lab.position[2])
            up = lab.anchor.startswith("bottom")
            out.append((x - 4, y - (16 if up else 4), x + 170, y + (4 if up else 16)))
    return out


def colour_share(img, pts, want, tol=40.0, r=2, covered=()) -> tuple[float, int]:
    """Of the on-canvas screen points `pts` outside the `covered` rectangles, the share with
    a pixel within `r` px whose colour is within `tol` (RGB distance) of `want`; and how
    many points were counted."""
    h, w = img.shape[:2]
    hits = n = 0
    for x, y in np.round(pts).astype(int):
        if not (r <= x < min(w, PANEL_X) - r and r <= y < h - r):
            continue
        if any(x0 <= x <= x1 and y0 <= y <= y1 for x0, y0, x1, y1 in covered):
            continue
        n += 1
        win = img[y - r : y + r + 1, x - r : x + r + 1].reshape(-1, 3)
        hits += bool(np.linalg.norm(win - np.asarray(want), axis=1).min() <= tol)
    return (hits / n if n else 0.0), n


def box_outline(box: np.ndarray) -> np.ndarray:
    from spn_viz.look import box_corners

    c = box_corners(np.asarray(box, np.float64).reshape(1, 5))[0]
    return np.r_[c, c[:1]]


@needs_browser
def test_a_plan_ending_at_an_agent_keeps_both_labels_readable(app, browser):
    """Where the chosen plan ends at a labelled agent (it runs into it), the plan's label
    and the agent's are two labels on the canvas, the agent's above: the plan's text below
    its end, the agent's above its box (both hung below their points, they were drawn one
    over the other: ui-inspector.png, "32 collides" over "chosen: plan 7"). The stop
    intersection driven by fixed expert 9 (opened by its link, as a user would share it):
    the expert keeps its plan into the traffic where a selector would not."""
    from spn_viz.debugger.drawables import LABEL_Z, frame_drawables
    from spn_viz.debugger.state import State

    page, s = open_page(app, browser, "scene=synth%3A1&policy=fixed%3A9")
    wait_for(lambda: s.state.run.policy == "fixed:9", 120, "the link's run")
    run = s.state.run
    near = []  # (run index, plan label's point, agent label's) within 2 m of each other
    for i, p in enumerate(run.predictions):  # as the page's view draws each frame
        st = State(run=run, scene=run.scene, frame=int(run.frames[i]))
        d = frame_drawables(st, p, s.view_options(p.num_plans), run.scene.sdv.xy[0, 0])
        for lab in d.labels[1:]:
            if np.linalg.norm(lab.world_xy - d.labels[0].world_xy) < 2.0:
                near.append((i, d.labels[0].world_xy, lab.world_xy))
    assert near, "fixed expert 9 has a chosen plan that ends at a labelled agent"
    i, plan_xy, agent_xy = near[len(near) // 2]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]) and s.rendered[0] == s.state.frame)
    time.sleep(2.0)
    img = screenshot(page)
    (px,), (py,) = _to_screen(s, page, s.renderer.to_scene(plan_xy[None]), LABEL_Z)
    (qx,), (qy,) = _to_screen(s, page, s.renderer.to_scene(agent_xy[None]), LABEL_Z)
    # a label is a light, neutral box with dark text (about 11 rows at this scale): its
    # rows are light between the glyphs, an eighth or more of them; the scene's lines
    # crossing the window make only a row or two of that
    x0 = int(max(px, qx)) + 6
    y0, y1 = int(min(py, qy)) - 30, int(max(py, qy)) + 30
    win = img[y0:y1, x0 : x0 + 30]
    light = (win.min(-1) >= 180) & (win.max(-1) - win.min(-1) <= 25)
    edges = np.diff(np.r_[0, (light.mean(1) >= 0.12).astype(int), 0])
    runs = np.c_[np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)]  # [start, end)
    tall = runs[:, 1] - runs[:, 0]
    # two labels: two runs, or one run two labels high where the plan ends on the agent's
    # point and the boxes touch (one drawn over the other is one label high)
    labels = runs[tall >= 8]
    two = len(labels) == 2 or (len(labels) == 1 and tall.max() >= 20)
    assert two, ("two labels", tall.tolist(), np.round(light.mean(1), 2).tolist())
    assert qy < py + 3, "the agent's label is the upper one: its point is not below the plan's"
    page.close()


@needs_browser
def test_lines_show_their_colours_in_the_browser(app, browser):
    """Read the canvas's pixels in Chromium: each plan shows its expert's colour (blended
    by its probability's opacity), the agents' predictions violet, the inspector's SDV
    outline cyan and the checked agent's red, a red light's bar red and a green one's green
    (they once all drew white: lines created with one colour, recoloured later)."""
    from core.scene import LightState
    from spn_viz import look
    from spn_viz.debugger.drawables import OUTLINE_Z
    from spn_viz.debugger.geometry import BACKGROUND
    from spn_viz.display import line_rgb, shown_rgb

    page, s = open_page(app, browser)
    run = s.state.run
    # a frame where a plan is predicted to collide, inspected through the Inspect tab
    hits = [(i, p) for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()]
    assert hits, "the curved-road run has a predicted collision"
    i, p = hits[len(hits) // 2]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]) and s.rendered[0] == s.state.frame)
    k_hit = int(np.flatnonzero(p.first_collision_step < 45)[0])
    tab(page, "Inspect")
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k_hit), exact=True).click()
    step = int(p.first_collision_step[k_hit])
    wait_for(lambda: int(s.inspect.step.value) == step + 1, what="the inspector on the collision")
    time.sleep(1.5)
    img = screenshot(page)
    from core.policy import checked_agent_boxes, plan_boxes

    j = int(np.flatnonzero(p.agent_ids == p.colliding_agent[k_hit])[0])
    sdv_box = plan_boxes(run.scene, p)[k_hit, step]
    agent_box = checked_agent_boxes(run.scene, p)[j, step]
    # the colour each shows is its role's, or the nearest the viewer's tone curve can show
    # (saturated cyan is out of its reach): that colour, and cyan / red at first sight
    for box, role, (hi, lo) in (
        (sdv_box, "inspect_sdv", ([1, 2], [0])),
        (agent_box, "inspect_agent", ([0], [1, 2])),
    ):
        want = shown_rgb(line_rgb(np.array(look.ROLE_RGB[role], np.uint8))).astype(int)
        assert want[hi].min() > want[lo].max() + 80, (role, want)
        pts = along(s, page, box_outline(box)[:, :2], z=OUTLINE_Z)
        share, n = colour_share(img, pts, want, 30, covered=label_rects(s, page))
        assert n >= 8 and share >= 0.6, (role, share, n)
    # predictions: violet, blended by probability; the most probable mode of each agent
    tab(page, "Agents")
    pr = look.predictions_look(p, "all", float(s.agents.floor.value))
    on = []  # moving agents' trajectories in view, most probable first, past their boxes
    for m in np.argsort(-pr.alpha):
        xy = pr.xy[m]
        past_box = np.linalg.norm(xy - xy[0], axis=1) > 5.0
        if past_box.sum() < 2:
            continue
        want = BACKGROUND + (np.array(look.ROLE_RGB["prediction"]) - BACKGROUND) * pr.alpha[m]
        share, n = colour_share(img, along(s, page, xy[past_box]), want, 30)
        if n >= 5:
            on.append(share)
    assert len(on) >= 2 and np.median(on) >= 0.6, ("prediction", on)
    # each plan alone (Plans tab: none, then its own checkbox): its expert's colour
    tab(page, "Plans")
    page.get_by_role("button", name="none", exact=True).click()
    page.get_by_text("Visible experts").click()
    pl = look.plans_look(run.scene, p, run.sdv[i, :2])
    for k in range(p.num_plans):
        box = page.get_by_label(f"expert {k}", exact=True)
        box.check()
        wait_for(
            lambda k=k: s.plans.shown(p.num_plans).sum() == 1 and s.plans.shown(p.num_plans)[k]
        )
        time.sleep(1.2)
        img = screenshot(page)
        rgb = np.array(pl.rgb[k], np.float64)
        want = rgb if k == p.selected else BACKGROUND + (rgb - BACKGROUND) * pl.alpha[k]
        share, n = colour_share(
            img, along(s, page, pl.xy[k]), want, 45, covered=label_rects(s, page)
        )
        assert n >= 10 and share >= 0.6, (f"plan {k}", share, n, want)
        box.uncheck()
    page.get_by_role("button", name="all", exact=True).click()
    # lights (the signalised intersection): scrub until a red and a green bar are in view
    page.get_by_role("combobox", name="Scene").click()
    page.get_by_role("option", name="signal", exact=True).click()
    wait_for(lambda: s.state.label == "signal" and s.state.run is not None, 120, "the signal run")
    bars, rows = look.light_geometry(s.state.run.scene)
    slider = page.get_by_role("slider").first
    seen: dict[tuple, list] = {}

    def uncovered(st, pts):
        """The bar's points that no box (an agent waiting at the line, the SDV) covers."""
        i = st.index()
        ok = st.run.agents_valid[:, i]
        boxes = np.c_[
            st.run.agents_xy[ok, i], st.run.agents_yaw[ok, i], st.run.scene.agents.size[ok]
        ]
        boxes = np.r_[boxes, [np.r_[st.run.sdv[i, :3], st.run.scene.sdv.size[0]]]]
        d = pts[:, None] - boxes[None, :, :2]
        c, sn = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
        along_, across = d[..., 0] * c + d[..., 1] * sn, -d[..., 0] * sn + d[..., 1] * c
        inside = (np.abs(along_) < boxes[:, 3] / 2 + 0.3) & (np.abs(across) < boxes[:, 4] / 2 + 0.3)
        return pts[~inside.any(1)]

    yellow = shown_rgb(line_rgb(np.array(look.LIGHT_RGB[LightState.YELLOW], np.uint8)))
    walk_rgb = shown_rgb(line_rgb(np.array(look.MAP_RGB[PolylineKind.CROSSWALK], np.uint8)))
    sc = s.state.run.scene
    walks = [sc.map.polyline(e) for e in np.flatnonzero(sc.map.kind == PolylineKind.CROSSWALK)]
    assert walks, "the signalised intersection has crosswalks"
    false_yellow, walk_px = [], []
    for _ in range(12):
        time.sleep(1.5)
        st = s.state
        img = screenshot(page)
        if not (st.run.scene.lights.state[:, st.frame] == LightState.YELLOW).any():
            # no light is yellow: nothing on the canvas reads as one (the crosswalks' pale
            # yellow once did, 13.5 from it in CIEDE2000), and the crosswalks show their own
            canvas = img[:, :PANEL_X].reshape(-1, 3)
            false_yellow.append(int((np.linalg.norm(canvas - yellow, axis=1) <= 30).sum()))
            for w in walks:  # the brightest pixel by each point along it: the line's own
                for x, y in np.round(along(s, page, w)).astype(int):
                    if 2 <= x < PANEL_X - 2 and 2 <= y < img.shape[0] - 2:
                        win = img[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3)
                        walk_px.append(win[win.sum(1).argmax()])
        for bar, c in zip(bars, look.light_colours(st.run.scene, rows, st.frame)):
            pts = uncovered(st, bar[0] + (bar[1] - bar[0]) * np.linspace(0, 1, 25)[:, None])
            if len(pts) < 4:
                continue
            share, n = colour_share(
                img, np.c_[_to_screen(s, page, s.renderer.to_scene(pts))], c, 30
            )
            if n >= 4:
                seen.setdefault(tuple(int(v) for v in c), []).append(share)
        red, green = look.LIGHT_RGB[LightState.RED], look.LIGHT_RGB[LightState.GREEN]
        if red in seen and green in seen:
            break
        slider.focus()
        for _ in range(8):
            page.keyboard.press("ArrowRight")
    assert look.LIGHT_RGB[LightState.RED] in seen and look.LIGHT_RGB[LightState.GREEN] in seen, seen
    for c, shares in seen.items():
        assert max(shares) >= 0.8, (c, shares)
    assert false_yellow and max(false_yellow) == 0, ("yellow pixels, no light yellow", false_yellow)
    # the crosswalks show their own colour, thinned by the 1.5 px line's antialiasing (a
    # blend toward the background), 23 or more from the yellow light's in CIEDE2000
    seen_walk = np.median(np.array(walk_px), axis=0)
    blends = [BACKGROUND + (walk_rgb - BACKGROUND) * c for c in np.linspace(0.5, 1.0, 11)]
    assert len(walk_px) >= 40 and min(delta_e(seen_walk, b) for b in blends) <= 6.0, seen_walk
    assert delta_e(seen_walk, yellow) >= 23.0, (seen_walk, delta_e(seen_walk, yellow))
    page.close()


def _labels_at_their_agents(s) -> dict[int, str]:
    """Every visible agent label ("ID why") sits at agent ID's box at the shown frame;
    returns {id: why}."""
    import re

    st = s.state
    i, out = st.index(), {}
    for lab in s.renderer.labels:
        m = re.fullmatch(r"(\d+) (.+)", lab.text) if lab.visible else None
        if m is None:
            continue
        aid = int(m.group(1))
        a = int(np.flatnonzero(st.run.scene.agents.ids == aid)[0])
        want = s.renderer.to_scene(st.run.agents_xy[a, i])
        assert np.allclose(lab.position[:2], want, atol=0.05), (lab.text, lab.position, want)
        out[aid] = m.group(2)
    return out


@needs_browser
def test_every_label_sits_at_its_own_agent(app, browser):
    """The agents that plans collide with, the agent clicked in the scene and the event
    agents carry labels at their own boxes, frame after frame (the collision labels once
    sat at other agents' boxes)."""
    page, s = open_page(app, browser)
    run = s.state.run
    hits = [i for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()]
    assert hits
    i = hits[len(hits) // 2]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.rendered[0] == int(run.frames[i]), what="the frame drawn")
    p = run.predictions[i]
    colliding = {int(a) for a in p.colliding_agent[p.first_collision_step < 45]}
    # the Plans tab names each first collision (agent, kind, when, where on the SDV) and
    # the chosen plan's winning margin in cost
    tab(page, "Plans")
    page.get_by_text("in cost over plan").wait_for(timeout=10000)
    aid = next(int(a) for a in p.colliding_agent if a in run.scene.agents.ids)  # not a static one
    row = page.locator("tr", has=page.get_by_text(f"agent {aid} (", exact=False)).first
    row.wait_for(timeout=10000)
    assert any(w in row.inner_text() for w in ("front", "rear", "left side", "right side"))
    got = _labels_at_their_agents(s)
    assert colliding <= {a for a, why in got.items() if why == "collides"}, (colliding, got)
    # click another agent in view: it is selected and labelled at its box
    time.sleep(1.0)
    ok = run.agents_valid[:, i]
    ids = run.scene.agents.ids[ok]
    top = box_tops(s)
    sx, sy = _to_screen(
        s, page, s.renderer.to_scene(run.agents_xy[ok, i]), [top[int(a)] for a in ids]
    )
    inview = [j for j in range(len(ids)) if 50 < sx[j] < PANEL_X - 50 and 50 < sy[j] < 950
              and int(ids[j]) not in colliding]  # fmt: skip
    assert inview
    j = inview[0]
    page.mouse.click(float(sx[j]), float(sy[j]))
    wait_for(lambda: s.state.selected_agent == int(ids[j]), what="the clicked agent selected")
    wait_for(lambda: _labels_at_their_agents(s).get(int(ids[j])) == "selected", what="its label")
    tab(page, "Agents")  # its card: who it is, how it moves, its modes, its gap to the SDV
    kind = AgentKind(int(run.scene.agents.kind[ok][j])).name.lower()
    page.get_by_text(f"agent {int(ids[j])} · {kind}").wait_for(timeout=10000)
    page.get_by_text("gap to the SDV").wait_for(timeout=10000)
    # three frames on (the slider's keys): every label still at its own agent
    page.get_by_role("slider").first.focus()
    for _ in range(3):
        page.keyboard.press("ArrowRight")
    wait_for(lambda: s.rendered[0] == int(run.frames[i]) + 3, what="three frames on")
    time.sleep(0.3)
    got = _labels_at_their_agents(s)
    assert got.get(int(ids[j])) == "selected"
    page.close()


@needs_browser
def test_frame_the_collision_frames_the_inspected_plan_and_says_follow_is_off(app, browser):
    from spn_viz import look

    page, s = open_page(app, browser)
    run = s.state.run

    def spread(p):  # plans colliding at points far apart
        cs = look.collisions(run.scene, p)
        return max(
            (np.linalg.norm(a.sdv_box[:2] - b.sdv_box[:2]) for a in cs for b in cs), default=0
        )

    i = max(range(len(run.predictions)), key=lambda i: spread(run.predictions[i]))
    p = run.predictions[i]
    cs = look.collisions(run.scene, p)
    a, b = max(
        ((a, b) for a in cs for b in cs),
        key=lambda ab: np.linalg.norm(ab[0].sdv_box[:2] - ab[1].sdv_box[:2]),
    )
    target = a if a.plan != p.selected else b  # a plan other than the chosen one
    sdv = run.sdv[i]

    def centre_of(c):  # where Frame the collision puts the camera for collision c
        return s.renderer.to_scene(np.mean([sdv[:2], c.sdv_box[:2], c.agent_box[:2]], 0))

    centre = centre_of(target)
    # the frame tells the plans apart: every other plan's collision would be framed twice
    # the camera's tolerance (0.2 m) or more away, so framing the wrong one fails the wait
    others = [np.linalg.norm(centre_of(c) - centre) for c in cs if c.plan != target.plan]
    assert others and min(others) >= 0.4, ("the run has a frame whose plans collide apart", others)
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.rendered[0] == int(run.frames[i]), what="the frame drawn")
    tab(page, "Inspect")
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(target.plan), exact=True).click()
    wait_for(lambda: s.inspect.chosen()[0] == target.plan)
    page.get_by_role("button", name="Frame the collision").click()
    wait_for(lambda: np.linalg.norm(np.array(s.client.camera.look_at)[:2] - centre) < 0.2, 20,
             "the camera on the inspected plan's collision")  # fmt: skip
    assert not s.top.follow_cb.value
    page.get_by_text("following the SDV is off").wait_for(timeout=10000)
    page.close()


@needs_browser
def test_whatif_target_named_by_kind_and_place_selected_and_framed(app, browser):
    """The what-if dropdown names each agent by id, kind and where it is from the SDV,
    nearest first; choosing one far behind selects it and brings it into view."""
    import re

    page, s = open_page(app, browser)
    run = s.state.run
    tab(page, "Agents")
    page.get_by_role("combobox", name="What-if: drag").click()
    options = page.get_by_role("option").all_inner_texts()
    page.keyboard.press("Escape")
    rows = [
        re.fullmatch(r"(\d+) · (\w+) · (\d+) m (ahead|behind|left|right)", o) for o in options[2:]
    ]
    assert options[:2] == ["off", "SDV"] and rows and all(rows), options
    dists = [int(r.group(3)) for r in rows]
    assert dists == sorted(dists)  # nearest first
    i = s.state.index()
    for r in rows:
        a = int(np.flatnonzero(run.scene.agents.ids == int(r.group(1)))[0])
        assert r.group(2) == AgentKind(int(run.scene.agents.kind[a])).name.lower()
        d = np.linalg.norm(run.agents_xy[a, i] - run.sdv[i, :2])
        assert abs(d - int(r.group(3))) <= 0.5 + 1e-9
    far = max(rows, key=lambda r: int(r.group(3)))
    aid = int(far.group(1))
    page.get_by_role("combobox", name="What-if: drag").click()
    page.get_by_role("option", name=far.group(0), exact=True).click()
    wait_for(lambda: s.state.selected_agent == aid and s.renderer.gizmo is not None)
    a = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
    at = s.renderer.to_scene(run.agents_xy[a, i])

    def in_view():
        x, y = _to_screen(s, page, at)
        return 0 < x < PANEL_X and 0 < y < VIEW["height"]

    wait_for(in_view, 20, "the chosen agent in view")
    wait_for(lambda: _labels_at_their_agents(s).get(aid) == "selected", what="labelled")
    page.close()


@needs_browser
def test_find_steps_to_the_frames_that_matter(app, browser):
    """Playback's Find: the count of frames where a plan is predicted to collide, and next /
    previous step from one such frame to the next."""
    from spn_viz.debugger.moments import KINDS, moments

    page, s = open_page(app, browser)
    want = moments(s.state.run)["collides"]
    assert len(want) >= 2
    page.get_by_role("combobox", name="Find").click()
    page.get_by_role("option", name=KINDS["collides"], exact=True).click()
    page.get_by_text(f"{len(want)} frames where {KINDS['collides']}").wait_for(timeout=10000)
    start = s.state.frame
    page.get_by_role("button", name="next ▶").click()
    first = int(want[want > start][0])
    wait_for(lambda: s.state.frame == first, what="the next frame where a plan collides")
    page.get_by_role("button", name="next ▶").click()
    second = int(want[want > first][0])
    wait_for(lambda: s.state.frame == second, what="the one after")
    page.get_by_role("button", name="◀ previous").click()
    wait_for(lambda: s.state.frame == first, what="back to the first")
    page.close()


@needs_browser
def test_find_steps_to_where_the_chosen_plan_holds_on_green(app, browser):
    """Playback's Find at the signalised intersection: the frames where the chosen plan
    holds before a green light (v19 waits 8 frames after the light turns), counted, and next
    steps to the first, whose label says so."""
    from spn_viz.debugger.moments import KINDS, moments

    page, s = open_page(app, browser, "scene=synth%3A0&frame=10")
    wait_for(lambda: s.state.frame == 10 and s.rendered[0] == 10, 90, "frame 10")
    want = moments(s.state.run)["holds_green"]
    page.get_by_role("combobox", name="Find").click()
    page.get_by_role("option", name=KINDS["holds_green"], exact=True).click()
    page.get_by_text(f"{len(want)} frames where {KINDS['holds_green']}").wait_for(timeout=10000)
    assert len(want), "the shipped model waits on green at synth:0 (v19 at frames 151-158)"
    page.get_by_role("button", name="next ▶").click()
    wait_for(lambda: s.state.frame == int(want[0]), what="the first frame holding on green")
    wait_for(
        lambda: any(
            lab.visible and lab.text.endswith("before the green light") for lab in s.renderer.labels
        ),
        what="its label",
    )
    page.close()


@needs_browser
def test_a_link_opens_the_view_it_names_and_a_reload_keeps_it(app, browser):
    """The page's URL follows the view (scene, mode, policy, frame, agent, inspected plan);
    opening the debugger with such a URL, or reloading it, restores the view; a link naming
    a file that is not one of the server's scenes is refused with one line."""
    from urllib.parse import parse_qs, urlparse

    port = app.server.get_port()

    def session_of(page, before):
        wait_for(lambda: set(app.sessions) - before, what="a session")
        (cid,) = set(app.sessions) - before
        return app.sessions[cid]

    run = app.shared.run("synth:1", "closed_loop", "mincost")
    agent = int(run.scene.agents.ids[run.agents_valid[:, 47 - int(run.frames[0])]][0])
    query = f"scene=synth%3A1&mode=closed_loop&policy=mincost&frame=47&agent={agent}&plan=4"
    before = set(app.sessions)
    page = browser.new_page(viewport=VIEW)
    page.goto(f"http://127.0.0.1:{port}/?{query}")
    s = session_of(page, before)

    def restored(s):
        st = s.state
        return (st.uri == "synth:1" and st.run is not None and st.run.policy == "mincost"
                and st.frame == 47 and st.selected_agent == agent and s.inspect.chosen()[0] == 4)  # fmt: skip

    wait_for(lambda: restored(s), 90, "the view the link names")
    # the URL follows the view: one frame on
    page.get_by_role("button", name="+1", exact=True).click()
    wait_for(lambda: s.state.frame == 48, what="one frame on")

    def url_frame():
        return parse_qs(urlparse(page.evaluate("() => location.href")).query).get("frame")

    wait_for(lambda: url_frame() == ["48"], 20, f"the URL ({s.top.link.value})")
    before = set(app.sessions)
    page.reload()
    s = session_of(page, before)
    wait_for(lambda: s.state.uri == "synth:1" and s.state.frame == 48 and s.state.run.policy == "mincost",
             90, f"the same view after a reload ({page.evaluate('() => location.href')})")  # fmt: skip
    page.close()
    # a link to anything but the server's own scenes opens nothing
    before = set(app.sessions)
    page = browser.new_page(viewport=VIEW)
    page.goto(f"http://127.0.0.1:{port}/?scene=%2Fetc%2Fpasswd&frame=3")
    s = session_of(page, before)
    page.get_by_text("link not opened").wait_for(timeout=30000)
    assert s.state.uri == "synth:7"  # the first scene, as without a link
    page.close()


@needs_browser
def test_a_link_the_page_types_is_opened_when_the_server_shows_a_link_meanwhile(app, browser):
    """viser sets the Link field to what the page typed, then runs the field's callback on a
    pool thread. The render thread coming to rest in between shows the link of the view on
    screen in the same field: the page's link must still be opened, not the server's own (the
    cause of a reload that came back at the run's first frame under CI's load). This plays
    that interleaving in the order viser's handler and the render thread took it."""
    from urllib.parse import parse_qs, urlencode

    page, s = open_page(app, browser)
    run = s.state.run
    frame = int(run.frames[len(run.frames) // 2])
    q = {k: v[-1] for k, v in parse_qs(s.top.link.value).items()}
    # (in an order of the page's own, so the server's answer differs from it and reaches
    # the page, which in this play never held the typed text)
    want = urlencode(
        {"plan": 3, "frame": frame, **{k: v for k, v in q.items() if k not in ("plan", "frame")}}
    )
    handle = s.top.link
    handle._impl.value = want  # viser's handler for the page's message, first
    s.show_link(s.state)  # the render thread at rest, before the callback runs
    for cb in handle._impl.update_cb:  # then the callback, on viser's pool
        cb(viser.GuiEvent(s.client, s.client.client_id, handle))

    def opened():
        return s.state.frame == frame and s.inspect.chosen()[0] == 3

    wait_for(opened, 60, f"the typed link opened (the session at frame {s.state.frame})")
    want_url = {"frame": [str(frame)], "plan": ["3"]}
    wait_for(lambda: {k: v for k, v in parse_qs(page.evaluate("() => location.search.slice(1)")).items()
                      if k in want_url} == want_url, 20, "the page's URL at the link")  # fmt: skip
    page.close()


@needs_browser
def test_a_link_naming_part_of_a_view_is_opened_once(app, browser):
    """A link naming only a scene and a frame (what a person writes by hand) opens that view
    once: the page stops typing its query in once the server has read it. It never equals
    the whole link the server shows, and each retype (4, 2.5 s apart) opened the view again:
    a scrub or a policy chosen just after was undone (a CI failure at the End key)."""
    from core.policy import parse_policy

    # the run at hand, so the view opens while the page would still be retyping
    app.shared.run(SCENES["signal"], "closed_loop", str(parse_policy("mincostcc")))
    page, s = open_page(app, browser, "scene=synth%3A0&frame=140")
    wait_for(lambda: s.state.frame == 140 and s.rendered[0] == 140, 90, "frame 140")
    gen, end = s.state.generation, int(s.state.run.frames[-1])
    page.get_by_role("slider").first.focus()
    page.keyboard.press("End")
    wait_for(lambda: s.state.frame == end, what="the last frame")
    t0 = time.time()
    while time.time() - t0 < 11.0:  # beyond the page's retyping (4 tries, 2.5 s apart)
        assert s.state.frame == end and s.state.generation == gen, "the link was opened again"
        time.sleep(0.05)
    assert page.get_by_role("slider").first.get_attribute("aria-valuenow") == str(end)
    page.close()


@needs_browser
def test_a_closed_tab_lets_go_of_its_session(app, browser):
    """Open a tab, use it (scrub, a what-if drag target), close it: the server drops its
    session, its threads end, and nothing keeps it alive (a weak reference to it dies)."""
    import gc
    import threading

    page, s = open_page(app, browser)
    cid = s.client.client_id
    page.get_by_role("slider").first.focus()
    for _ in range(5):
        page.keyboard.press("ArrowRight")
    ref, want = weakref.ref(s), int(s.state.run.frames[0]) + 5
    wait_for(lambda: ref().state.frame == want, what="scrubbed")
    threads = {t for t in threading.enumerate() if getattr(t, "_target", None) is not None
               and getattr(t._target, "__self__", None) is s}  # fmt: skip
    assert threads  # its render and play loops
    del s
    page.close()
    wait_for(lambda: cid not in app.sessions, what="the session dropped on disconnect")
    wait_for(lambda: not any(t.is_alive() for t in threads), what="its threads ended")

    def collected():
        gc.collect()
        return ref() is None

    wait_for(collected, 20, "the closed tab's session collected")


@needs_browser
def test_export_buttons_download_and_write_under_the_output_folder(app, browser, tmp_path):
    page, s = open_page(app, browser)
    app.shared.out_dir = tmp_path / "out"
    tab(page, "Events")  # the Export folder sits under the run's events
    for button, suffix in (
        ("Scene as MCAP scene log", ".mcap"),
        ("Run as rerun recording (.rrd)", ".rrd"),
        ("Run as video (.mp4)", ".mp4"),
    ):
        with page.expect_download(timeout=120000) as d:
            page.get_by_role("button", name=button).click()
        name = d.value.suggested_filename
        assert name.endswith(suffix) and (tmp_path / "out" / name).stat().st_size > 0
        saved = tmp_path / f"browser{suffix}"
        d.value.save_as(saved)
        assert saved.read_bytes() == (tmp_path / "out" / name).read_bytes()
    page.close()


@contextlib.contextmanager
def serve_cli(args: list[str], port: int, out_dir):
    """`spn-viz serve ARGS --port PORT --out-dir OUT` in a process of its own, as a user
    runs it, once it has said where it serves; stopped after."""
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "spn_viz.cli", "serve", *args, "--port", str(port),
         "--out-dir", str(out_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        lines = []
        while not any(f"spn-viz debugger: http://127.0.0.1:{port}" in ln for ln in lines):
            lines.append(proc.stdout.readline())
            assert lines[-1] and len(lines) < 100, lines  # it said where it serves
        yield proc
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@needs_browser
def test_serve_opens_a_scene_at_a_frame_under_a_policy(browser, tmp_path):
    """What the report and triage links run: `spn-viz serve --scene URI --frame F --policy P`
    opens every new tab there."""
    port = 8806
    args = ["--scene", "synth:4", "--frame", "80", "--policy", "mincost"]
    with serve_cli(args, port, tmp_path):
        page = browser.new_page(viewport=VIEW)
        page.goto(f"http://127.0.0.1:{port}")
        slider = page.get_by_role("slider").first
        wait_for(lambda: slider.get_attribute("aria-valuenow") == "80", 120, "frame 80")
        assert page.get_by_text("MinCost", exact=True).count() >= 1
        assert (
            page.get_by_text("MinCostCC α").count() == 0
            or not page.get_by_text("MinCostCC α").first.is_visible()
        )  # MinCost has no α to show
        page.close()


@needs_browser
def test_triage_opens_the_worst_event_at_its_frame_and_walks_on(browser, tmp_path):
    """`serve --eval`: the Triage tab lists an evaluation's events; picking the worst
    contact (or, without contacts, the worst event) opens its scene under its policy at its
    first frame with its agent selected; "next" opens the next one."""
    from core.results import Report
    from spn_viz.cli import main
    from spn_viz.debugger import triage_events

    ev_json = tmp_path / "eval.json"
    args = ["eval", "--scenes", "synth:300000..300008", "--policies", "mincost", "--jobs", "2"]
    assert main([*args, "--json", str(ev_json)]) == 0
    events = triage_events(Report.read(ev_json))
    assert len(events) >= 2
    a = serve(scenes_from([events[0].uri], None), None, port=8807, block=False, triage=events)
    try:
        page, s = open_page(a, browser)
        tops = {round(t.bounding_box()["y"]) for t in page.get_by_role("tab").all()}
        assert len(tops) == 1, "the tab row wraps onto two lines with the Triage tab"
        label = page.get_by_role("combobox", name="Scene").input_value()
        seed = int(events[0].uri.split(":")[1])
        assert label == f"synth:{seed} ({events[0].family})"  # with its family
        tab(page, "Triage")
        metrics = {e.event.metric for e in events}
        want = [e for e in events if e.event.metric == "estimated_contacts"] or events
        if "estimated_contacts" in metrics:
            page.get_by_role("combobox", name="Metric").click()
            page.get_by_role("option", name="estimated_contacts", exact=True).click()
        time.sleep(0.5)
        first = want[0]
        page.get_by_role("combobox", name="Event").click()
        page.get_by_role("option", name=s.triage.label(0, first), exact=True).click()

        def opened(e):
            st = s.state
            return (
                st.run is not None and st.uri == e.uri and st.run.policy == e.policy
                and st.frame == e.event.start and st.selected_agent == e.event.agent
            )  # fmt: skip

        wait_for(lambda: opened(first), 120, "the worst event opened at its frame")
        slider = page.get_by_role("slider").first
        wait_for(
            lambda: slider.get_attribute("aria-valuenow") == str(first.event.start), 30, "slider"
        )
        if len(want) > 1:
            page.get_by_role("button", name="next ▶").click()
            wait_for(lambda: opened(want[1]), 120, "the next event opened")
        page.close()
    finally:
        a.server.stop()


@needs_browser
def test_compare_ghost_drives_another_checkpoint(browser, tmp_path):
    """`serve --ghost-checkpoint`: the Agents tab's Ghost dropdown offers the other
    checkpoint's policies; picking one drives the magenta ghost with that checkpoint's run
    (not this one's) and names the frame where the two SDVs part, which its button opens."""
    import torch

    from core.checkpoint import PRETRAINED, load_model, save_checkpoint

    model, meta = load_model(PRETRAINED)
    with torch.no_grad():  # the same network with its plan probabilities turned upside down
        model.plan_prob_head[-1].weight.neg_()
        model.plan_prob_head[-1].bias.neg_()
    inverse = tmp_path / "inverse.safetensors"
    save_checkpoint(inverse, model, {k: v for k, v in meta.items() if k != "config"})
    a = serve({"lead": "synth:2"}, None, port=8808, block=False, ghosts={"inverse": str(inverse)})
    try:
        page, s = open_page(a, browser)
        tab(page, "Agents")
        page.get_by_role("combobox", name="Ghost").click()
        page.get_by_role("option", name="inverse: MinCost", exact=True).click()
        wait_for(lambda: s.state.compare is not None, 120, "the ghost's run")
        ghost = s.state.compare
        assert ghost.policy == "mincost"
        mine = a.shared.run("synth:2", ghost.mode, "mincost")  # this checkpoint's MinCost
        assert not np.allclose(ghost.sdv, mine.sdv)  # the other weights drove it
        n = min(len(ghost.frames), len(s.state.run.frames))
        apart = np.flatnonzero(
            np.linalg.norm(ghost.sdv[:n, :2] - s.state.run.sdv[:n, :2], axis=-1) > 0.5
        )
        assert apart.size, "the inverted checkpoint should part from MinCostCC"
        frame = int(s.state.run.frames[apart[0]])
        page.get_by_text(f"inverse/mincost; diverges at frame {frame}").wait_for(timeout=30000)
        page.get_by_role("button", name=f"Jump to frame {frame}").click()
        slider = page.get_by_role("slider").first
        wait_for(
            lambda: slider.get_attribute("aria-valuenow") == str(frame), 30, "the divergence frame"
        )
        page.get_by_text(f"frame {frame}: ghost ").wait_for(timeout=30000)  # where it is now
        page.close()
    finally:
        a.server.stop()


def outlined(s, box) -> bool:
    """Whether the scene's overlays hold the outline of `box` (world (5,)): its 4 segments."""
    from spn_viz.look import box_corners

    seg = np.array(s.renderer.overlays.points)[:, 0, :2]
    want = s.renderer.to_scene(box_corners(box))
    return any(np.allclose(seg[i : i + 4], want, atol=1e-3) for i in range(len(seg) - 3))


@needs_browser
def test_the_inspectors_boxes_show_only_under_its_tab_and_a_link_keeps_the_tab(app, browser):
    """Clicking the Inspect tab outlines the inspected plan's SDV box (and the agent's) in the
    scene; clicking another tab takes them away; the tab open is in the page's URL, and a
    reload opens the Inspect tab again with its boxes drawn."""
    from urllib.parse import parse_qs, urlparse

    from core.policy import plan_boxes

    page, s = open_page(app, browser)
    run = s.state.run
    hits = [(i, p) for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()]
    assert hits, "the first scene's run has a predicted collision"
    i, p = hits[len(hits) // 2]
    s.set_frame(int(run.frames[i]))
    wait_for(lambda: s.state.frame == int(run.frames[i]) and s.rendered[0] == s.state.frame)
    k = int(np.flatnonzero(p.first_collision_step < 45)[0])
    box = plan_boxes(run.scene, p)[k, int(p.first_collision_step[k])]
    time.sleep(0.8)
    assert not outlined(s, box), "outlined with the Inspect tab closed"
    tab(page, "Inspect")
    page.get_by_role("combobox", name="Plan").click()
    page.get_by_role("option", name=str(k), exact=True).click()
    wait_for(lambda: outlined(s, box), 20, "the inspected box outlined under its tab")
    tab(page, "Plans")
    wait_for(lambda: not outlined(s, box), 20, "the outline gone under the Plans tab")
    tab(page, "Inspect")
    wait_for(lambda: outlined(s, box), 20, "the outline back")

    def url_view():
        q = parse_qs(urlparse(page.evaluate("() => location.href")).query)
        return q.get("tab"), q.get("frame")

    want = (["Inspect"], [str(int(run.frames[i]))])
    wait_for(lambda: url_view() == want, 20, f"the tab and frame in the URL ({s.top.link.value})")
    # the other tests' pages closed first: a page of theirs reconnecting after a dropped
    # websocket would be a new session too, and taken for the reloaded one
    for other in [p for c in browser.contexts for p in c.pages if p is not page]:
        other.close()
    wait_for(lambda: len(app.sessions) == 1, 30, "one session left")
    before = set(app.sessions)
    page.reload()
    wait_for(lambda: set(app.sessions) - before, what="a session after the reload")
    (cid,) = set(app.sessions) - before
    s = app.sessions[cid]
    OPENED.append((app, weakref.ref(s)))
    try:
        wait_for(lambda: s.state.run is not None and s.state.frame == int(run.frames[i]), 90,
                 "the frame after the reload")  # fmt: skip
    except AssertionError as e:
        raise AssertionError(
            f"{e}: the session shows frame {s.state.frame} (run loaded: {s.state.run is not None}"
            f"), its link {s.top.link.value!r}, the page's URL {page.url!r}"
        ) from None
    selected = page.get_by_role("tab", name="Inspect")
    wait_for(lambda: selected.get_attribute("aria-selected") == "true", 30, "the Inspect tab open")
    wait_for(lambda: s.tab == "Inspect" and outlined(s, box), 30, "its boxes drawn")
    page.close()


@needs_browser
def test_a_drawing_asked_for_before_a_run_loaded_does_not_move_its_frame(app, browser):
    """A redraw requested while one run is shown, reached by the render thread only after
    another run was loaded at a given frame (a link opened on a busy machine), is dropped:
    the new run stays at its frame (it used to be moved to the old request's frame)."""
    from dataclasses import replace

    page, s = open_page(app, browser)
    run = s.state.run
    target = int(run.frames[len(run.frames) // 2])
    assert s.state.frame != target
    with s.lock:  # the render thread takes the request and waits for the lock
        s.redraw()
        time.sleep(0.5)
        assert s._want is None, "the render thread took the request"
        s.state = replace(
            s.state, run=replace(run), frame=target, generation=s.state.generation + 1
        )
    time.sleep(1.0)
    assert s.state.frame == target
    s.redraw()
    wait_for(lambda: s.rendered[0] == target, 20, "the new run drawn at its frame")
    page.close()


@needs_browser
def test_clicking_a_plot_seeks_to_its_frame(app, browser):
    """In the Plots tab, a click on the SDV speed curve at a frame goes to that frame (the
    slider, the scene and the URL follow); so does a click on the plan probability plot."""
    page, s = open_page(app, browser)
    run = s.state.run
    tab(page, "Plots")
    wait_for(lambda: s.plots.speed is not None, 30, "the plots")
    time.sleep(1.5)
    for title, frame, y_of in (
        ("SDV speed", int(run.frames[len(run.frames) // 2]), lambda i: float(run.sdv[i, 3])),
        ("plan probability", int(run.frames[len(run.frames) // 4]),
         lambda i: float(run.predictions[i].plan_probs[0])),
    ):  # fmt: skip
        i = frame - int(run.frames[0])
        xy = page.evaluate(
            """([title, x, y]) => {
              const p = [...document.querySelectorAll('.js-plotly-plot')]
                .find(p => p.layout && p.layout.title && p.layout.title.text.includes(title));
              p.scrollIntoView(); const r = p.getBoundingClientRect(), L = p._fullLayout;
              return [r.left + L.margin.l + L.xaxis.l2p(x), r.top + L.margin.t + L.yaxis.l2p(y)];
            }""",
            [title, frame, y_of(i)],
        )
        page.mouse.click(*xy)
        wait_for(lambda frame=frame: s.state.frame == frame and s.rendered[0] == frame, 20,
                 f"frame {frame} after clicking the {title} plot (at {s.state.frame})")  # fmt: skip
        slider = page.get_by_role("slider").first
        wait_for(
            lambda frame=frame, sl=slider: sl.get_attribute("aria-valuenow") == str(frame),
            20,
            "slider",
        )
    page.close()


@needs_browser
def test_measure_gives_the_distance_between_two_clicks(app, browser):
    """Measure, then a click on the SDV and one on an agent: the distance between them
    (on the ground, as drawn top-down), drawn as a line with its length; Measure again
    clears it and measures anew."""
    page, s = open_page(app, browser)
    run = s.state.run
    i = s.state.index()
    sdv = run.sdv[i, :2]
    ok = np.flatnonzero(run.agents_valid[:, i])
    near = ok[np.argsort(np.linalg.norm(run.agents_xy[ok, i] - sdv, axis=1))]

    def on_canvas(xy):  # clear of the control panel and the notifications
        sx, sy = _to_screen(s, page, s.renderer.to_scene(np.asarray(xy)[None]))
        return 320 < sx[0] < 1150 and 60 < sy[0] < 940

    a = next(j for j in near if 8.0 < np.linalg.norm(run.agents_xy[j, i] - sdv) < 40.0
             and on_canvas(run.agents_xy[j, i]))  # fmt: skip
    agent = run.agents_xy[a, i]
    time.sleep(1.0)
    page.get_by_role("button", name="Measure").click()
    # the page has the click filter once it shows the text sent after it
    page.get_by_text("measuring: click two points").wait_for(timeout=20000)
    for xy in (sdv, agent):
        sx, sy = _to_screen(s, page, s.renderer.to_scene(xy[None]))
        page.mouse.click(float(sx[0]), float(sy[0]))
        time.sleep(0.5)
    wait_for(lambda: len(s.measure_points) == 2, 20, "two points measured")
    want = float(np.linalg.norm(agent - sdv))
    got = float(np.linalg.norm(s.measure_points[1] - s.measure_points[0]))
    assert abs(got - want) < 0.5, (got, want)
    assert f"{got:.2f} m" in s.top.measure_md.content
    assert s.renderer.measure_label.visible and s.renderer.measure_label.text == f"{got:.1f} m"
    assert len(np.array(s.renderer.measure.points)) == 5  # a cross at each end, the line
    page.get_by_role("button", name="Measure").click()
    wait_for(lambda: len(np.array(s.renderer.measure.points)) == 0, 20, "cleared")
    assert s.measure_points == [] and not s.renderer.measure_label.visible
    page.close()
