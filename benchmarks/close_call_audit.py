"""Close calls at track boundaries, before and after the fix (issue: metrics without
artefacts). Log replay of a scene set; for every close call, whether it sits on the agent's
first or last observed frame and whether it holds by the agent's logged velocity there; the
same with the old velocity (np.gradient over every frame, the (0, 0) of frames where the
agent is not observed included), measured in the same run.

    python benchmarks/close_call_audit.py --scenes synth:600000..600100
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import metrics  # noqa: E402
from core.evaluation import log_run  # noqa: E402
from core.synth import generate  # noqa: E402


def _old_velocity(run) -> np.ndarray:
    f = run.agents_xy.shape[1]
    return np.gradient(run.agents_xy, run.scene.dt, axis=1) if f > 1 else 0 * run.agents_xy


def _really(run, e) -> bool:
    i = int(np.flatnonzero(run.frames == e.start)[0])
    a = int(np.flatnonzero(run.scene.agents.ids == e.agent)[0])
    h = run.sdv[i, 2]
    d = run.agents_xy[a, i] - run.sdv[i, :2]
    gap = d[0] * np.cos(h) + d[1] * np.sin(h) - run.scene.sdv.size[0, 0] / 2
    gap -= run.scene.agents.size[a, 0] / 2
    vel = run.scene.agents.velocity[a, run.frames[i]]
    closing = run.sdv[i, 3] - (vel[0] * np.cos(h) + vel[1] * np.sin(h))
    ttc = max(gap, 0) / closing if closing > 0 else np.inf
    v = run.sdv[i, 3]
    thw = max(gap, 0) / v if v > metrics.HEADWAY_MIN_SPEED else np.inf
    return bool(ttc < metrics.TTC_S + 1e-6 or thw < metrics.HEADWAY_S + 1e-6)


def audit(seeds: range) -> dict:
    out = {"old": [], "new": []}
    for seed in seeds:
        run = log_run(generate(seed))
        for which in ("old", "new"):
            if which == "old":
                with mock.patch.object(metrics, "agent_velocity", _old_velocity):
                    evs = metrics.close_calls(run).events
            else:
                evs = metrics.close_calls(run).events
            for e in evs:
                a = int(np.flatnonzero(run.scene.agents.ids == e.agent)[0])
                seen = np.flatnonzero(run.scene.agents.valid[a])  # its whole track
                edge = e.start in (int(seen.min()), int(seen.max()))
                d = np.linalg.norm(
                    run.agents_xy[a, run.frames == e.start][0]
                    - run.sdv[run.frames == e.start][0, :2]
                )
                out[which].append(
                    {"seed": seed, "frame": e.start, "agent": e.agent, "edge": edge,
                     "real": _really(run, e), "distance_m": float(d), "value": e.value}
                )  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default="synth:600000..600100")
    a, _, b = ap.parse_args().scenes.partition(":")[2].partition("..")
    res = audit(range(int(a), int(b)))
    for which in ("old", "new"):
        evs = res[which]
        edge = [e for e in evs if e["edge"]]
        print(
            f"{which}: {len(evs)} close calls on log replay; {len(edge)} at an agent's first or "
            f"last observed frame, {sum(not e['real'] for e in edge)} of them not within the "
            f"thresholds by the logged velocity; {sum(not e['real'] for e in evs)} not within "
            "them in all"
        )
        for e in sorted(edge, key=lambda e: e["value"])[:5]:
            print(
                f"  synth:{e['seed']} frame {e['frame']} agent {e['agent']}: "
                f"{e['value']:.3f} s at {e['distance_m']:.0f} m (real: {e['real']})"
            )


if __name__ == "__main__":
    main()
