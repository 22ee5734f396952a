"""The learned behaviour's figures for one checkpoint (the model card's and the README's),
each printed with its bar: open loop on unseen synthetic seeds, closed loop on 100 unseen
scenes (MinCost, MinCostCC with and without static obstacles, log replay, the fixed
experts), unseen synthetic parking lots, and the real samples in ../shared/data.

    python benchmarks/model_figures.py [--checkpoint PATH] [--json OUT.json] [--jobs 2]

Compare two checkpoints by running it on each (the numbers are deterministic).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from core.checkpoint import PRETRAINED, load_model, read_metadata
from core.evaluation import Job, aggregate, run_jobs
from core.features import FeatureConfig
from core.training import TrainConfig, build_samples, evaluate

OPEN_SEEDS = (300_000, 300_040)
CLOSED_SEEDS = (300_000, 300_100)
FIXED_SCENES = 20  # the first of the closed-loop scenes, per fixed expert
LOT_SEEDS = (990_000, 990_020)  # unseen parking lots (`synth:SEED?family=parking_lot`)
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def open_loop(checkpoint: str) -> dict:
    model, meta = load_model(checkpoint)
    feats = FeatureConfig(**meta.get("features", {}))
    cfg = TrainConfig(features=feats)
    samples = build_samples(range(*OPEN_SEEDS), cfg, None)
    m = evaluate(model, samples)
    # the same seeds as training sees them: perturbed (the default recipe's perturbations)
    from core.training import PerturbConfig

    pert = evaluate(
        model,
        build_samples(
            range(*OPEN_SEEDS),
            TrainConfig(features=feats, perturb=PerturbConfig()),
            np.random.default_rng(0),
        ),
    )
    m["perturbed_winner_share"] = pert["winner_share"]
    m["top_vs_cv"] = m["sdv_top_ade_3s"] / m["sdv_cv_ade_3s"]
    m["sdv_min_vs_cv"] = m["sdv_min_ade_3s"] / m["sdv_cv_ade_3s"]
    m["agent_min_vs_cv"] = m["agent_min_ade_3s"] / m["agent_cv_ade_3s"]
    return m


def lateral_spread(checkpoint: str, scenes: int = 10) -> float:
    """Mean lateral spread (max - min, m) of the plans at 3 s, in the SDV's frame, over the
    parked-truck scenes' frames where the truck is 5-40 m ahead: the room the experts give
    the SDV to nudge past it."""
    from core.planner import Planner
    from core.synth import generate

    planner = Planner.from_checkpoint(checkpoint, "mincost")
    spreads = []
    seeds = [s for s in range(OPEN_SEEDS[0], OPEN_SEEDS[0] + 8 * scenes) if s % 8 == 4]
    for seed in seeds:
        sc = generate(seed)  # family parked_truck (seed % 8 == 4)
        parked = np.flatnonzero(sc.agents.speed.max(1) < 0.1)
        frames = []
        for f in range(10, sc.num_frames - 30, 5):
            c, s_ = np.cos(sc.sdv.yaw[0, f]), np.sin(sc.sdv.yaw[0, f])
            d = sc.agents.xy[parked, f] - sc.sdv.xy[0, f]
            ahead = d[:, 0] * c + d[:, 1] * s_
            side = -d[:, 0] * s_ + d[:, 1] * c
            if ((ahead > 5) & (ahead < 40) & (np.abs(side) < 4)).any():
                frames.append(f)
        for p in planner.plan_frames(sc, frames):
            f = p.frame
            c, s_ = np.cos(sc.sdv.yaw[0, f]), np.sin(sc.sdv.yaw[0, f])
            d = p.plans_xy[:, 29] - sc.sdv.xy[0, f]
            lat = -d[:, 0] * s_ + d[:, 1] * c
            spreads.append(float(lat.max() - lat.min()))
    return float(np.mean(spreads)) if spreads else float("nan")


def closed_loop(
    checkpoint: str, jobs: int, seeds: tuple[int, int] = CLOSED_SEEDS, fixed: bool = True
):
    """The report, per policy the runs below half the log's progress, and the seconds taken."""
    uris = [f"synth:{s}" for s in range(*seeds)]
    # MinCostCC as shipped (static obstacles, a 0.1 m margin), without the margin, and the
    # paper's exact agents-only check
    policies = ["mincost", "mincostcc", "mincostcc:0.05:0", "mincostcc-agents:0.05:0", "log"]
    job_list = [Job(u, p, "closed_loop") for p in policies for u in uris]
    if fixed:
        job_list += [
            Job(u, f"fixed:{k}", "closed_loop") for k in range(10) for u in uris[:FIXED_SCENES]
        ]
    t0 = time.perf_counter()
    res, failed = run_jobs(job_list, checkpoint, processes=jobs)
    assert not failed, failed
    report = aggregate(res)
    below = {
        name: int(sum(m.values["progress"] < 0.5 for j, m in res if j.policy == name))
        for name in report.policies
    }
    return report, below, time.perf_counter() - t0


