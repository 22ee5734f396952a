"""The web debugger: server-side frame update (target <= 2 ms with ~70 agents, 10 plans and
every prediction; three passes over 200 frames of a run prepared ahead, the best pass's
median); scrub latency in headless Chromium, from a key press on the frame slider
to the redrawn scene, against the floor measured in the same run on the same page (a slider
whose callback moves one trivial node): target <= 1.3x the floor, and the server's part
(key press to the scene redrawn on the server) <= 20 ms; `spn-viz demo` from start to a
served page (<= 10 s).

    python benchmarks/bench_ui.py      (needs Debian's chromium for the browser figures)
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
import urllib.request

import numpy as np

CHROMIUM = "/usr/bin/chromium"
RAF = "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"


def main() -> None:
    from playwright.sync_api import sync_playwright

    from spn_viz.debugger import serve

    app = serve({"busy": "synth:33?family=curved_road"}, None, port=8870, block=False)
    if not os.path.exists(CHROMIUM):
        print("ui: skipped (no /usr/bin/chromium; a session needs a browser tab)")
        return
    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        page = b.new_page(viewport={"width": 1600, "height": 1000})
        page.goto(f"http://127.0.0.1:{app.server.get_port()}")
        (s,) = app.wait_for_sessions(1)
        while s.state.run is None or s.last_update_ms == 0:
            time.sleep(0.1)
        page.wait_for_selector("text=Frame", timeout=30000)
        t0 = time.perf_counter()
        if hasattr(s, "prepared"):  # (an older spn-viz, measured with this script, has not)
            while s.prepared[0] != s.state.generation and time.perf_counter() - t0 < 60:
                time.sleep(0.05)  # scrubbing a run whose frames are prepared ahead
            n = len(s.state.run.frames)
            print(f"ui: the run's {n} frames prepared ahead in {s.prepared[1]:.2f} s")
        else:
            time.sleep(2.0)
        time.sleep(1.0)
        frame_update(s, page)
        s.agents.floor.value = 0.05
        scrub(s, page)
        b.close()
    app.server.stop()


def frame_update(s, page) -> None:
    """The server's time to update a frame, with the page frozen (Chrome DevTools Protocol)
    so that the browser's software rendering does not share the 2 cores meanwhile."""
    s.agents.floor.value = 0.0  # every mode of every predicted agent
    time.sleep(0.5)
    cdp = page.context.new_cdp_session(page)
    cdp.send("Page.setWebLifecycleState", {"state": "frozen"})
    time.sleep(0.3)
    run = s.state.run
    frames = [int(f) for f in run.frames[10:210]]
    boxes = [int(run.agents_valid[:, s.state.index()].sum())]
    passes = []
    for p in range(3):  # the best of three passes' medians: the code's cost, not the noise
        ts = []
        for f in frames:
            ts.append(s.render(f))
            if p == 0:
                boxes.append(int(run.agents_valid[:, int(f - run.frames[0])].sum()))
        passes.append(statistics.median(ts))
    cdp.send("Page.setWebLifecycleState", {"state": "active"})
    settle(page)  # the page works through the updates it missed while frozen
    ms = min(passes)
    print(f"ui: frame update, each pass's median: {', '.join(f'{m:.2f}' for m in passes)} ms")
    preds = statistics.median(p.agent_probs.size for p in run.predictions)
    print(
        f"ui: server-side frame update, {statistics.median(boxes):.0f} agent boxes, 10 plans, "
        f"{preds:.0f} predicted trajectories: {ms:.2f} ms median; target <= 2 ms: "
        f"{'PASS' if ms <= 2 else 'FAIL'}"
    )


def settle(page, timeout_s: float = 60.0) -> None:
    """Wait until the page paints two frames quickly three times running."""
    t0, quick = time.perf_counter(), 0
    while quick < 3 and time.perf_counter() - t0 < timeout_s:
        t = time.perf_counter()
        page.evaluate(RAF)
        quick = quick + 1 if time.perf_counter() - t < 0.1 else 0
        time.sleep(0.1)


def scrub(s, page) -> None:
    # the floor: a slider on the same page whose callback moves one trivial node
    node = s.client.scene.add_point_cloud(
        "/bench_floor", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8), point_size=0.1
    )
    done = {"v": -1, "ms": 0.0}
    floor = s.client.gui.add_slider("bench floor", min=0, max=1000, step=1, initial_value=0)

    def moved(_):
        t = time.perf_counter()
        node.points = np.array([[float(floor.value) * 1e-3, 0.0, 0.0]], np.float32)
        done["ms"] = (time.perf_counter() - t) * 1e3
        done["v"] = int(floor.value)

    floor.on_update(moved)
    settle(page)
    sliders = page.get_by_role("slider")
    frame_slider, floor_slider = sliders.first, sliders.last

    def press(slider, want_fn, done_fn):
        slider.focus()
        time.sleep(0.1)
        want = want_fn()
        t0 = time.perf_counter()
        page.keyboard.press("ArrowRight")
        while not done_fn(want) and time.perf_counter() - t0 < 3:
            time.sleep(0.0005)
        t1 = time.perf_counter()
        page.evaluate(RAF)  # two animation frames: the update applied and painted
        lat = (time.perf_counter() - t0) * 1e3
        time.sleep(0.25)
        return lat, (t1 - t0) * 1e3

    s.top.follow_cb.value = True
    # the scene's slider and the floor's pressed in turn, so that the machine's drift (its
    # speed varies by 2x within an hour) weighs on both alike
    scene, base = [], []
    for _ in range(40):
        scene.append(press(frame_slider, lambda: s.state.frame + 1, lambda w: s.rendered[0] == w))
        base.append(press(floor_slider, lambda: done["v"] + 1, lambda w: done["v"] == w))
    lat, srv = (statistics.median(x) for x in zip(*scene))
    flat, fsrv = (statistics.median(x) for x in zip(*base))
    ratio = lat / flat
    print(
        f"ui: scrub latency in headless Chromium, key press to redrawn scene: {lat:.0f} ms median "
        f"(server part {srv:.1f} ms); floor on the same page (one trivial node): {flat:.0f} ms "
        f"(server part {fsrv:.1f} ms); ratio {ratio:.2f}; targets <= 1.3x the floor and server "
        f"part <= 20 ms: {'PASS' if ratio <= 1.3 and srv <= 20 else 'FAIL'}"
    )


def demo_start() -> None:
    exe = os.path.join(os.path.dirname(sys.executable), "spn-viz")
    t0 = time.perf_counter()
    p = subprocess.Popen([exe, "demo"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = None
    try:
        while time.perf_counter() - t0 < 60:
            line = p.stdout.readline()
            if "spn-viz debugger: " in line:
                url = line.split("spn-viz debugger: ")[1].strip()
                break
        while url and time.perf_counter() - t0 < 60:
            try:
                with urllib.request.urlopen(url, timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.05)
        dt = time.perf_counter() - t0
    finally:
        p.terminate()
        p.wait(timeout=10)
    print(
        f"ui: `spn-viz demo` start to a served page: {dt:.1f} s; target <= 10 s: {'PASS' if dt <= 10 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
    if "--no-demo" not in sys.argv:
        demo_start()
