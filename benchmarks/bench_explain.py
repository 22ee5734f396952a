"""The why at the level of the scene (#25's targets), on the shipped checkpoint, 2 threads:

- removal attribution of every input agent and map element at a frame <= 150 ms;
- an edit's re-prediction (the edit made, the frame predicted and decided) <= 30 ms;
- re-simulating 5 s from a frame <= 2 s;
and, on the same frames, how far the decoder's attention agrees with removal (Spearman's
rank correlation of the chosen plan's attention and removal influence per element), and
what the decision margin search costs.

    python benchmarks/bench_explain.py [--scenes 8] [--frames 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from core import explain
from core.edits import AddStoppedVehicle, RemoveAgent, SetSdvSpeed, apply_edits
from core.planner import Planner
from core.sim import resimulate, run_input, simulate
from core.synth import FAMILIES, generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8, help="unseen synthetic scenes, one a family")
    ap.add_argument("--frames", type=int, default=5, help="frames a scene, evenly spread")
    args = ap.parse_args()
    torch.set_num_threads(2)
    planner = Planner.from_pretrained()
    print(f"backend: {planner.backend}; {args.scenes} scenes x {args.frames} frames")
    att_ms, edit_ms, resim_s, margin_s, rhos, sizes, flips = [], [], [], [], [], [], 0
    for k in range(args.scenes):
        fam = list(FAMILIES)[k % len(FAMILIES)]
        scene = generate(930_000 + k, fam)
        run = simulate(scene, planner)
        for i in np.linspace(5, len(run.frames) - 60, args.frames).astype(int):
            inp = run_input(run, int(i), planner.sdv_history)
            explain.attribute(planner, inp)  # warm
            t = time.perf_counter()
            att = explain.attribute(planner, inp)
            att_ms.append((time.perf_counter() - t) * 1e3)
            sizes.append(len(att.elements))
            flips += int(att.flips.any())
            rho = explain.attention_agreement(planner, inp, att)
            if np.isfinite(rho):
                rhos.append(rho)
            agents = [e.ref for e in att.elements if e.kind == "agent"]
            sdv = inp.sdv
            ahead = sdv[:2] + 12.0 * np.array([np.cos(sdv[2]), np.sin(sdv[2])])
            edits = [AddStoppedVehicle(*ahead, sdv[2]), SetSdvSpeed(max(0.0, sdv[3] - 2.0))]
            if agents:
                edits.append(RemoveAgent(agents[0]))
            for e in edits:
                t = time.perf_counter()
                ed = apply_edits(inp, [e])
                planner.decide(ed.observed, ed.predict(planner))
                edit_ms.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            resimulate(planner, inp, 5.0)
            resim_s.append(time.perf_counter() - t)
            if agents:
                t = time.perf_counter()
                explain.decision_margin(planner, inp, agents[0], run.predictions[int(i)].selected)
                margin_s.append(time.perf_counter() - t)

    def line(name, xs, unit, target):
        med, worst = statistics.median(xs), max(xs)
        ok = "PASS" if worst <= target else ("PASS (median)" if med <= target else "FAIL")
        return (
            f"{name}: median {med:.1f} {unit}, p90 {np.percentile(xs, 90):.1f}, max "
            f"{worst:.1f} {unit} over {len(xs)}; target <= {target:g} {unit}: {ok}"
        )

    print(
        line("removal attribution, every input element", att_ms, "ms", 150)
        + f" ({statistics.median(sizes):.0f} elements a frame, {max(sizes)} at most)"
    )
    print(line("an edit's re-prediction", edit_ms, "ms", 30))
    print(line("re-simulating 5 s", resim_s, "s", 2))
    print(
        f"decision margin of one agent (3 kinds, both ways): median {statistics.median(margin_s):.2f} s"
    )
    print(
        f"attention vs removal (Spearman, chosen plan): mean {np.mean(rhos):+.2f}, median "
        f"{np.median(rhos):+.2f}, {np.mean(np.array(rhos) > 0.5):.0%} of {len(rhos)} frames "
        f"above 0.5; {flips} of {len(att_ms)} frames have an element whose removal changes the choice"
    )


if __name__ == "__main__":
    main()