def parking_lots(checkpoint: str, jobs: int, seeds: tuple[int, int] = LOT_SEEDS) -> dict:
    """MinCostCC closed loop on unseen synthetic parking lots (a family outside the seed
    cycle): each scene's progress against the log's and its estimated contacts."""
    uris = [f"synth:{s}?family=parking_lot" for s in range(*seeds)]
    res, failed = run_jobs([Job(u, "mincostcc", "closed_loop") for u in uris], checkpoint, jobs)
    assert not failed, failed
    return {
        m.scene: {
            "progress": m.values["progress"],
            "contacts": sum(e.kind == "estimated_contacts" for e in m.events),
        }
        for _, m in sorted(res, key=lambda r: r[0].uri)
    }


def real_uris() -> list[str]:
    """The real samples in ../shared/data, by source: AV2, L5Kit, ScenarioNet."""
    uris = [f"av2:{p}" for p in sorted((SHARED / "av2/forecasting").glob("*"))]
    uris += [f"av2:{p}" for p in sorted((SHARED / "av2/sensor").glob("*"))]
    uris += [f"l5kit:{p}" for p in sorted((SHARED / "l5kit").glob("*.zarr"))]
    return uris + [f"scenarionet:{p}" for p in sorted((SHARED / "scenarionet").glob("*/*.pkl"))]


def real(checkpoint: str) -> dict:
    from core.evaluation import log_run
    from core.metrics import evaluate_run
    from core.planner import Planner
    from core.sim import simulate
    from core.sources import load_scene

    uris = real_uris()
    planner = Planner.from_checkpoint(checkpoint, "mincostcc")
    # the real scenes the checkpoint was trained on (`spn-viz train --real-scene`)
    meta = read_metadata(checkpoint)
    names = {u.split(":", 1)[1] for u in meta.get("train", {}).get("real_scenes", [])}
    trained = {u for u in uris if any(Path(u.split(":", 1)[1]).samefile(n) for n in names)}
    out = {}
    for uri in uris:
        s = load_scene(uri)
        run = simulate(s, planner, "closed_loop")
        m, log = evaluate_run(run), evaluate_run(log_run(s))
        out[uri.split("/")[-1][:40]] = {
            "source": uri.split(":")[0],
            "trained_on": uri in trained,
            "progress": m.values["progress"],
            "max_plan_speed": float(max(p.plans_speed.max() for p in run.predictions)),
            "contacts": sum(e.kind == "estimated_contacts" for e in m.events),
            "log_contacts": sum(e.kind == "estimated_contacts" for e in log.events),
        }
    return out


