"""The debugger shared by a team through a day: tabs opened, used and closed, again and
again, against one `spn-viz serve` (its default 8 scenes, the shipped checkpoint), in
Debian's Chromium on loopback.

For each N (tabs at once), a fresh server in its own process and `--cycles` cycles of: open
N tabs together, wait until every tab shows its run (the time is printed), in each tab scrub
10 frames with the slider's keys and switch to another scene through the Scene dropdown
(waiting for its run), twice, then close them all. After each cycle, once the tabs are gone, the
server's resident memory (RSS) and thread count are printed. Target: after 10 cycles of 6
tabs, the RSS within 60 MB of its RSS after the first cycle.

    python benchmarks/bench_tabs.py [--tabs 1,4,8,6] [--cycles 10]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import urllib.request

import psutil

CHROMIUM = "/usr/bin/chromium"
LABELS = [f"synth:{i}" for i in range(8)]  # the default scenes' labels start so


def start_server(port: int) -> subprocess.Popen:
    code = f"from spn_viz.debugger import default_scenes, serve; serve(default_scenes(), None, port={port})"
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    t0 = time.time()
    while time.time() - t0 < 60:
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=1).read()
            return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"the server on port {port} did not start in 60 s")


def shows_run(page, scene_id: str | None = None) -> bool:
    """The tab shows a run: the run line ("frames lo–hi, n events") is on the page, and
    (given) the scene line names `scene_id`."""
    from playwright.sync_api import Error as PlaywrightError

    try:  # a tab too busy drawing to answer in time has not shown it yet
        text = page.inner_text("body", timeout=5000)
    except PlaywrightError:
        return False
    return "events (" in text and (scene_id is None or scene_id in text)


def wait_all(pages, cond, timeout: float, what: str) -> float:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if all(cond(p) for p in pages):
            return time.time() - t0
        time.sleep(0.1)
    raise SystemExit(f"{what} not reached in {timeout:.0f} s")


def settle(proc: psutil.Process, port: int) -> tuple[float, int]:
    """The server's (RSS MB, threads) once every tab has gone and its memory was released."""
    time.sleep(4.0)  # the disconnects, then the release a second after the last
    return proc.memory_info().rss / 2**20, proc.num_threads()


def cycle(browser, port: int, n: int, k: int) -> float:
    pages = [browser.new_page(viewport={"width": 1280, "height": 800}) for _ in range(n)]
    for p in pages:
        p.goto(f"http://127.0.0.1:{port}")
    shown = wait_all(pages, shows_run, 300, f"{n} tabs showing their run")
    for switch in range(2):  # two scene switches a tab: 6 tabs visit every scene each cycle
        seeds = [(1 + k + 2 * i + switch) % len(LABELS) for i in range(n)]
        for p, seed in zip(pages, seeds):
            p.get_by_role("slider").first.focus()
            for _ in range(10):
                p.keyboard.press("ArrowRight")
            p.get_by_role("combobox", name="Scene").click()
            p.get_by_role("option", name=LABELS[seed], exact=False).first.click()
        ids = [f"synth-{seed:06d}" for seed in seeds]
        wait_all(list(zip(pages, ids)), lambda pi: shows_run(*pi), 300, "every tab on its scene")
    for p in pages:
        p.close()
    return shown


def series(browser, n: int, cycles: int, port: int) -> list[float]:
    server = start_server(port)
    proc = psutil.Process(server.pid)
    rss0, th0 = proc.memory_info().rss / 2**20, proc.num_threads()
    print(f"tabs {n}: server started, RSS {rss0:.0f} MB, {th0} threads", flush=True)
    out = []
    try:
        for k in range(cycles):
            shown = cycle(browser, port, n, k)
            rss, threads = settle(proc, port)
            out.append(rss)
            print(
                f"tabs {n}, cycle {k + 1}: every tab showed its run in {shown:.1f} s; after "
                f"closing: RSS {rss:.0f} MB ({rss - out[0]:+.0f} MB on cycle 1), {threads} "
                "threads",
                flush=True,
            )
    finally:
        server.kill()
        server.wait()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tabs", default="1,4,8,6", help="tabs at once, one series each")
    ap.add_argument("--cycles", type=int, default=10)
    ap.add_argument("--port", type=int, default=8960)
    args = ap.parse_args()
    if not os.path.exists(CHROMIUM):
        print("tabs: skipped (no /usr/bin/chromium)")
        return
    from playwright.sync_api import sync_playwright

    results = {}
    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        for i, n in enumerate(int(x) for x in args.tabs.split(",")):
            results[n] = series(b, n, args.cycles, args.port + i)
        b.close()
    for n, rss in results.items():
        grew = rss[-1] - rss[0]
        line = (
            f"tabs {n}: RSS after cycle 1 {rss[0]:.0f} MB, after cycle {len(rss)} "
            f"{rss[-1]:.0f} MB ({grew:+.0f} MB)"
        )
        if n == 6 and len(rss) >= 10:
            line += f"; target within 60 MB: {'PASS' if abs(grew) <= 60 else 'FAIL'}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
