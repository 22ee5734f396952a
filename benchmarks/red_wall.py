"""A prototype selector, measured: MinCostCC with a red light's stop line as a wall (#27).

MinCostCC weighs each plan's first predicted collision; a plan that runs a red light costs
it nothing. Here a plan's "first collision" step is the sooner of its first predicted
collision and the step its front crosses a stop line that is red at the frame predicted
from (`spn_viz.look.red_crossing_s`, the red-light metric's definition on the plan). Not the
shipped policy: a measurement of what such a check would do, against plain MinCostCC, on
the same scenes and checkpoint (closed loop, log-replay agents).

    python benchmarks/red_wall.py --checkpoint docs/candidates/v18s3.safetensors
        [--scenes "synth:3100000..3100100?family=signalised_intersection"] [--jobs 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp

import numpy as np

from core.metrics import evaluate_run
from core.plugins import load_planner
from core.policy import decided
from core.sim import simulate
from core.sources import load_scene
from spn_viz import look
from spn_viz.cli import _scene_uris

_P = {}


def walled(planner):
    """`planner` (MinCostCC) whose decisions count crossing a red stop line as a collision
    at the crossing step."""
    plain = planner.decide

    def decide(scene, pred):
        d = plain(scene, pred)
        step = d.first_collision_step.copy()
        agent = d.colliding_agent.copy()
        for k in range(d.num_plans):
            t = look.red_crossing_s(scene, d, k)
            if t is not None and int(round(t / scene.dt)) - 1 < step[k]:
                step[k], agent[k] = int(round(t / scene.dt)) - 1, -1
        costs = -d.plan_probs - planner.policy.alpha * step
        return decided(d, costs, step, agent, f"{planner.policy}+red-wall")

    planner.decide = decide
    return planner


def _init(checkpoint):
    import torch

    torch.set_num_threads(1)
    _P["plain"] = load_planner(checkpoint, "mincostcc")
    _P["wall"] = walled(load_planner(checkpoint, "mincostcc"))


def _one(uri):
    scene = load_scene(uri)
    out = {}
    for name in ("plain", "wall"):
        run = simulate(scene, _P[name], "closed_loop")
        ev = evaluate_run(run)
        kinds = {e.kind for e in ev.events}
        out[name] = (
            "red_light_violations" in kinds,
            "estimated_contacts" in kinds,
            "passiveness" in kinds,
            ev.values.get("progress", np.nan),
        )
    return uri, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    ap.add_argument("--scenes", default="synth:3100000..3100100?family=signalised_intersection")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    uris = list(_scene_uris(args.scenes))
    with mp.get_context("fork").Pool(args.jobs, _init, (args.checkpoint,)) as pool:
        rows = list(pool.imap(_one, uris))
    for name, label in (("plain", "MinCostCC"), ("wall", "MinCostCC + red wall")):
        r = np.array([o[name][:3] for _, o in rows], bool)
        prog = np.array([o[name][3] for _, o in rows], float)
        print(
            f"{label:22s} {len(rows)} scenes: a red light run in {int(r[:, 0].sum())}, a contact"
            f" in {int(r[:, 1].sum())}, passive in {int(r[:, 2].sum())}; mean progress"
            f" {np.nanmean(prog):.2f}"
        )


if __name__ == "__main__":
    main()
