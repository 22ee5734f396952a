"""The Why tab in Chromium, through its own controls: the input view, the attribution list
and the agents coloured by it, a margin search, each edit, re-simulating with its ghost."""

from __future__ import annotations

import time
from urllib.parse import parse_qs

import numpy as np
import pytest

from core import explain
from core.scene import LightState
from spn_viz import look
from spn_viz.debugger import serve
from spn_viz.debugger.drawables import WHY_RGB
from spn_viz.display import line_rgb
from tests.test_ui import (
    PANEL_X,
    _to_screen,
    box_tops,
    label_rects,
    needs_browser,
    open_page,
    screenshot,
    tab,
    wait_for,
)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    out = tmp_path_factory.mktemp("why-out")
    a = serve({"signal": "synth:0", "stop": "synth:1"}, None, port=8807, block=False, out_dir=out)
    yield a
    a.server.stop()


def _at(s, index):
    run = s.state.run
    s.set_frame(int(run.frames[0]) + index)
    wait_for(lambda: s.state.frame == int(run.frames[0]) + index, what="the frame")


def _agent_in_view(run, start=40, ahead=30.0):
    """(run index, agent row): the first frame from `start` with an agent the network sees
    where the follow view shows it (5 m behind the SDV to `ahead` m ahead, the view's top
    edge at 30, 15 m to either side), and the nearest such agent to the SDV."""
    for i in range(start, len(run.predictions)):
        ok = np.flatnonzero(run.agents_valid[:, i])
        seen = ok[np.isin(run.scene.agents.ids[ok], run.predictions[i].agent_ids)]
        yaw = run.sdv[i, 2]
        rel = run.agents_xy[seen, i] - run.sdv[i, :2]
        lon = rel @ np.array([np.cos(yaw), np.sin(yaw)])
        lat = rel @ np.array([-np.sin(yaw), np.cos(yaw)])
        near = seen[(lon > -5.0) & (lon < ahead) & (np.abs(lat) < 15.0)]
        if len(near):
            d = np.linalg.norm(run.agents_xy[near, i] - run.sdv[i, :2], axis=1)
            return i, int(near[np.argmin(d)])
    raise AssertionError(f"no agent in view from index {start} of {run.scene.id}")


def _explained(page, s):
    tab(page, "Why")
    wait_for(lambda: s.why._for and s.why._for[0] is s.state.prediction(), 60, "the attribution")
    time.sleep(0.5)


def _camera_settled(s, rest_s=0.6, timeout=20.0):
    """Wait until the camera the browser reports has held still for `rest_s` (a frame change
    moves the follow camera; the page reports where it went a moment later)."""
    t0 = time.time()
    last, since = None, time.time()
    while time.time() - t0 < timeout:
        cam = s.client.camera
        now = (tuple(np.round(cam.look_at, 3)), tuple(np.round(cam.position, 3)))
        if now != last:
            last, since = now, time.time()
        elif time.time() - since >= rest_s:
            return
        time.sleep(0.05)
    raise AssertionError("the camera did not settle")


def _click_world(s, page, xy):
    """Click the scene where world point `xy` is drawn, once the view holds still."""
    _camera_settled(s)
    sx, sy = _to_screen(s, page, s.renderer.to_scene(np.asarray(xy, np.float64)[None]))
    page.mouse.click(float(sx[0]), float(sy[0]))


def _add_vehicle_ahead(s, page, metres):
    """Add a stopped vehicle `metres` ahead of the SDV through the button and a click in
    the scene; the world point clicked."""
    sdv = s.state.run.sdv[s.state.index()]
    spot = sdv[:2] + metres * np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    page.get_by_role("button", name="Add a stopped vehicle (then click where)").click()
    page.get_by_text("adding a stopped vehicle").wait_for(timeout=20000)
    _click_world(s, page, spot)
    return spot


def _planner(s):
    return s.shared.planner_for(s.state.run.policy)


