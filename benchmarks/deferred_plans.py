"""How often the chosen plan defers its acceleration on the real samples (#27).

Closed loop under MinCostCC with log-replay agents, at each frame where the SDV is
2 m/s or more slower than the log: does the chosen plan hold the SDV's speed (within
0.5 m/s at 2 s) and only then speed up (more than 3 m/s by 4.5 s)? Executed half a second at
a time, such a plan holds again at the next frame: the habit the model card's "v27" found
behind its losses at AV2 0a1e6f0a and nuScenes 0103. Prints, per checkpoint and sample,
deferring frames / slow frames.

    python benchmarks/deferred_plans.py core/weights/spn_small.safetensors docs/candidates/v24s3.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from model_figures import SHARED, real_uris

from core.errors import SpnVizError
from core.planner import Planner
from core.sim import simulate
from core.sources import load_scene

SLOWER = 2.0  # m/s under the log's speed
HOLD = 0.5  # m/s: the plan's speed at 2 s within this of the SDV's now
GAIN = 3.0  # m/s: the plan's speed at 4.5 s more than this over the SDV's now


def short(uri: str) -> str:
    """A sample's name in a line: nuScenes `scene-0061`, AV2 the log id's first 8 digits."""
    stem = Path(uri.split(":", 1)[1]).stem
    return stem.rsplit("_", 1)[-1] if stem.startswith("sd_") else stem[:8]


def deferring(scene, planner) -> tuple[int, int]:
    """(frames whose chosen plan defers, frames the SDV is SLOWER under the log)."""
    run = simulate(scene, planner)
    slow = defer = 0
    for pred, sdv in zip(run.predictions, run.sdv, strict=False):
        if scene.sdv.speed[0, pred.frame] - sdv[3] < SLOWER:
            continue
        slow += 1
        speed = pred.plans_speed[pred.selected]
        defer += bool(speed[19] < sdv[3] + HOLD and speed[44] > sdv[3] + GAIN)
    return defer, slow


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    args = ap.parse_args()
    uris = real_uris()
    if not uris:
        sys.exit(f"error: no real samples under {SHARED}")
    try:
        scenes = [(u, load_scene(u)) for u in uris]
        for path in args.checkpoints:
            planner = Planner.from_checkpoint(path, "mincostcc")
            cells, total = [], np.zeros(2, int)
            for uri, scene in scenes:
                d, s = deferring(scene, planner)
                total += (d, s)
                cells.append(f"{short(uri)} {d}/{s}")
            print(f"{path}: {total[0]}/{total[1]} in all; " + "; ".join(cells), flush=True)
    except SpnVizError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
