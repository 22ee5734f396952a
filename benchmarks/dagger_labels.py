"""What the DAgger labels teach at the parked trucks, per `--dagger-clearance` (#27).

For each DAgger state (a states file `spn-viz train --dagger` wrote) in a parked-truck scene
that is 0-30 m behind a parked vehicle on the SDV's way, the label `core.training.dagger_label`
gives it under each clearance, and that label's least clearance beside the vehicle (centre
offset less both half widths, as `parked_clearance.py` measures). Printed by distance band:
how many states each label kind holds, and the median clearance of the labels that reach
beside the vehicle, against the log's there and the state's own plan-free offset (the SDV
state's clearance if it drove on straight).

    python benchmarks/dagger_labels.py --states runs/v18s3/dagger_states.npz
        [--clearance 0,0.3,0.45] [--max-scenes N]
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
from parked_clearance import parked_vehicles  # (beside this file: python puts its folder first)

from core.features import to_frame
from core.synth import ALL_FAMILIES, generate
from core.training import (
    DAGGER_LABELS,
    TrainConfig,
    dagger_label,
    read_states,
    rejoining_target,
)

BANDS = ((0, 8), (8, 15), (15, 30))  # m between the SDV's front and the vehicle's rear


def label_xy(scene, frame, sdv, lb) -> np.ndarray | None:
    """(K, 2) world x, y of the drive label `lb` gives the state, None where it is dropped."""
    if lb.kind == "rejoin":
        return rejoining_target(scene, frame, sdv, lb.steps)[:, :2]
    return None if lb.target is None else lb.target[:, :2]


def beside(xy, pose, length, width, sdv_len, sdv_w) -> float:
    """Least clearance of `xy` (K, 2) beside the vehicle at `pose`, NaN: never beside it."""
    p = to_frame(xy, pose)
    on = np.abs(p[:, 0]) < length / 2 + sdv_len / 2
    return float(np.abs(p[on, 1]).min() - (width / 2 + sdv_w / 2)) if on.any() else np.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", required=True, help="a dagger_states.npz")
    ap.add_argument("--clearance", default="0,0.3,0.45", help="comma separated, m")
    ap.add_argument("--max-scenes", type=int, default=None, help="the first N truck scenes only")
    args = ap.parse_args()
    clearances = [float(c) for c in args.clearance.split(",")]
    states = read_states(args.states)
    truck = list(ALL_FAMILIES).index("parked_truck")
    keep = np.flatnonzero(states["family"] == truck)
    if args.max_scenes is not None:
        first = np.unique(states["seed"][keep])[: args.max_scenes]
        keep = keep[np.isin(states["seed"][keep], first)]
    cfgs = [
        TrainConfig(dagger_retime=True, dagger_safe=True, dagger_clearance=c) for c in clearances
    ]
    kinds = {(c, b): Counter() for c in clearances for b in BANDS}
    clear = {(c, b): [] for c in clearances for b in BANDS}
    logc = {b: [] for b in BANDS}
    scenes = {}
    for i in keep:
        seed, frame, sdv = int(states["seed"][i]), int(states["frame"][i]), states["sdv"][i]
        if seed not in scenes:
            scenes[seed] = generate(seed, "parked_truck")
        scene = scenes[seed]
        sdv_len, sdv_w = scene.sdv.size[0, 0], scene.sdv.size[0, 1]
        for _, pose, length, width in parked_vehicles(scene):
            log = to_frame(scene.sdv.xy[0], pose)
            if np.abs(log[:, 1]).min() > 6:
                continue  # not on the SDV's way
            toward = np.sign(log[-1, 0] - log[0, 0])
            ahead = -to_frame(sdv[None, :2], pose)[0, 0] * toward - length / 2 - sdv_len / 2
            band = next((b for b in BANDS if b[0] <= ahead < b[1]), None)
            if band is None:
                continue
            fut = scene.sdv.xy[0, frame + 1 : frame + 46]
            lc = beside(fut, pose, length, width, sdv_len, sdv_w)
            if np.isnan(lc):
                continue  # the log is not beside it within 4.5 s
            logc[band].append(lc)
            for c, cfg in zip(clearances, cfgs, strict=True):
                lb = dagger_label(scene, frame, sdv, cfg)
                kinds[(c, band)][lb.kind] += 1
                xy = label_xy(scene, frame, sdv, lb)
                if xy is not None:
                    clear[(c, band)].append(beside(xy, pose, length, width, sdv_len, sdv_w))
    print(f"{args.states}: {len(keep)} parked-truck states of {len(states['seed'])}")
    for b in BANDS:
        n = len(logc[b])
        if not n:
            continue
        print(f"{b[0]}-{b[1]} m behind a parked vehicle: {n} states, the log beside it"
              f" {np.median(logc[b]):+.2f} m (median)")  # fmt: skip
        for c in clearances:
            k = kinds[(c, b)]
            cl = np.array(clear[(c, b)], float)
            cl = cl[np.isfinite(cl)]
            med = f"{np.median(cl):+.2f} m" if len(cl) else "-"
            under = f"{np.mean(cl < 0.1):.0%}" if len(cl) else "-"
            print(
                f"  --dagger-clearance {c:g}: "
                + ", ".join(f"{name} {k[name]}" for name in DAGGER_LABELS)
                + f"; labels beside it {len(cl)}, median {med}, under 0.1 m {under}"
            )


if __name__ == "__main__":
    main()
