"""The viser debugger, driven through its GUI handles (setting `handle.value` fires the
callbacks), and end to end in a real headless Chromium when one is installed."""

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from spn_viz.ui import Debugger, scenes_from, serve


def wait_for(cond, timeout=20.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


@pytest.fixture(scope="module")
def app():
    a = serve({"curved": "synth:7", "stop": "synth:1"}, None, port=8801, block=False)
    yield a
    a.server.stop()


def test_binds_loopback_and_loads_the_first_scene(app):
    assert isinstance(app, Debugger)
    assert app.server.get_host() == "127.0.0.1"
    assert app.scene.id == "synth-000007-curved_road" and app.run is not None
    assert app.frame_slider.max == len(app.run.frames) - 1
    assert app.map_node.points.shape[0] > 100


def test_frame_slider_scrubs_without_running_the_model(app):
    calls = []
    real = app.planner_for
    app.planner_for = lambda p: calls.append(p) or real(p)
    for f in (10, 40, 77):
        app.frame_slider.value = f
        wait_for(lambda f=f: app.view.frame == f)
    app.planner_for = real
    assert calls == []
    d = app.frame_arrays(77)
    pred = app.run.predictions[77]
    assert d["frame"] == int(app.run.frames[77])
    n_vis = sum(cb.value for cb in app.expert_cb)
    assert d["plan_seg"].shape[0] == n_vis * 45
    assert d["rows"][pred.selected].endswith("**selected**")


def test_expert_toggles(app):
    app.expert_btns.value = "none"
    app._experts_preset("none")
    assert not any(cb.value for cb in app.expert_cb)
    assert app.frame_arrays(30)["plan_seg"].shape[0] == 0
    app._experts_preset("top 3")
    assert sum(cb.value for cb in app.expert_cb) == 3
    app._experts_preset("all")
    app.expert_cb[4].value = False
    assert app.frame_arrays(30)["plan_seg"].shape[0] == 9 * 45
    app.expert_cb[4].value = True


def test_policy_switch_and_cache(app):
    app.policy_dd.value = "MinCost"
    app.run_selected()
    first = app.run
    assert first.policy == "mincost"
    app.run_selected()
    assert app.run is first  # cached per (scene, checkpoint, mode, policy)
    app.policy_dd.value = "fixed expert"
    app.expert_num.value = 2
    app.run_selected()
    assert (app.run.selected == 2).all()
    app.policy_dd.value = "MinCostCC"
    app.run_selected()
    assert app.run.policy.startswith("mincostcc")


def test_collision_inspector(app):
    run = app.run
    i = next(
        (i for i, p in enumerate(run.predictions) if (p.first_collision_step < 45).any()), None
    )
    if i is None:
        pytest.skip("no predicted collision in this run")
    app.frame_slider.value = i
    wait_for(lambda: app.view.frame == i)
    k = int(np.flatnonzero(run.predictions[i].first_collision_step < 45)[0])
    app.insp_plan.value = str(k)
    wait_for(lambda: int(app.insp_step.value) == int(run.predictions[i].first_collision_step[k]))
    d = app.frame_arrays(i)
    assert "first collision at step" in d["insp"]
    red = (d["col"] == (255, 40, 40)).all(1)
    assert red.sum() == 1  # the colliding agent's predicted box at that step


def test_events_jump_and_select(app):
    run = app.run
    if not run.events:
        pytest.skip("no events in this run")
    e = run.events[0]
    app.jump_to_event(e)
    wait_for(lambda: app.view.frame == e.start - run.frames[0])
    assert app.view.selected_agent == e.agent
    assert len(app.event_btns) == len(run.events)


def test_compare_ghost(app):
    app.compare_dd.value = "MinCost"
    wait_for(lambda: app.compare is not None and "ghost" in app.compare_md.content, timeout=60)
    assert app.compare.policy == "mincost"
    d = app.frame_arrays(20)
    assert ((d["col"] == (255, 120, 255)).all(1)).sum() == 1
    app.compare_dd.value = "none"


def test_whatif_drag_repredicts_and_resets(app):
    app.frame_slider.value = 60
    wait_for(lambda: app.view.frame == 60)
    before = app.run.predictions[60]
    xy = app.run.sdv[60, :2] + np.array([0.0, 3.0])
    pred = app.drag("SDV", xy, float(app.run.sdv[60, 2]))
    assert not np.allclose(pred.plans_xy, before.plans_xy)
    assert np.linalg.norm(pred.plans_xy[:, 0] - xy, axis=-1).max() < 3.0
    assert app.current_prediction() is pred
    aid = int(app.run.predictions[60].agent_ids[0])
    pa = app.drag(f"agent {aid}", app._object_pose(f"agent {aid}")[0] + 5.0, 0.0)
    assert pa is app.current_prediction()
    app.reset_whatif()
    assert app.current_prediction() is app.run.predictions[60]


def test_exports(app, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rrd = app.export_recording()
    mcap = app.export_scene()
    assert (tmp_path / rrd).stat().st_size > 0 and (tmp_path / mcap).stat().st_size > 0


def test_scenes_from_a_folder(tmp_path):
    from core.scene_log import write_scene
    from tests.conftest import scene

    write_scene(scene(3), tmp_path / "a.mcap")
    got = scenes_from(["synth:9"], tmp_path)
    assert got == {"synth:9": "synth:9", "a.mcap": str(tmp_path / "a.mcap")}


CHROMIUM = "/usr/bin/chromium"


@pytest.mark.skipif(
    not os.path.exists(CHROMIUM), reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_end_to_end_in_chromium(app, tmp_path):
    from playwright.sync_api import sync_playwright

    url = f"http://127.0.0.1:{app.server.get_port()}"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.wait_for_selector("text=Frame", timeout=30000)
        wait_for(lambda: len(app.server.get_clients()) > 0)
        time.sleep(2.0)
        shot0 = tmp_path / "0.png"
        page.screenshot(path=str(shot0))
        start = app.view.frame
        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(5):
            page.keyboard.press("ArrowRight")
        wait_for(lambda: app.view.frame != start)
        page.get_by_text("expert 3", exact=True).click()
        wait_for(lambda: app.expert_cb[3].value is False)
        if app.event_btns:
            page.get_by_role("button", name=app.event_btns[0].label).click()
            e = sorted(app.run.events, key=lambda e: e.start)[0]
            wait_for(lambda: app.view.frame == e.start - app.run.frames[0])
        time.sleep(1.5)
        shot1 = tmp_path / "1.png"
        page.screenshot(path=str(shot1))
        browser.close()
    assert shot0.read_bytes() != shot1.read_bytes()
    keep = Path(__file__).resolve().parents[1] / "recordings"
    if keep.is_dir():
        shutil.copy(shot1, keep / "ui_e2e.png")
