"""Where the estimated contacts at parked trucks come from (#27): for each parked-truck
scene, MinCostCC closed loop (log-replay agents), the SDV's least lateral clearance to the
parked vehicle while beside it (centre offset less both half widths, in the vehicle's
frame: a yawed SDV's corner can touch at a small positive figure), the log's own clearance
there, the SDV's speed, and whether the run has an estimated contact with that vehicle.

    python benchmarks/parked_clearance.py [--checkpoint C] [--scenes synth:600000..600500]

Of `--scenes`, only the parked-truck family's are driven. Prints a line a scene and, at the
end, the contacts and the median clearances (SDV against the log's).
"""

from __future__ import annotations

import argparse

import numpy as np

from core.evaluation import family_of
from core.features import to_frame
from core.metrics import evaluate_run
from core.plugins import load_planner
from core.sim import simulate
from core.sources import load_scene
from spn_viz.cli import _scene_uris


def passes(scene, run) -> list[tuple[int, float, float, float]]:
    """Per parked vehicle the SDV drove beside: (agent id, SDV clearance m, the log's, SDV
    mean speed there m/s)."""
    ag, sdv_len, sdv_w = scene.agents, scene.sdv.size[0, 0], scene.sdv.size[0, 1]
    out = []
    for a in np.flatnonzero((ag.speed.max(1) < 0.05) & (ag.size[:, 0] > 6.5) & ag.valid[:, 0]):
        pose = np.array([*ag.xy[a, 0], ag.yaw[a, 0]])
        length, width = ag.size[a]
        sim = to_frame(run.sdv[:, :2], pose)
        log = to_frame(scene.sdv.xy[0, run.frames], pose)
        beside, log_beside = (np.abs(p[:, 0]) < length / 2 + sdv_len / 2 for p in (sim, log))
        if not beside.any() or not log_beside.any() or np.abs(log[:, 1]).min() > 6:
            continue  # not on the SDV's way, or never reached
        gap = width / 2 + sdv_w / 2
        out.append((
            int(ag.ids[a]),
            float(np.abs(sim[beside, 1]).min() - gap),
            float(np.abs(log[log_beside, 1]).min() - gap),
            float(run.sdv[beside, 3].mean()),
        ))  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    ap.add_argument("--scenes", default="synth:600000..600500")
    args = ap.parse_args()
    planner = load_planner(args.checkpoint, "mincost").with_policy("mincostcc")
    rows, contacts, scenes = [], 0, 0
    for uri in _scene_uris(args.scenes):
        scene = load_scene(uri)
        if family_of(scene) != "parked_truck":
            continue
        scenes += 1
        run = simulate(scene, planner, "closed_loop")
        hit = {e.agent for e in evaluate_run(run).events if e.kind == "estimated_contacts"}
        for aid, clear, log_clear, speed in passes(scene, run):
            rows.append((clear, log_clear, aid in hit))
            contacts += aid in hit
            print(
                f"{uri:16s} agent {aid:3d}: SDV clearance {clear:+.2f} m (log {log_clear:+.2f})"
                f" at {speed:4.1f} m/s{'  CONTACT' if aid in hit else ''}",
                flush=True,
            )
    c = np.array(rows, float).reshape(-1, 3)
    print(
        f"{scenes} parked-truck scenes, {len(c)} passes, {contacts} estimated contacts with the"
        f" parked vehicle; median clearance SDV {np.median(c[:, 0]):+.2f} m, log"
        f" {np.median(c[:, 1]):+.2f} m; passes under 0.1 m: {int((c[:, 0] < 0.1).sum())}"
    )


if __name__ == "__main__":
    main()
