"""Where the estimated contacts at parked trucks come from (#27).

Closed loop: for each parked-truck scene, MinCostCC (log-replay agents), the SDV's least
lateral clearance to the parked vehicle while beside it (centre offset less both half
widths, in the vehicle's frame: a yawed SDV's corner can touch at a small positive figure),
the log's own clearance there, the SDV's speed, and whether the run has an estimated
contact with that vehicle. Then how the plans' berth changes as the SDV nears: the chosen
plan's clearance beside the vehicle, and the widest of the plans', at the frames 3, 2, 1 and
0 s before the SDV is beside it, and how often every plan is predicted to collide there
(all passes, and those with a contact).

Open loop: at the log's own states 8-30 m behind each parked vehicle (every 0.5 s), the
clearance the most probable plan and the best of the plans would leave beside it, against
the log's; and how the most probable plan's move away from the vehicle scales with the
log's (a least-squares slope: 1 is a nudge sized to the vehicle, 0 one that ignores it).

    python benchmarks/parked_clearance.py [--checkpoint C] [--scenes synth:600000..600500]
        [--policy mincostcc]    (the closed loop's policy; the open loop is the network's)

Of `--scenes`, only the parked-truck family's are driven.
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


def parked_vehicles(scene):
    """(agent index, pose (3,) x, y, yaw, length, width) of each vehicle parked all along
    (standing, over 6.5 m long)."""
    ag = scene.agents
    for a in np.flatnonzero((ag.speed.max(1) < 0.05) & (ag.size[:, 0] > 6.5) & ag.valid[:, 0]):
        yield a, np.array([*ag.xy[a, 0], ag.yaw[a, 0]]), *ag.size[a]


def _passed(scene, run):
    """(agent index, pose, length, width, the SDV's run and the log in the vehicle's frame
    (F, 2) each, and where each is beside it (F,)) of each parked vehicle on the SDV's way
    (the log comes within 6 m of it sideways) that both the run and the log drive beside."""
    sdv_len = scene.sdv.size[0, 0]
    for a, pose, length, width in parked_vehicles(scene):
        sim = to_frame(run.sdv[:, :2], pose)
        log = to_frame(scene.sdv.xy[0, run.frames], pose)
        beside, log_beside = (np.abs(p[:, 0]) < length / 2 + sdv_len / 2 for p in (sim, log))
        if beside.any() and log_beside.any() and np.abs(log[:, 1]).min() <= 6:
            yield a, pose, length, width, sim, beside, log, log_beside


def passes(scene, run) -> list[tuple[int, float, float, float]]:
    """Per parked vehicle passed (`_passed`): (agent id, SDV clearance m, the log's, SDV
    mean speed there m/s)."""
    ag, sdv_w = scene.agents, scene.sdv.size[0, 1]
    out = []
    for a, _, _, width, sim, beside, log, log_beside in _passed(scene, run):
        gap = width / 2 + sdv_w / 2
        out.append((
            int(ag.ids[a]),
            float(np.abs(sim[beside, 1]).min() - gap),
            float(np.abs(log[log_beside, 1]).min() - gap),
            float(run.sdv[beside, 3].mean()),
        ))  # fmt: skip
    return out


BEFORE_S = (3.0, 2.0, 1.0, 0.0)


def _beside_clearance(plans_xy: np.ndarray, pose, length, width, sdv_len, sdv_w) -> np.ndarray:
    """(N,) each plan's least clearance beside the vehicle at `pose` over the part of the
    vehicle that its 4.5 s reaches (NaN: it never gets beside it)."""
    p = to_frame(plans_xy, pose)  # (N, T, 2)
    beside = np.abs(p[..., 0]) < length / 2 + sdv_len / 2
    clear = np.where(beside, np.abs(p[..., 1]) - (width / 2 + sdv_w / 2), np.inf).min(1)
    return np.where(beside.any(1), clear, np.nan)


def replans(scene, run) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, float]]:
    """Per parked vehicle passed (`_passed`): (agent id, the chosen plan's clearance (S,), the
    widest plan's (S,), whether every plan is predicted to collide with anything (S,), at
    the frames BEFORE_S seconds before the SDV is first beside it (NaN where the run had
    not started or the plan does not reach it), and the clearance the SDV drives)."""
    ag, sdv_len, sdv_w = scene.agents, scene.sdv.size[0, 0], scene.sdv.size[0, 1]
    out = []
    for a, pose, length, width, sim, beside, _, _ in _passed(scene, run):
        first = int(np.argmax(beside))
        chosen, widest, every = (np.full(len(BEFORE_S), np.nan) for _ in range(3))
        for k, sec in enumerate(BEFORE_S):
            i = first - int(round(sec / scene.dt))
            if i < 0:
                continue
            p = run.predictions[i]
            c = _beside_clearance(p.plans_xy, pose, length, width, sdv_len, sdv_w)
            chosen[k] = c[p.selected]
            widest[k] = np.nanmax(c) if np.isfinite(c).any() else np.nan
            every[k] = float((p.first_collision_step < p.plans_xy.shape[1]).all())
        driven = float(np.abs(sim[beside, 1]).min() - (width / 2 + sdv_w / 2))
        out.append((int(ag.ids[a]), chosen, widest, every, driven))
    return out


def open_loop(scene, planner) -> list[tuple[float, float, float, float, float]]:
    """Per log state 8-30 m behind a parked vehicle on the SDV's way: (distance m, the most
    probable plan's clearance beside it, the best plan's, the log's, the log's move away
    from it from now to beside it), m."""
    sdv_len, sdv_w = scene.sdv.size[0, 0], scene.sdv.size[0, 1]
    out = []
    for _, pose, length, width in parked_vehicles(scene):
        log = to_frame(scene.sdv.xy[0], pose)
        if np.abs(log[:, 1]).min() > 6:
            continue
        ahead = -log[:, 0] * np.sign(log[-1, 0] - log[0, 0]) - length / 2 - sdv_len / 2
        frames = [f for f in range(10, scene.num_frames - 46, 5) if 8 < ahead[f] < 30]
        gap, reach = width / 2 + sdv_w / 2, length / 2 + sdv_len / 2
        for f, p in zip(frames, planner.predict(scene, frames) if frames else [], strict=True):
            fut = log[f + 1 : f + 46]
            log_beside = np.abs(fut[:, 0]) < reach
            plans = to_frame(p.plans_xy, pose)  # (N, 45, 2)
            beside = np.abs(plans[..., 0]) < reach
            if not log_beside.any() or not beside.any(1).all():
                continue  # the log, or a plan, does not reach it within 4.5 s
            clear = np.where(beside, np.abs(plans[..., 1]) - gap, np.inf).min(1)  # (N,)
            log_side = np.abs(fut[log_beside, 1]).min()
            out.append((
                float(ahead[f]),
                float(clear[int(np.argmax(p.plan_probs))]),
                float(clear.max()),
                float(log_side - gap),
                float(log_side - abs(log[f, 1])),
            ))  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    ap.add_argument("--scenes", default="synth:600000..600500")
    ap.add_argument("--policy", default="mincostcc", help="the closed loop's (default mincostcc)")
    args = ap.parse_args()
    planner = load_planner(args.checkpoint, "mincost").with_policy(args.policy)
    rows, contacts, scenes, ol, rp = [], 0, 0, [], []
    for uri in _scene_uris(args.scenes):
        scene = load_scene(uri)
        if family_of(scene) != "parked_truck":
            continue
        scenes += 1
        ol += open_loop(scene, planner)
        run = simulate(scene, planner, "closed_loop")
        hit = {e.agent for e in evaluate_run(run).events if e.kind == "estimated_contacts"}
        rp += [(aid in hit, *r) for aid, *r in replans(scene, run)]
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
    if rp:
        print(
            f"the plans as the SDV nears, at {', '.join(f'{t:g}' for t in BEFORE_S)} s before"
            " it is first beside the vehicle (medians, of how many passes had the figure):"
        )
        for name, sel in (("every pass", [True] * len(rp)), ("with a contact", [r[0] for r in rp])):
            m = [r for r, s in zip(rp, sel) if s]
            if not m:
                continue
            chosen, widest, every = (np.array([r[k] for r in m]) for k in (1, 2, 3))
            print(
                f"  {name} ({len(m)}): chosen plan {_fmt(chosen)} m; widest plan {_fmt(widest)}"
                f" m; every plan predicted to collide (with anything) in"
                f" {' '.join(f'{int(np.nansum(c))}/{np.isfinite(c).sum()}' for c in every.T)};"
                f" driven {np.median([r[4] for r in m]):+.2f} m"
            )
    o = np.array(ol, float).reshape(-1, 5)
    print(f"open loop, {len(o)} log states 8-30 m behind a parked vehicle (clearance beside it):")
    for lo, hi in ((8, 15), (15, 22), (22, 30)):
        m = o[(o[:, 0] >= lo) & (o[:, 0] < hi)]
        if len(m):
            print(
                f"  {lo}-{hi} m: most probable plan {np.median(m[:, 1]):+.2f} m (under 0 in"
                f" {np.mean(m[:, 1] < 0):.0%}), best plan {np.median(m[:, 2]):+.2f} m, log"
                f" {np.median(m[:, 3]):+.2f} m"
            )
    if len(o) > 1:
        plan_move = o[:, 4] - (o[:, 3] - o[:, 1])
        k, b = np.linalg.lstsq(np.stack([o[:, 4], np.ones(len(o))], 1), plan_move, rcond=None)[0]
        print(f"  the most probable plan's move away = {k:.2f} x the log's {b:+.2f} m")


def _fmt(x: np.ndarray) -> str:
    """(P, S) -> each column's median and how many of the P it rests on."""
    return " ".join(
        f"{np.nanmedian(c):+.2f} ({np.isfinite(c).sum()})" if np.isfinite(c).any() else "- (0)"
        for c in x.T
    )


if __name__ == "__main__":
    main()
