"""Rerun logging of a 200-frame closed-loop run with 60+ agents, after simulation
(target <= 0.5 s, file <= 20 MB).

    python benchmarks/bench_recording.py
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import torch

from core.metrics import evaluate_run
from core.planner import Planner
from core.sim import simulate
from core.synth import generate
from spn_viz.recording import record


def main() -> None:
    torch.set_num_threads(2)
    scene = generate(33, "curved_road")  # 80 agents
    run = simulate(scene, Planner.from_pretrained("mincostcc"), "closed_loop", start=10, end=209)
    run = dataclasses.replace(run, events=evaluate_run(run).events)
    agents = int(run.agents_valid.any(1).sum())
    with tempfile.TemporaryDirectory() as d:
        ts = []
        for k in range(3):
            t0 = time.perf_counter()
            path = record(run, Path(d) / f"r{k}.rrd")
            ts.append(time.perf_counter() - t0)
        size = path.stat().st_size
    t = statistics.median(ts)
    print(
        f"recording: {len(run.frames)} frames, {agents} agents: {t:.2f} s (median of 3), {size / 1e6:.1f} MB; "
        f"target <= 0.5 s and <= 20 MB: {'PASS' if t <= 0.5 and size <= 20e6 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
