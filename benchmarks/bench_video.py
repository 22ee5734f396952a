"""`spn-viz video` on a 20 s scene (#26's target: <= 15 s on this machine), end to end as a
user runs it (the CLI in a fresh process: start-up, simulation, drawing, encoding), and its
parts in this process: frames drawn per second, encoding per frame.

    python benchmarks/bench_video.py [--scene synth:2] [--size 960x720]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="synth:2")
    ap.add_argument("--size", default="960x720")
    args = ap.parse_args()
    from core.planner import Planner
    from core.sim import simulate
    from core.sources import load_scene
    from spn_viz.video import VideoOptions, render_frames, write_video

    scene = load_scene(args.scene)
    seconds = (scene.num_frames - 1) * scene.dt
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in (".mp4", ".gif"):
            out = Path(tmp) / f"run{fmt}"
            cmd = [sys.executable, "-m", "spn_viz.cli", "video", "--scene", args.scene,
                   "--out", str(out), "--size", args.size]  # fmt: skip
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            wall = time.perf_counter() - t0
            print(f"spn-viz video {fmt} of {scene.id} ({seconds:.1f} s, {args.size}): "
                  f"{wall:.1f} s end to end (target 15 s: {'met' if wall <= 15 else 'NOT met'}), "
                  f"{out.stat().st_size / 1e6:.1f} MB")  # fmt: skip
        w, h = (int(x) for x in args.size.split("x"))
        options = VideoOptions(w, h)
        t0 = time.perf_counter()
        run = simulate(scene, Planner.from_pretrained("mincostcc"), "closed_loop")
        sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        n = sum(1 for _ in render_frames(run, options))
        draw = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_video(run, Path(tmp) / "again.mp4", options)
        both = time.perf_counter() - t0
    print(f"  simulation {sim:.2f} s; drawing {1e3 * draw / n:.1f} ms a frame ({n} frames); "
          f"encoding H.264 {1e3 * max(both - draw, 0) / n:.1f} ms a frame")  # fmt: skip


if __name__ == "__main__":
    main()
