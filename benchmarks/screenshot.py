"""Take the README's screenshots of the debugger in headless Chromium (software WebGL):
docs/demo.png (the default view at the signalised intersection, its lights in view),
docs/ui-inspector.png (a plan's first collision in the
collision inspector, with the ST graph), docs/ui-why.png (why this plan: the cost split),
docs/ui-attribution.png (the Why tab: what the network saw and what the choice depends on,
agents coloured by their removal influence) and docs/ui-resim.png (a stopped vehicle added
ahead, re-simulated from there: the magenta ghost beside the run); and docs/video.png, the
video's frame 40 of `spn-viz video --scene synth:4` (the shipped planner, MinCostCC) as the video draws it.

python benchmarks/screenshot.py
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from spn_viz.debugger import default_scenes, serve

DOCS = Path(__file__).resolve().parents[1] / "docs"


def settle(page, s, seconds: float = 2.5) -> None:
    s.redraw()
    time.sleep(seconds)


def main() -> None:
    from playwright.sync_api import sync_playwright

    app = serve(default_scenes(), None, port=8890, block=False)
    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path="/usr/bin/chromium", args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        page = b.new_page(viewport={"width": 1600, "height": 1000})
        page.goto(f"http://127.0.0.1:{app.server.get_port()}")
        (s,) = app.wait_for_sessions(1)
        while s.state.run is None or s.last_update_ms == 0:
            time.sleep(0.1)
        # viser's client warns that WebGL runs in software (headless Chromium here): true of
        # this machine, not of the tool; closed so that it does not cover the scene
        toast = page.locator(".mantine-Notification-root", has_text="Software WebGL")
        if toast.count():
            toast.locator("button").first.click()
        # the default view at the signalised intersection, its lights in view: the frame
        # where the SDV is nearest to 25 m before a light's bar
        from spn_viz import look

        run = s.state.run
        bars, _ = look.light_geometry(run.scene)
        gap = np.linalg.norm(bars.mean(1)[None] - run.sdv[:, None, :2], axis=-1).min(1)
        s.set_frame(int(run.frames[int(np.argmin(np.abs(gap - 25.0)))]))
        page.mouse.click(300, 950)  # the scene has the focus; nothing there to select
        settle(page, s, 4.0)
        page.screenshot(path=str(DOCS / "demo.png"))
        # the curved road with parked cars: plans that collide
        page.get_by_role("combobox", name="Scene").click()
        page.get_by_role("option", name="synth:7 (curved_road)", exact=True).click()
        while s.state.run is None or not s.state.run.scene.id.endswith("curved_road"):
            time.sleep(0.1)
        run = s.state.run
        i = next(
            (k for k, p in enumerate(run.predictions) if (p.first_collision_step < 45).sum() >= 3),
            12,
        )
        s.set_frame(int(run.frames[i]))
        settle(page, s, 4.0)
        pred = run.predictions[i]
        hit = np.flatnonzero(pred.first_collision_step < 45)
        k = int(pred.selected) if pred.selected in hit else int(hit[0])
        page.get_by_role("tab", name="Inspect").click()
        page.get_by_role("combobox", name="Plan").click()
        page.get_by_role("option", name=str(k), exact=True).click()
        page.get_by_role("button", name="Frame the collision").click()
        settle(page, s, 4.0)
        page.mouse.move(1400, 800)
        page.mouse.wheel(0, 500)  # down to the ST graph
        time.sleep(1.5)
        page.screenshot(path=str(DOCS / "ui-inspector.png"))
        page.mouse.wheel(0, -2000)
        page.get_by_role("tab", name="Plans").click()
        s.top.follow_cb.value = True
        settle(page, s, 4.0)
        page.mouse.move(1400, 800)
        page.mouse.wheel(0, 900)  # the panel's cost split, below the experts' table
        time.sleep(1.5)
        page.screenshot(path=str(DOCS / "ui-why.png"))
        page.mouse.wheel(0, -2000)
        why_shots(page, s)
        b.close()
    app.server.stop()
    video_frame()
    print(f"wrote {', '.join(str(DOCS / n) for n in NAMES)}")


NAMES = (
    "demo.png", "ui-inspector.png", "ui-why.png", "ui-attribution.png", "ui-resim.png",
    "video.png",
)  # fmt: skip
VIDEO_FRAME = 40


def video_frame() -> None:
    """docs/video.png: the video's frame VIDEO_FRAME of `spn-viz video --scene synth:4`
    (960x720; the run starts 1 s in, so it is scene frame 50)."""
    from dataclasses import replace
    from itertools import islice

    from PIL import Image

    from core.fileio import atomic_path
    from core.metrics import evaluate_run
    from core.planner import Planner
    from core.sim import simulate
    from core.sources import load_scene
    from spn_viz.video import render_frames

    run = simulate(load_scene("synth:4"), Planner.from_pretrained("mincostcc"))
    run = replace(run, events=evaluate_run(run).events)  # as `spn-viz video` draws them
    (img,) = islice(render_frames(run), VIDEO_FRAME, VIDEO_FRAME + 1)
    with atomic_path(DOCS / "video.png") as tmp:
        Image.fromarray(img).save(tmp, format="PNG")


def why_shots(page, s) -> None:
    """The Why tab on the lead vehicle that brakes: its attribution, then a stopped vehicle
    added 25 m ahead and the closed loop re-simulated from there."""
    page.get_by_role("combobox", name="Scene").click()
    page.get_by_role("option", name="synth:2 (lead_vehicle_brakes)", exact=True).click()
    while s.state.run is None or not s.state.run.scene.id.endswith("lead_vehicle_brakes"):
        time.sleep(0.1)
    run = s.state.run
    s.set_frame(int(run.frames[0]) + 50)
    s.top.follow_cb.value = True
    page.get_by_role("tab", name="Why").click()
    while not s.why._for or s.why._for[0] is not s.state.prediction():
        time.sleep(0.1)
    settle(page, s, 4.0)
    page.mouse.move(1400, 800)
    page.mouse.wheel(0, 650)  # the panel down to the list
    time.sleep(1.5)
    page.screenshot(path=str(DOCS / "ui-attribution.png"))
    page.mouse.wheel(0, -2000)
    from core.edits import AddStoppedVehicle

    i = s.state.index()
    sdv = run.sdv[i]
    spot = sdv[:2] + 25.0 * np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    s.add_edit(AddStoppedVehicle(float(spot[0]), float(spot[1]), float(sdv[2])))
    s.why.resimulate()
    s.set_frame(int(run.frames[i]) + 30)
    settle(page, s, 4.0)
    page.mouse.move(1400, 800)
    page.mouse.wheel(0, 1400)  # the panel down to the re-simulation
    time.sleep(1.5)
    page.screenshot(path=str(DOCS / "ui-resim.png"))


if __name__ == "__main__":
    main()