@needs_browser
def test_the_why_tab_shows_the_input_and_what_the_choice_depends_on(app, browser):
    page, s = open_page(app, browser)
    page.get_by_role("combobox", name="Scene").click()  # the stop intersection: 18 agents
    page.get_by_role("option", name="stop", exact=True).click()
    wait_for(lambda: s.state.run is not None and s.state.label == "stop", 120, "its run")
    # from frame 50 (agents in the list, 4 beyond 60 m), the first with an agent well inside
    # the view, its box clear of the top edge
    _at(s, _agent_in_view(s.state.run, 40, ahead=20.0)[0])
    _explained(page, s)
    p = _planner(s)
    inp = s.frame_input()
    pred = s.state.prediction()
    view = explain.input_view(p, inp, pred)
    assert view.summary() in s.why.input_md.content
    from spn_viz.debugger.panels.why import history_text

    assert history_text(view, s.state.run.scene.dt) in s.why.input_md.content
    assert history_text(view, 0.1).startswith("history: 10 steps (1.0 s) each")
    page.get_by_text("What the network saw").first.wait_for(timeout=10000)
    att = explain.attribute(p, inp)  # the same numbers as the tab's
    np.testing.assert_allclose(att.probs, s.why.att.probs, atol=1e-6)
    ranked = att.ranked(pred.selected)[:8]
    rows = [b for b in s.why.rows if b.visible]
    assert [b.label for b in rows] == [
        __import__("spn_viz.debugger.panels.why", fromlist=["row_text"]).row_text(
            att, int(k), pred.selected, pred.plans_xy.shape[1]
        )
        for k in ranked
    ]
    # a removal that changes the choice says so first (a row's button is one line, cut at
    # its end: "..., plan moves 1.9 m, ch" hid it)
    for k, b in zip(ranked, rows):
        assert b.label.split(" out: ")[1].startswith("choice → plan") == bool(att.flips[k])
    for b in rows[:3]:  # the rows as the page shows them
        page.get_by_role("button", name=b.label).wait_for(timeout=10000)
    # the agents as coloured in the scene: by influence, the largest the ramp's end
    inf = att.agent_influence(pred.selected)
    wait_for(lambda: s.renderer._sent.get(id(s.renderer.boxes)) is not None)
    sent = s.renderer._sent[id(s.renderer.boxes)]["batched_colors"]
    ids = s.renderer._agent_ids
    want = line_rgb(look.influence_rgb(np.array([inf[int(a)] for a in ids if int(a) in inf])))
    got = np.array(
        [sent[j] for j, a in enumerate(ids) if int(a) in inf and int(a) != s.state.selected_agent]
    )
    assert len(got) and np.array_equal(
        got, want[[int(a) != s.state.selected_agent for a in ids if int(a) in inf]]
    )
    # what the input cut: greyed and translucent; its two radii drawn around the SDV
    boxes = s.renderer._sent[id(s.renderer.boxes)]
    cut = set(view.cut_cap.tolist()) | set(view.cut_far.tolist())
    rows_cut = [j for j, a in enumerate(ids) if int(a) in cut and int(a) != s.state.selected_agent]
    assert rows_cut, "the frame has cut agents"
    grey = line_rgb(np.array(look.CUT_RGB, np.uint8))
    assert (boxes["batched_colors"][rows_cut] == grey).all()
    assert (boxes["batched_opacities"][rows_cut] < 0.5).all()
    ring = line_rgb(np.array(WHY_RGB["radius"], np.uint8))
    assert (s.renderer._sent[id(s.renderer.overlays)]["colors"].reshape(-1, 3) == ring).all(
        1
    ).sum() >= 2 * 96
    # and on the canvas: the most influential agent in view shows its influence colour
    # (read off the box, clear of the labels)
    run, i = s.state.run, s.state.index()
    inf_ids = [a for a in inf if a != s.state.selected_agent]
    colours = dict(zip(inf_ids, look.influence_rgb(np.array([inf[a] for a in inf]))[
        [a != s.state.selected_agent for a in inf]]))  # fmt: skip

    # the most influential agent in view, its box's pixels read off a screenshot taken once
    # the browser shows the frame and its camera holds still (the follow camera moves on a
    # frame change and the page reports it a moment later), and off the box's top face: the
    # camera is a perspective one, and a face 1.5 m up, 400 px from the screen's centre, is
    # drawn 10 px further out than its ground point (read at the ground, CI found lane and
    # crosswalk where a box should be)
    wait_for(lambda: s.rendered[0] == s.state.frame, 30, "the frame drawn")
    _camera_settled(s)
    img = screenshot(page)
    h = img.shape[0]
    covered = label_rects(s, page)
    tops = box_tops(s)
    checked = None
    for aid in sorted(inf_ids, key=lambda a: -inf[a]):
        r = int(np.flatnonzero(run.scene.agents.ids == aid)[0])
        if not run.agents_valid[r, i]:  # not drawn this frame
            continue
        box = np.r_[run.agents_xy[r, i], run.agents_yaw[r, i], run.scene.agents.size[r]]
        u, v = np.meshgrid(np.linspace(-0.35, 0.35, 7), np.linspace(-0.3, 0.3, 3))
        c, sn = np.cos(box[2]), np.sin(box[2])
        lx, ly = u.ravel() * box[3], v.ravel() * box[4]
        inside = box[:2] + np.c_[c * lx - sn * ly, sn * lx + c * ly]
        sx, sy = _to_screen(s, page, s.renderer.to_scene(inside), tops[aid])
        px = [
            img[int(y), int(x)]
            for x, y in zip(sx, sy)
            if 0 <= x < PANEL_X and 0 <= y < h
            and not any(x0 <= x <= x1 and y0 <= y <= y1 for x0, y0, x1, y1 in covered)
        ]  # fmt: skip
        if len(px) >= 5:
            checked = (aid, np.array(px))
            break
    where = {
        a: _to_screen(s, page, s.renderer.to_scene(
            run.agents_xy[int(np.flatnonzero(run.scene.agents.ids == a)[0]), i][None]))
        for a in inf_ids
    }  # fmt: skip
    assert checked is not None, ("an attributed agent in view", where)
    aid, px = checked
    near = np.linalg.norm(px - colours[aid].astype(int), axis=1) <= 12
    assert near.mean() > 0.6, (
        colours[aid].tolist(),
        px.tolist(),
        ("frame", s.state.frame, "drawn", s.rendered[0], "camera", s.client.camera.look_at),
    )
    # a row clicked: an agent's selects it; a map element's is drawn highlighted
    agent_row = next(r for r, k in enumerate(ranked) if att.elements[k].kind == "agent")
    page.get_by_role("button", name=rows[agent_row].label).click()
    k = ranked[agent_row]
    wait_for(lambda: s.state.selected_agent == att.elements[k].ref, 20, "the agent selected")
    map_row = next(r for r, k in enumerate(ranked) if att.elements[k].kind != "agent")
    page.get_by_role("button", name=rows[map_row].label).click()
    wait_for(lambda: s.why._picked == ranked[map_row], 20, "the map element picked")
    hl = line_rgb(np.array(WHY_RGB["highlight"], np.uint8))
    wait_for(
        lambda: (
            (s.renderer._sent[id(s.renderer.overlays)]["colors"].reshape(-1, 3) == hl).all(1).any()
        ),
        20,
        "the element highlighted",
    )
    page.close()


