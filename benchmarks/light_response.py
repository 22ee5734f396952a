"""Does the planner read the traffic lights? (#27: "the network stops on green")

At the log's own states 8-40 m before the SDV's stop line in signalised-intersection scenes
(every 0.5 s, the log's history as logged), the network's plans with every light of the
scene set red, then every light set green, nothing else changed: the most probable plan's
distance in 4.5 s and the probability-weighted one under each, and how often green takes
the most probable plan 5 m or more further than red. A planner that reads its light plans
to stop on red and to drive on on green; one that ignores it plans the same under both.

Beside it, the logged light: the log's own 4.5 s distance at the states where the SDV's
light is red and where it is green (how much the light decides in the data), and the most
probable plan's at the same states. Then the same for the states where the log stands
(under 0.5 m/s) within 40 m before its line: there its own speed cannot tell a planner
whether to go, only the light can.

    python benchmarks/light_response.py [--checkpoint C] [--scenes synth:300000..300160]

The SDV's stop line is the end of the lit lane the log passes closest to (within 2 m). Of
`--scenes`, only the signalised-intersection family's are used.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from core.evaluation import family_of
from core.plugins import load_planner
from core.scene import LightState
from core.sources import load_scene
from spn_viz.cli import _scene_uris


def stop_line(scene) -> tuple[int, np.ndarray, int] | None:
    """(light row, stop line point, the frame the log passes it) of the SDV's light, or None
    where the log passes no lit lane's end within 2 m."""
    m, xy = scene.map, scene.sdv.xy[0]
    best = None
    for row, lane in enumerate(scene.lights.lane_ids):
        for e in np.flatnonzero(m.lane_id == lane):
            end = m.points[m.starts[e + 1] - 1]
            d = np.linalg.norm(xy - end, axis=1)
            d[~scene.sdv.valid[0]] = np.inf
            if best is None or d.min() < best[0]:
                best = (float(d.min()), row, end, int(d.argmin()))
    if best is None or best[0] > 2.0:
        return None
    return best[1:]


def all_lights(scene, state: LightState):
    st = np.full_like(scene.lights.state, int(state))
    return scene.replace(lights=dataclasses.replace(scene.lights, state=st))


def distances(pred) -> tuple[float, float]:
    """(the most probable plan's, the probability-weighted) distance over the horizon, m."""
    d = np.linalg.norm(pred.plans_xy[:, -1] - pred.plans_xy[:, 0], axis=1)
    return float(d[int(np.argmax(pred.plan_probs))]), float(pred.plan_probs @ d)


def states(scene, planner):
    """Per log state 0-40 m before the stop line: (logged light, the log's 4.5 s distance,
    top and expected distance as logged, under all red, under all green, distance to the
    line m, the log's speed m/s)."""
    line = stop_line(scene)
    if line is None:
        return []
    row, end, passed = line
    xy = scene.sdv.xy[0]
    red, green = all_lights(scene, LightState.RED), all_lights(scene, LightState.GREEN)
    out = []
    for f in range(10, min(passed, scene.num_frames - 46), 5):
        to_line, v = float(np.linalg.norm(xy[f] - end)), float(scene.sdv.speed[0, f])
        if not (8.0 < to_line < 40.0 or (to_line < 40.0 and v < 0.5)):
            continue
        log = float(np.linalg.norm(xy[f + 45] - xy[f]))
        out.append((
            int(scene.lights.state[row, f]), log,
            *distances(planner.plan(scene, f)),
            *distances(planner.plan(red, f)),
            *distances(planner.plan(green, f)),
            to_line, v,
        ))  # fmt: skip
    return out


def report(r: np.ndarray, what: str) -> None:
    light, log, top, _, red_top, red_exp, green_top, green_exp = r[:, :8].T
    print(f"{what}, every light red against every light green, nothing else changed:")
    print(f"  most probable plan in 4.5 s: red {red_top.mean():.1f} m, green {green_top.mean():.1f} m"
          f" (median |difference| {np.median(np.abs(green_top - red_top)):.2f} m;"
          f" green 5 m or more further in {(green_top - red_top >= 5).mean():.0%})")  # fmt: skip
    print(f"  probability-weighted: red {red_exp.mean():.1f} m, green {green_exp.mean():.1f} m")
    print("  as logged:")
    for name, st in (("red", LightState.RED), ("green", LightState.GREEN)):
        m = light == int(st)
        if m.any():
            print(f"    the SDV's light {name} ({m.sum()} states): the log drives {log[m].mean():.1f} m"
                  f" in 4.5 s, the most probable plan {top[m].mean():.1f} m")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--scenes", default="synth:300000..300160")
    a = ap.parse_args()
    planner = load_planner(a.checkpoint, policy="mincost")
    rows, scenes = [], 0
    for uri in _scene_uris(a.scenes):
        scene = load_scene(uri)
        if family_of(scene) != "signalised_intersection":
            continue
        got = states(scene, planner)
        scenes += bool(got)
        rows += got
    if not rows:
        raise SystemExit(f"{a.scenes}: no signalised-intersection state before a stop line")
    r = np.array(rows)
    approach, standing = r[r[:, 8] > 8.0], r[r[:, 9] < 0.5]
    print(f"{scenes} signalised scenes")
    if len(approach):
        report(approach, f"{len(approach)} log states 8-40 m before the SDV's stop line")
    if len(standing):
        report(standing, f"{len(standing)} log states standing within 40 m before it")


if __name__ == "__main__":
    main()
