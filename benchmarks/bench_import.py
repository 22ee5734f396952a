"""Real-data import: each sample in ../shared/data (target: a 20 s real scene in <= 2 s).

python benchmarks/bench_import.py
"""

from __future__ import annotations

import glob
import time
from pathlib import Path

from core import load_scene

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def main() -> None:
    uris = [f"av2:{p}" for p in sorted(glob.glob(str(DATA / "av2/*/*")))]
    uris += [f"l5kit:{DATA / 'l5kit/single_scene.zarr'}"]
    uris += [
        f"scenarionet:{p}" for p in sorted(glob.glob(str(DATA / "scenarionet/nuscenes/*.pkl")))
    ]
    worst = 0.0
    for u in uris:
        t0 = time.perf_counter()
        s = load_scene(u)
        dt = time.perf_counter() - t0
        worst = max(worst, dt / max(s.duration_s / 20.0, 1e-9))
        print(
            f"import: {s.id[:48]:<48} {s.duration_s:5.1f} s, {s.agents.num_objects:4d} agents: {dt * 1e3:6.0f} ms"
        )
    print(
        f"import: worst time per 20 s of scene {worst:.2f} s; target <= 2 s: {'PASS' if worst <= 2 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