@needs_browser
def test_a_margin_search_from_its_button(app, browser):
    page, s = open_page(app, browser)
    i, a = _agent_in_view(s.state.run, 60)
    _at(s, i)
    _explained(page, s)
    pred = s.state.prediction()
    aid = int(s.state.run.scene.agents.ids[a])
    assert aid in [e.ref for e in s.why.att.elements if e.kind == "agent"]
    _click_world(s, page, s.state.run.agents_xy[a, s.state.index()])  # select it in the scene
    wait_for(lambda: s.state.selected_agent == aid, 20, "the agent clicked selected")
    page.get_by_role("button", name="Margin of the selected agent").click()
    wait_for(lambda: "Decision margin of agent" in s.why.margin_md.content, 60, "the margin")
    inp = s.frame_input()
    for m in s.why.margins:
        if m.amount is None:
            continue
        assert m.text() in s.why.margin_md.content.replace("\\", "")
        at, below = explain.choices_with(
            _planner(s),
            inp,
            [explain._shift(m.kind, aid, m.amount), explain._shift(m.kind, aid, m.below)],
        )
        assert at.selected != pred.selected and below.selected == pred.selected
    page.close()


@needs_browser
def test_each_edit_through_its_control_and_reset(app, browser):
    page, s = open_page(app, browser)
    i, a = _agent_in_view(s.state.run, 60)
    _at(s, i)
    _explained(page, s)
    run, i = s.state.run, s.state.index()
    f = s.state.frame
    # remove the agent selected by a click
    aid = int(run.scene.agents.ids[a])
    _click_world(s, page, run.agents_xy[a, i])
    wait_for(lambda: s.state.selected_agent == aid, 20, "the agent selected")
    page.get_by_role("button", name="Remove the selected agent").click()
    wait_for(lambda: s.state.editing, 30, "a re-prediction")
    assert aid not in s.state.whatif.agent_ids.tolist()
    assert aid not in s.renderer._agent_ids.tolist()
    # add a stopped vehicle 15 m ahead of the SDV, where the click lands
    spot = _add_vehicle_ahead(s, page, 15.0)
    wait_for(lambda: len(s.state.edits) == 2, 30, "the vehicle added")
    new = s.state.whatif_scene.agents
    assert new.num_objects == run.scene.agents.num_objects  # one out, one in
    assert np.linalg.norm(new.xy[-1, f] - spot) < 1.0 and np.allclose(new.speed[-1], 0.0)
    assert int(new.ids[-1]) in s.state.whatif.agent_ids.tolist()
    # the light to green
    page.get_by_role("button", name="green").click()
    wait_for(lambda: len(s.state.edits) == 3, 30, "the light set")
    assert s.state.whatif_scene.lights.state[0, f] == LightState.GREEN
    green = line_rgb(np.array(look.LIGHT_RGB[LightState.GREEN], np.uint8))
    lights = s.renderer._sent[id(s.renderer.lights)]["colors"].reshape(-1, 3)
    assert (lights == green).all(1).sum() >= 2 * 2  # its bar and the others' green ones
    # the SDV's speed with the slider's keys
    row = page.get_by_text("SDV speed (m/s)").locator(
        "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
    )
    v0 = float(s.why.speed.value)
    row.get_by_role("slider").focus()
    for _ in range(4):
        page.keyboard.press("ArrowRight")
    wait_for(
        lambda: len(s.state.edits) == 4 and abs(s.state.whatif_sdv[3] - (v0 + 2.0)) < 1e-9,
        30,
        "the speed set 2 m/s up",
    )
    assert abs(s.state.whatif_sdv[3] - float(s.why.speed.value)) < 1e-9
    assert "SDV speed set to" in s.why.edits_md.content
    page.get_by_role("button", name="Reset edits").click()
    wait_for(lambda: not s.state.editing and s.state.edits == (), 30, "reset")
    assert s.state.prediction() is run.predictions[i]
    page.close()


