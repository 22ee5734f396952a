"""Closed loop: one 20 s scene with the shipped checkpoint (target <= 3 s), and
`spn-viz eval` over 100 scenes x 2 policies with --jobs 2 (target <= 5 min).

    python benchmarks/bench_sim.py [--scenes 100]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch

from core.planner import Planner
from core.sim import simulate
from core.synth import generate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(2)
    scene = generate(200_006)  # stop-and-go, 20+ s
    planner = Planner.from_pretrained("mincostcc")
    simulate(scene, planner, "closed_loop", start=10, end=20)  # warm up
    t0 = time.perf_counter()
    run = simulate(scene, planner, "closed_loop")
    dt = time.perf_counter() - t0
    print(
        f"sim: {scene.id}, {len(run.frames)} frames ({(len(run.frames) - 1) * scene.dt:.1f} s) closed loop "
        f"with MinCostCC: {dt:.2f} s; target <= 3 s: {'PASS' if dt <= 3 else 'FAIL'}"
    )
    exe = os.path.join(os.path.dirname(sys.executable), "spn-viz")
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "eval.json")
        t0 = time.perf_counter()
        subprocess.run(
            [
                exe,
                "eval",
                "--scenes",
                f"synth:300000..{300000 + args.scenes}",
                "--policies",
                "mincost,mincostcc",
                "--jobs",
                "2",
                "--json",
                out,
            ],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        dt = time.perf_counter() - t0
    print(
        f"sim: spn-viz eval, {args.scenes} scenes x 2 policies, --jobs 2: {dt:.0f} s; "
        f"target <= 300 s: {'PASS' if dt <= 300 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
