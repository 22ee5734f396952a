"""MCAP scene log write + read of a ~25 s scene with >= 60 agents (target: <= 0.2 s, <= 1 MB).

python benchmarks/bench_scene_log.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from core.scene_log import read_scene, write_scene
from core.synth import generate


def main() -> None:
    scene = generate(33, "curved_road")  # 248 frames (24.7 s), 80 agents
    times, size = [], 0
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scene.mcap"
        for _ in range(5):
            t0 = time.perf_counter()
            write_scene(scene, path)
            read_scene(path)
            times.append(time.perf_counter() - t0)
        size = path.stat().st_size
    t = statistics.median(times)
    print(
        f"scene log: {scene.num_frames} frames ({scene.duration_s:.1f} s), {scene.agents.num_objects} agents: "
        f"write+read {t * 1e3:.0f} ms (median of 5), {size / 1e6:.2f} MB; "
        f"target <= 200 ms and <= 1 MB: {'PASS' if t <= 0.2 and size <= 1e6 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
