"""The web debugger: server-side frame update (target <= 2 ms with 60 agents, 10 plans and
every prediction), scrub latency in headless Chromium from a slider key press to the redrawn
scene (<= 100 ms), and `spn-viz demo` from start to a served page (<= 10 s).

    python benchmarks/bench_ui.py      (needs Debian's chromium for the browser figure)
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
import urllib.request


def frame_update() -> None:
    from spn_viz.ui import serve

    app = serve({"busy": "synth:33?family=curved_road"}, None, port=8870, block=False)
    app.pred_floor.value = 0.0  # every mode of every predicted agent
    time.sleep(0.3)
    idx = range(20, 220)
    boxes = [int(app.run.agents_valid[:, i].sum()) for i in idx]
    preds = [app.run.predictions[i].agent_xy.shape[0] * 5 for i in idx]
    ts = [app.render(i) for i in idx]
    ms = statistics.median(ts)
    print(
        f"ui: server-side frame update, {statistics.median(boxes):.0f} agent boxes, 10 plans, "
        f"{statistics.median(preds):.0f} predicted trajectories: {ms:.2f} ms median; target <= 2 ms: "
        f"{'PASS' if ms <= 2 else 'FAIL'}"
    )
    browser_scrub(app)
    app.server.stop()


def browser_scrub(app) -> None:
    chromium = "/usr/bin/chromium"
    if not os.path.exists(chromium):
        print("ui: scrub latency: skipped (no /usr/bin/chromium)")
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=chromium, args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        page = b.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"http://127.0.0.1:{app.server.get_port()}")
        page.wait_for_selector("text=Frame", timeout=30000)
        time.sleep(2.0)
        slider = page.get_by_role("slider").first
        slider.focus()
        raf = "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"
        lat, srv, idle = [], [], []
        for _ in range(30):
            want = app.view.frame + 1
            t0 = time.perf_counter()
            page.keyboard.press("ArrowRight")
            while app.view.frame != want and time.perf_counter() - t0 < 2:
                time.sleep(0.001)
            t1 = time.perf_counter()
            page.evaluate(raf)  # two animation frames: the client applied the update and painted
            lat.append((time.perf_counter() - t0) * 1e3)
            srv.append((t1 - t0) * 1e3)
            time.sleep(0.3)
            t2 = time.perf_counter()
            page.evaluate(raf)  # the same with nothing new: the page's own paint time
            idle.append((time.perf_counter() - t2) * 1e3)
        b.close()
    ms = statistics.median(lat)
    print(
        f"ui: scrub latency in headless Chromium (key press to redrawn scene): {ms:.0f} ms median "
        f"(key press to server redraw {statistics.median(srv):.0f} ms; two idle animation frames "
        f"alone {statistics.median(idle):.0f} ms); target <= 100 ms: {'PASS' if ms <= 100 else 'FAIL'}"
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
    frame_update()
    if "--no-demo" not in sys.argv:
        demo_start()