def _bar(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=str(PRETRAINED))
    ap.add_argument("--json", default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--skip-closed", action="store_true")
    ap.add_argument("--skip-open", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-lots", action="store_true", help="no parking lots")
    ap.add_argument("--no-fixed", action="store_true", help="no fixed-expert runs")
    ap.add_argument(
        "--closed-seeds", default=f"{CLOSED_SEEDS[0]}..{CLOSED_SEEDS[1]}", help="A..B, B excluded"
    )
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    out = {"checkpoint": args.checkpoint}
    if not args.skip_open:
        ol = out["open_loop"] = open_loop(args.checkpoint)
        print(f"open loop on synth:{OPEN_SEEDS[0]}..{OPEN_SEEDS[1]} ({ol['samples']} samples):")
        print(
            f"  top-probability plan ADE@3s {ol['top_vs_cv']:.2f} x const. vel. (bar <= 0.6): {_bar(ol['top_vs_cv'] <= 0.6)}"
        )
        print(
            f"  mean p_max {ol['plan_p_max']:.3f} (bar >= 0.25): {_bar(ol['plan_p_max'] >= 0.25)}; entropy {ol['plan_entropy']:.3f} (uniform {np.log(len(ol['winner_share'])):.3f})"
        )
        print(
            f"  SDV minADE@3s {ol['sdv_min_vs_cv']:.2f} x (bar <= 0.3): {_bar(ol['sdv_min_vs_cv'] <= 0.3)}"
        )
        print(
            f"  agent minADE@3s {ol['agent_min_vs_cv']:.2f} x (bar <= 0.5): {_bar(ol['agent_min_vs_cv'] <= 0.5)}"
        )
        w = ol["winner_share"]
        print(f"  WTA winner share per expert {w} (bar: each >= 0.02): {_bar(min(w) >= 0.02)}")
        wp = ol["perturbed_winner_share"]
        print(f"  ... on the same seeds perturbed as in training {wp}: {_bar(min(wp) >= 0.02)}")
        print(f"  mean p per expert {ol['mean_plan_prob']}")
        ol["parked_truck_lateral_spread_3s_m"] = lateral_spread(args.checkpoint)
        print(
            f"  lateral spread of the plans at 3 s behind a parked truck: {ol['parked_truck_lateral_spread_3s_m']:.2f} m"
        )
    if not args.skip_closed:
        lo, hi = (int(x) for x in args.closed_seeds.split(".."))
        cl, below, secs = closed_loop(args.checkpoint, args.jobs, (lo, hi), not args.no_fixed)
        out["closed_loop"] = {**cl.to_json(), "below_half_log_progress": below, "time_s": secs}
        p = cl.policies
        cc, mc, lg = p["mincostcc"], p["mincost"], p["log"]

        def r(e, k):
            return e.rate(k).per_1k_miles

        print(f"closed loop on synth:{lo}..{hi} ({secs:.0f} s):")
        for name, e in p.items():
            if name.startswith("fixed:"):
                continue
            print(
                f"  {name:<18} progress {e.progress:.3f}  contacts {r(e, 'estimated_contacts'):6.0f}"
                f"  close calls {r(e, 'close_calls'):6.0f}  discomfort {r(e, 'discomfort_brakes'):5.0f}"
                f"  passive {r(e, 'passiveness'):6.0f}  aggressive {r(e, 'aggressiveness'):6.0f}"
                f"  below half progress {below[name]}"
            )
        # the bars of #27 (learned behaviour v3)
        print(f"  MinCostCC progress {cc.progress:.3f} (bar >= 0.95): {_bar(cc.progress >= 0.95)}")
        print(
            f"  passiveness {r(cc, 'passiveness'):.0f} (bar <= 1200): {_bar(r(cc, 'passiveness') <= 1200)}"
        )
        ok = r(cc, "estimated_contacts") <= min(250, 0.3 * r(mc, "estimated_contacts"))
        print(
            f"  contacts {r(cc, 'estimated_contacts'):.0f} vs MinCost {r(mc, 'estimated_contacts'):.0f} (bar <= 250 and <= 0.3x): {_bar(ok)}"
        )
        ok = r(cc, "discomfort_brakes") <= 1.5 * max(r(lg, "discomfort_brakes"), 1e-9)
        print(
            f"  discomfort {r(cc, 'discomfort_brakes'):.0f} vs log {r(lg, 'discomfort_brakes'):.0f} (bar <= 1.5x): {_bar(ok)}"
        )
        print("  fixed experts: expert, aggressiveness, passiveness, progress")
        for k in range(10 if not args.no_fixed else 0):
            e = p[f"fixed:{k}"]
            print(
                f"    {k}  {r(e, 'aggressiveness'):6.0f}  {r(e, 'passiveness'):6.0f}  {e.progress:.2f}"
            )
    if not args.skip_lots:
        lots = out["parking_lots"] = parking_lots(args.checkpoint, args.jobs)
        prog = np.array([e["progress"] for e in lots.values()])
        hits = sum(e["contacts"] for e in lots.values())
        print(
            f"parking lots synth:{LOT_SEEDS[0]}..{LOT_SEEDS[1]} (MinCostCC closed loop): progress"
            f" median {np.median(prog):.2f}, {int((prog < 0.8).sum())} below 0.8,"
            f" {int((prog > 1.5).sum())} above 1.5; {hits} estimated contacts in"
            f" {sum(e['contacts'] > 0 for e in lots.values())} of {len(lots)}"
        )
    if SHARED.is_dir() and not args.skip_real:
        rl = out["real"] = real(args.checkpoint)
        print("real samples (MinCostCC closed loop, log-replay agents; * trained on):")
        for name, e in rl.items():
            print(
                f"  {e['source']:<12} {name:<40}{'*' if e['trained_on'] else ' '} progress {e['progress']:.2f}  max plan speed"
                f" {e['max_plan_speed']:5.1f} m/s  contacts {e['contacts']}  log contacts {e['log_contacts']}"
            )
        fast = max(e["max_plan_speed"] for e in rl.values())
        print(f"  plan speeds <= 40 m/s: {_bar(fast <= 40.0 + 1e-6)}")
        for group, rows in (
            ("every sample", list(rl.values())),
            ("held out", [e for e in rl.values() if not e["trained_on"]]),
        ):
            if not rows:
                continue
            low = min(e["progress"] for e in rows)
            hits = sum(e["contacts"] for e in rows)
            ok = low >= 0.8 and hits == 0
            print(
                f"  {group}: progress >= 0.8 and 0 contacts: {_bar(ok)} (lowest {low:.2f}, {hits} contacts)"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