@needs_browser
def test_resimulate_from_an_edited_frame_draws_a_ghost_with_its_events(app, browser):
    page, s = open_page(app, browser)
    _at(s, 40)
    _explained(page, s)
    run, i = s.state.run, s.state.index()
    _add_vehicle_ahead(s, page, 12.0)
    wait_for(lambda: s.state.editing, 30, "the vehicle added")
    page.get_by_role("button", name="Re-simulate").click()
    wait_for(lambda: s.why.resim is not None and s.state.compare is s.why.resim, 60, "the ghost")
    g = s.state.compare
    assert int(g.frames[0]) == int(run.frames[i]) and len(g.frames) == 51
    assert g.scene.agents.num_objects == run.scene.agents.num_objects + 1  # the vehicle in it
    assert "magenta ghost: re-simulated frames" in s.why.resim_md.content
    i1 = i + len(g.frames)
    apart = np.linalg.norm(g.sdv[:, :2] - run.sdv[i:i1, :2], axis=-1).max()
    assert f"at most {apart:.1f} m from the run" in s.why.resim_md.content
    # scrub into the ghost: its SDV box drawn magenta beside the run's
    _at(s, 60)
    time.sleep(1.0)
    cols = s.renderer._sent[id(s.renderer.boxes)]["batched_colors"]
    assert (cols == line_rgb(np.array(look.ROLE_RGB["compare_ghost"], np.uint8))).all(1).any()
    # the ghost as a recording
    page.get_by_role("button", name="Re-simulation as rerun recording (.rrd)").click()
    wait_for(lambda: "wrote" in s.why.resim_md.content, 60, "the recording written")
    files = list(s.shared.out_dir.glob("*resim*.rrd"))
    assert files and files[0].stat().st_size > 0
    page.close()


