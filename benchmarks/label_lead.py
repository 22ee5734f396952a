"""Where a round's DAgger states are against the log, and how far their labels drive (#27).

For each state, its lead on the log: how far along the log's path it is ahead of the log at
its frame (`core.training.lead_on_log`, as passiveness measures "behind the log"; AHEAD_M,
1 m, or more ahead; as far behind; else level). For each rejoin
label, and each "ahead" label (`--dagger-ahead`: the log's path at the log's pace, the lead
kept), of a state moving at 1 m/s or more: the distance the label drives in its first 2 s
over what the SDV's own speed covers in 2 s. Under 1 the label slows the SDV, and from ahead
of the log the rejoin gives the lead back (the model card's "v27"). Real and synthetic
states apart; `--scenes N` samples N synthetic scenes.

    python benchmarks/label_lead.py --states runs/v24s3/dagger_states.npz --scenes 200
    python benchmarks/label_lead.py --states S \
        --config v28=retime,safe,hold,clearance=0.3,brake,brake_moving,ahead
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from label_counts import FAMILIES, parse_config

from core.errors import SpnVizError
from core.sources import load_scene
from core.synth import generate
from core.training import (
    AHEAD_M,
    dagger_label,
    lead_on_log,
    read_states,
    rejoining_target,
)

GROUPS = ("ahead", "level", "behind")


def _scene_rows(job: tuple) -> list[tuple[bool, str, str, float]]:
    """(real, lead group, label kind, 2-s distance ratio or nan) for each state of one
    scene."""
    seed, fam, uri, frames, sdvs, cfg = job
    scene = load_scene(uri) if uri else generate(seed, FAMILIES[fam])
    rows = []
    for f, sdv in zip(frames, sdvs, strict=True):
        f = int(f)
        lead = lead_on_log(scene, f, sdv)
        group = "ahead" if lead >= AHEAD_M else "behind" if lead <= -AHEAD_M else "level"
        ratio = np.nan
        label = dagger_label(scene, f, sdv, cfg)
        target = None
        if label.kind == "rejoin":
            target = rejoining_target(scene, f, sdv, label.steps)
        elif label.kind == "ahead":
            target = label.target
        if target is not None and sdv[3] >= 1.0 and len(target) >= 20:
            ratio = float(np.linalg.norm(target[19, :2] - sdv[:2])) / (2.0 * sdv[3])
        rows.append((bool(uri), group, label.kind, ratio))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", required=True, help="a dagger_states.npz")
    ap.add_argument(
        "--config",
        default="v24=retime,safe,hold,clearance=0.3,brake,brake_moving",
        help="NAME=flag,flag: the label flags (label_counts.py's form; default v24's)",
    )
    ap.add_argument("--scenes", type=int, default=0, help="synthetic scenes sampled (0: all)")
    ap.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args()
    try:
        _, cfg = parse_config(args.config)
        states = read_states(args.states)
    except SpnVizError as e:
        sys.exit(f"error: {e}")
    at: dict[tuple, list[int]] = {}
    for i, key in enumerate(zip(states["seed"], states["family"], states["uri"], strict=True)):
        at.setdefault((int(key[0]), int(key[1]), str(key[2])), []).append(i)
    real = [k for k in at if k[2]]
    synth = [k for k in at if not k[2]]
    if 0 < args.scenes < len(synth):
        pick = np.random.default_rng(0).choice(len(synth), args.scenes, replace=False)
        synth = [synth[j] for j in sorted(pick)]
    jobs = [(*k, states["frame"][at[k]], states["sdv"][at[k]], cfg) for k in real + synth]
    rows = []
    with ProcessPoolExecutor(args.jobs) as pool:
        for part in pool.map(_scene_rows, jobs, chunksize=4):
            rows += part
    print(f"{args.states}: {len(real)} real, {len(synth)} synthetic scenes; labels {args.config}")
    print(
        f"{'':22}{'states':>8}{'share':>8}{'rejoin':>8}{'2-s ratio':>11}{'ahead':>8}"
        f"{'2-s ratio':>11}{'under 0.7':>11}"
    )
    for is_real, name in ((True, "real"), (False, "synthetic")):
        mine = [r for r in rows if r[0] == is_real]
        for group in GROUPS:
            these = [r for r in mine if r[1] == group]
            cells = []
            under = 0
            for kind in ("rejoin", "ahead"):
                ratios = np.array([r[3] for r in these if r[2] == kind and not np.isnan(r[3])])
                median = f"{np.median(ratios):.2f}" if len(ratios) else "-"
                cells.append(f"{len(ratios):>8}{median:>11}")
                under += int((ratios < 0.7).sum())
            share = 100 * len(these) / max(1, len(mine))
            print(
                f"{name + ', ' + group:22}{len(these):>8}{share:>7.1f}%{''.join(cells)}{under:>11}"
            )


if __name__ == "__main__":
    main()
