"""How a round's DAgger states are labelled, per scene family, under label flags (#27).

Each state of a states file (`spn-viz train --dagger` writes `dagger_states.npz` in its run
folder) is labelled by `core.training.dagger_label` under each `--config`, a name and the
`TrainConfig` flags it sets (`dagger_` left off; `clearance=0.3` for a number); the table
counts each label kind per family of the synthetic scenes the states are in (a real
scene's states, `--dagger-real`, under "real", each scene read from its file), with the
share of brake labels among the family's states.

    python benchmarks/label_counts.py --states runs/v23s3/dagger_states.npz \\
        --config v19=retime,safe,hold,clearance=0.3 \\
        --config v22=retime,safe,hold,clearance=0.3,brake \\
        --config v23=retime,safe,hold,clearance=0.3,brake,brake_moving
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from core.errors import SpnVizError
from core.sources import load_scene
from core.synth import ALL_FAMILIES, generate
from core.training import DAGGER_LABELS, TrainConfig, dagger_label, read_states

FAMILIES = list(ALL_FAMILIES)


def parse_config(text: str) -> tuple[str, TrainConfig]:
    """`NAME=flag,flag,key=value` as (NAME, the TrainConfig with those `dagger_*` fields)."""
    name, _, flags = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    kw: dict = {}
    for flag in filter(None, flags.split(",")):
        key, _, value = flag.partition("=")
        field = "dagger_" + key
        if field not in fields or field in ("dagger_also", "dagger"):
            raise SpnVizError(f"--config {text}: {key!r} is not a DAgger label flag")
        kw[field] = float(value) if value else True
    if not name:
        raise SpnVizError(f"--config {text}: give it a name, NAME=flags")
    return name, TrainConfig(**kw)


def _label_scene(job: tuple) -> list[tuple[str, int, str]]:
    """(config name, family code (-1 real), label kind) for each state of one scene and
    config."""
    seed, fam, uri, frames, sdvs, configs = job
    scene = load_scene(uri) if uri else generate(seed, FAMILIES[fam])
    return [
        (name, fam, dagger_label(scene, int(f), s, cfg).kind)
        for name, cfg in configs
        for f, s in zip(frames, sdvs, strict=True)
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", required=True, help="a dagger_states.npz")
    ap.add_argument("--config", action="append", required=True, help="NAME=flag,flag")
    ap.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args()
    try:
        configs = [parse_config(c) for c in args.config]
        states = read_states(args.states)
    except SpnVizError as e:
        sys.exit(f"error: {e}")
    keys = [
        (int(s), int(f), str(u)) for s, f, u in zip(*(states[k] for k in ("seed", "family", "uri")))
    ]
    jobs = []
    for key in sorted(set(keys)):
        at = np.flatnonzero([k == key for k in keys])
        jobs.append((*key, states["frame"][at], states["sdv"][at], configs))
    counts: Counter = Counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        for rows in pool.map(_label_scene, jobs, chunksize=4):
            counts.update(rows)
    fams = sorted({f for _, f, _ in counts})
    print(f"{len(states['seed'])} states in {len(jobs)} scenes ({args.states})")
    for name, _ in configs:
        print(f"\n{name}")
        print(f"{'family':26}" + "".join(f"{k:>9}" for k in DAGGER_LABELS) + "   brake %")
        for fam in [*fams, None]:
            mine: Counter = Counter()
            for (c, f, k), n in counts.items():
                if c == name and fam in (None, f):
                    mine[k] += n
            label = "all" if fam is None else "real" if fam < 0 else FAMILIES[fam]
            row = [mine[k] for k in DAGGER_LABELS]
            share = 100 * mine["brake"] / max(1, sum(row))
            print(f"{label:26}" + "".join(f"{n:>9}" for n in row) + f"{share:>10.1f}")


if __name__ == "__main__":
    main()
