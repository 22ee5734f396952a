"""How an evaluation's estimated contacts came about (#27), one line each and by cause.

Reads an eval JSON (`spn-viz eval --json`), drives again each scene where a MinCostCC-like
policy had a contact (the same planner, policy and mode: the evaluation is deterministic,
so the same contact), and prints `core.anatomy.contact_anatomy` for it: from which frame
the plan taken was foreseen to collide and from which frame every plan was, whether a
clear plan was taken before, the slowest plan's speed within 2 s then, and whether a brake
at 4 or 6 m/s^2 from the warning, along the path the SDV took, would have kept it clear.
Then the count of each cause per policy:

    unforeseen  nothing warned of it (the plan taken was predicted clear under 0.5 s before)
    chose       foreseen, a collision-free plan was there after the warning, not taken
    unbraked    every plan collided from the warning, and a 6 m/s^2 brake from it keeps clear
    cornered    every plan collided from the warning, and no such brake keeps clear

With `--labels`, also what the DAgger labels of the checkpoint's own training
(`core.training.dagger_label` under its recorded `--dagger-*` flags) give the state the
SDV was in at the warning, and what they give it with `--dagger-brake` added: whether the
rounds teach anything at the states where the contacts begin.

    python benchmarks/contact_anatomy.py EVAL.json [--policy KEY ...] [--labels]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import replace

import numpy as np

from core import limits
from core.anatomy import BRAKES_MS2, contact_anatomy
from core.checkpoint import PRETRAINED, read_metadata
from core.errors import SpnVizError
from core.fileio import read_input_json
from core.plugins import load_planner
from core.results import Report
from core.sim import simulate
from core.sources import load_scene
from core.training import TrainConfig, dagger_label


def contact_scenes(report: dict, keys: list[str] | None) -> list[tuple[str, str, str]]:
    """(policy key, checkpoint, scene URI) of each scene with an estimated contact."""
    out = []
    checkpoints = report.get("checkpoints") or {}
    for key, pol in report["policies"].items():
        name, _, policy = key.rpartition("/")
        if (keys and key not in keys) or not policy.startswith("mincostcc"):
            continue
        ckpt = checkpoints.get(name, report.get("checkpoint")) if name else report.get("checkpoint")
        for sc in pol["scenes"]:
            if any(e["metric"] == "estimated_contacts" for e in sc["events"]):
                out.append((key, ckpt, sc["uri"]))
    return out


LABEL_FLAGS = (
    "dagger_safe",
    "dagger_retime",
    "dagger_clearance",
    "dagger_hold",
    "dagger_leave",
    "dagger_ahead",
    "dagger_ahead_keep",
    "dagger_brake",
    "dagger_brake_moving",
)


def label_config(checkpoint: str | None) -> TrainConfig:
    """The DAgger labels' flags of the training that made `checkpoint` (its metadata)."""
    path = PRETRAINED if checkpoint in (None, "pretrained") else checkpoint
    train = read_metadata(path).get("train", {})
    return TrainConfig(**{k: train[k] for k in LABEL_FLAGS if k in train})


ALT_FLAGS = "--dagger-brake, every brake label (no --dagger-brake-moving)"
ALT = "every brake label"


def trained_flags(cfg: TrainConfig) -> str:
    """The label flags `cfg` has on, as the command line spells them."""
    on = [
        f"--{k.replace('_', '-')}" + (f" {getattr(cfg, k):g}" if k == "dagger_clearance" else "")
        for k in LABEL_FLAGS
        if getattr(cfg, k)
    ]
    return " ".join(on) or "no label flags"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_json")
    ap.add_argument(
        "--policy",
        action="append",
        help="a policy key of the report (default: every mincostcc one)",
    )
    ap.add_argument("--labels", action="store_true", help="also the DAgger labels at the warning")
    args = ap.parse_args()
    report = read_input_json(args.eval_json, limits.MAX_JSON_BYTES, "an eval JSON")
    Report.from_json(report, args.eval_json)  # checked at the edge: one line naming the field
    mode = report.get("mode", "closed_loop")
    planners: dict = {}
    causes: dict[str, Counter] = {}
    labels: dict[str, Counter] = {}
    flags: dict[str, str] = {}  # the label flags each policy key's checkpoint trained with
    brakes = "/".join(f"{d:g}" for d in BRAKES_MS2)
    print(
        f"{'policy':22} {'scene':16} {'frame':>5} {'kind':10} {'where':6} {'v m/s':>5} "
        f"{'behind m':>8} {'foreseen s':>10} {'no way out':>10} {'clear taken':>11} "
        f"{'slowest':>7} {'p':>5} {'avoided ' + brakes:>13}  cause"
    )
    for key, ckpt, uri in contact_scenes(report, args.policy):
        policy = key.rpartition("/")[2]
        if (ckpt, policy) not in planners:
            planners[ckpt, policy] = load_planner(ckpt, policy)
        run = simulate(load_scene(uri), planners[ckpt, policy], mode)
        a = contact_anatomy(run)
        if a is None:  # not the evaluation's run: say so rather than skip it
            print(f"{key:22} {uri.split('?')[0]:16} no contact when driven again")
            continue
        causes.setdefault(key, Counter())[a.cause] += 1
        nwo = "-" if a.no_way_out is None else f"{(a.frame - a.no_way_out) * run.scene.dt:.1f} s"
        seen = "-" if a.foreseen is None else f"{a.lead_s:.1f}"
        taken = "-" if a.clear_taken is None else "yes" if a.clear_taken else "no"
        avoided = "/".join("yes" if x else "no" for x in a.avoided)
        print(
            f"{key:22} {uri.split('?')[0]:16} {a.frame:>5} {a.kind:10} {a.where:6} "
            f"{a.speed:>5.1f} {a.behind_log:>8.1f} {seen:>10} {nwo:>10} {taken:>11} "
            f"{a.slowest:>7.1f} {a.slowest_p:>5.2f} {avoided:>13}  {a.cause}"
        )
        if args.labels and a.foreseen is not None:
            cfg = label_config(ckpt)
            i = int(np.flatnonzero(run.frames == a.foreseen)[0])
            plain = dagger_label(run.scene, a.foreseen, run.sdv[i], cfg).kind
            every = replace(cfg, dagger_brake=True, dagger_brake_moving=False)
            brake = dagger_label(run.scene, a.foreseen, run.sdv[i], every)
            labels.setdefault(key, Counter())[plain, brake.kind] += 1
            flags.setdefault(key, trained_flags(cfg))
            print(
                f"{'':22} the label at the warning, as trained: {plain}; with {ALT}: {brake.kind}"
            )
    print()
    for key, c in causes.items():
        print(
            f"{key}: "
            + ", ".join(f"{k} {c[k]}" for k in ("unforeseen", "chose", "unbraked", "cornered"))
        )
        if key in labels:
            print(f"    as trained: {flags[key]}")
            print(
                f"    the labels at the warnings, as trained -> with {ALT_FLAGS}: "
                + ", ".join(f"{a} -> {b} {n}" for (a, b), n in sorted(labels[key].items()))
            )


if __name__ == "__main__":
    try:
        main()
    except SpnVizError as e:  # a bad file or checkpoint: one line, no traceback
        sys.exit(f"error: {e}")
