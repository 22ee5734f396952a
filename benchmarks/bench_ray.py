"""`spn-viz eval` on Ray against local processes: 100 scenes x 2 policies, `--jobs 2` and
`--executor ray` (a local Ray started by the command, 2 CPUs), both timed in this one run
from the command's start to its exit (Ray's start-up and shutdown included); target: Ray
within 1.2 x the processes' time, and the same JSON. Then `spn-viz record --scenes` of a
fifth as many scenes both ways (each recording sent back from the worker): the time and
whether the indexes agree (all but the files' sizes, which vary by a few bytes a run).

    python benchmarks/bench_ray.py [--scenes 100]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def run(args: list[str]) -> float:
    exe = os.path.join(os.path.dirname(sys.executable), "spn-viz")
    t0 = time.perf_counter()
    subprocess.run([exe, *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=100)
    n = ap.parse_args().scenes
    common = ["eval", "--scenes", f"synth:200000..{200000 + n}", "--policies", "mincost,mincostcc"]
    with tempfile.TemporaryDirectory() as d:
        pj, rj = os.path.join(d, "p.json"), os.path.join(d, "r.json")
        tp = run([*common, "--jobs", "2", "--json", pj])
        tr = run([*common, "--executor", "ray", "--json", rj])
        same = json.load(open(pj)) == json.load(open(rj))
    ratio = tr / tp
    print(f"eval, {n} scenes x 2 policies: --jobs 2 {tp:.1f} s, --executor ray {tr:.1f} s")
    print(
        f"ratio {ratio:.2f} (target <= 1.2): {'PASS' if ratio <= 1.2 else 'FAIL'}; same JSON: {same}"
    )
    k = max(2, n // 5)
    rec = ["record", "--scenes", f"synth:200000..{200000 + k}", "--policy", "mincostcc"]
    with tempfile.TemporaryDirectory() as d:
        tp = run([*rec, "--jobs", "2", "--out-dir", os.path.join(d, "p")])
        tr = run([*rec, "--executor", "ray", "--out-dir", os.path.join(d, "r")])

        def index(sub):
            entries = json.load(open(os.path.join(d, sub, "index.json")))["recordings"]
            return [{a: b for a, b in e.items() if a != "bytes"} for e in entries]

        same = index("p") == index("r")
    print(f"record --scenes, {k} scenes: --jobs 2 {tp:.1f} s, --executor ray {tr:.1f} s "
          f"(ratio {tr / tp:.2f}); same index: {same}")  # fmt: skip


if __name__ == "__main__":
    main()