@needs_browser
def test_a_tab_opened_right_after_a_scene_switch_stays_on_the_new_scene(app, browser):
    """The page tells the server which tab the user opened through the Link field. Once it
    typed the field's whole value with the new tab, and read just before the server's new
    link arrived, that value named the scene shown before, which came back (the Why tab's
    screenshot once came out of the old scene this way). The notice now names the tab
    alone: the tab opened while the new scene loads is taken, and the scene stays."""
    page, s = open_page(app, browser)
    wait_for(lambda: s._link_sent, 30, "the first link")
    page.get_by_role("combobox", name="Scene").click()
    page.get_by_role("option", name="stop", exact=True).click()
    tab(page, "Why")  # at once, while the field still names the old scene
    wait_for(lambda: s.state.run is not None and s.state.label == "stop", 120, "the new run")
    wait_for(lambda: s.tab == "Why", 20, "the tab taken")
    field = (  # as the page's own script finds it
        page.locator("label", has_text="Link").locator("xpath=ancestor::div[1]/..").locator("input")
    )
    wait_for(
        lambda: "synth%3A1" in field.input_value() and "tab=Why" in page.url,
        20,
        "the field and the URL naming the new scene and the tab",
    )
    time.sleep(2.0)  # what a late notice would have brought back by now
    assert s.state.label == "stop" and s.state.run.scene.id.endswith("stop_intersection")
    # a plot click's notice, typed as the page types it: a seek in the view shown
    target = int(s.state.run.frames[0]) + 7
    field.fill(f"frame={target}")
    field.press("Enter")
    wait_for(lambda: s.state.frame == target, 20, "the frame sought")

    def answered():
        q = parse_qs(field.input_value())
        return q.get("scene") == ["synth:1"] and q.get("frame") == [str(target)]

    wait_for(answered, 20, "the whole link back, at the frame sought")
    assert s.state.label == "stop"
    page.close()


@needs_browser
def test_a_tab_opened_while_playing_keeps_the_frame(app, browser):
    """While the player runs, the Link field names the frame where scrubbing last rested.
    A tab opened then is told to the server by a notice that names the tab alone, so
    playing goes on from where it is (the whole old link once carried that old frame with
    the tab, and the server sought back to it)."""
    page, s = open_page(app, browser)
    wait_for(lambda: s._link_sent, 30, "the first link")
    start = s.state.frame
    page.get_by_role("button", name="play/pause", exact=True).click()
    for name in ("Why", "Agents", "Plots"):
        wait_for(lambda start=start: s.state.frame >= start + 5, 20, "playing")
        start = s.state.frame
        tab(page, name)
        wait_for(lambda name=name: s.tab == name, 20, f"the {name} tab taken")
        time.sleep(0.6)
        assert s.state.frame >= start, (name, start, s.state.frame)
    page.get_by_role("button", name="play/pause", exact=True).click()
    page.close()
