"""Take the README's screenshot of the debugger (docs/demo.png) in headless Chromium.

python benchmarks/screenshot.py
"""

from __future__ import annotations

import time
from pathlib import Path

from spn_viz.ui import default_scenes, serve


def main() -> None:
    from playwright.sync_api import sync_playwright

    app = serve(default_scenes(), None, port=8890, block=False)
    app.frame_slider.value = 60
    time.sleep(0.5)
    out = Path(__file__).resolve().parents[1] / "docs" / "demo.png"
    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path="/usr/bin/chromium", args=["--no-sandbox", "--use-gl=swiftshader"]
        )
        page = b.new_page(viewport={"width": 1500, "height": 950})
        page.goto(f"http://127.0.0.1:{app.server.get_port()}")
        page.wait_for_selector("text=Frame", timeout=30000)
        time.sleep(3.0)
        app.request_frame(60)
        time.sleep(2.0)
        page.screenshot(path=str(out))
        b.close()
    app.server.stop()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
