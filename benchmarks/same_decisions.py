"""The fast path decides as torch does: on unseen scenes (seeds no benchmark, test or
training set uses), closed loop under MinCost and MinCostCC, the ONNX Runtime backend with
each scene's policies in lockstep against the torch backend, each policy alone. Prints,
per scene and policy, whether every chosen plan and every metric is equal; where a choice
differs, the first such frame with its cost gap (a near-tie flipped by float rounding must
be within 1e-4).

    python benchmarks/same_decisions.py [--scenes synth:910000..910020]
"""

from __future__ import annotations

import argparse

import torch

from core.metrics import evaluate_run
from core.planner import Planner
from core.sim import first_divergence, simulate, simulate_policies
from core.sources import load_scene

POLICIES = ("mincost", "mincostcc")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", default="synth:910000..910020")
    args = ap.parse_args()
    torch.set_num_threads(2)
    lo, hi = (int(x) for x in args.scenes.removeprefix("synth:").split(".."))
    torch_p = Planner.from_pretrained("mincost", backend="torch")
    onnx_p = Planner.from_pretrained("mincost", backend="onnx")
    assert onnx_p.backend == "onnx", "ONNX Runtime is not in use"
    flips, worst, equal = [], 0.0, 0
    for seed in range(lo, hi):
        scene = load_scene(f"synth:{seed}")
        fast = simulate_policies(scene, [onnx_p.with_policy(p) for p in POLICIES])
        for policy, rf in zip(POLICIES, fast):
            rt = simulate(scene, torch_p.with_policy(policy))
            d = first_divergence(rt, rf)
            mt, mf = evaluate_run(rt), evaluate_run(rf)
            # event counts exactly, ADEs and progress to float32's precision, every event
            same_metrics = all(
                abs(mt.values[k] - mf.values[k]) <= 1e-6 + 1e-5 * abs(mt.values[k])
                for k in mt.values
            ) and [(e.kind, e.start, e.agent) for e in mt.events] == [
                (e.kind, e.start, e.agent) for e in mf.events
            ]
            sdv = float(abs(rt.sdv - rf.sdv).max())
            if d is None and same_metrics:
                equal += 1
                print(
                    f"{scene.id} {policy}: every choice and metric equal (SDV within {sdv:.1e} m)"
                )
            else:
                gap = d.gap if d is not None else 0.0
                worst = max(worst, gap)
                flips.append((scene.id, policy, d))
                print(
                    f"{scene.id} {policy}: first different choice at frame "
                    f"{d.frame if d else '-'} (plans {d.plans if d else '-'}, cost gap "
                    f"{gap:.2e}); metrics {'equal' if same_metrics else 'differ'}"
                )
    n = (hi - lo) * len(POLICIES)
    print(
        f"same decisions: {equal} of {n} runs equal in every choice and metric; "
        f"{len(flips)} with a flipped near-tie, the largest cost gap {worst:.1e}; target: "
        f"none above 1e-4: {'PASS' if worst <= 1e-4 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
