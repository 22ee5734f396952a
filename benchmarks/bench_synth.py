"""Synthetic scene generation: 1,000 scenes on all cores (target: <= 60 s on 2 cores).

python benchmarks/bench_synth.py [--scenes 1000] [--jobs 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

from core.synth import generate


def _one(seed: int) -> int:
    return generate(seed).agents.num_objects


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(args.jobs) as pool:
        agents = pool.map(_one, range(args.scenes), chunksize=8)
    dt = time.perf_counter() - t0
    print(
        f"synth: {args.scenes} scenes ({sum(agents)} agents) in {dt:.1f} s with {args.jobs} processes "
        f"= {dt / args.scenes * 1e3:.1f} ms/scene; target <= 60 s: {'PASS' if dt <= 60 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
