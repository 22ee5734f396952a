"""What differs between real and synthetic inputs (#27's first step, measured, not assumed):
the samples in ../shared/data (read in place) beside synthetic scenes of every family, on
the statistics the network's input depends on. Prints one table, a column a source; the
column "realistic" is the synthetic scenes as `spn-viz train --realism` draws them
(`core.augment`), "bystanders" as `--bystanders 1` draws them; the last two are the synthetic parking lot and nuScenes 0916, a parking lot.

- agents: observed per frame; the share of tracks with a gap (occlusion: an agent that
  vanishes and comes back) and tracks per agent-second (appearing and vanishing);
- jitter: the RMS of the second difference of moving vehicles' positions (m, per 0.1 s
  step: tracker noise on top of motion) and of standing agents' headings (rad per step);
- the SDV: its mean and top speed, the RMS of its logged acceleration's change (m/s^2 a
  step: the history the network sees);
- kinds: the share of vehicles, pedestrians, cyclists, others; vehicles' median length;
  pedestrians standing (median speed under 0.5 m/s) within 8 m of the SDV's logged path;
- map: polylines within 70 m of the SDV (mean over frames), their point spacing (m), lane
  width (twice a centreline's median distance to the nearest boundary or road edge), the
  route's curvature (95th percentile of |kappa| over 5 m, 1/m).

    python benchmarks/real_vs_synth.py [--synth 40]
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np

from core.augment import RealismConfig, realistic
from core.scene import AgentKind, PolylineKind, Scene
from core.sources import load_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def real_uris() -> dict[str, list[str]]:
    sn = sorted(glob.glob(str(DATA / "scenarionet/nuscenes/*.pkl")))
    av2s = sorted(str(p) for p in (DATA / "av2/sensor").glob("*"))
    return {
        "nuScenes": [f"scenarionet:{p}" for p in sn],
        "AV2": [f"av2:{DATA / 'av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151'}"]
        + [f"av2:{p}" for p in av2s],
        "L5Kit": [f"l5kit:{DATA / 'l5kit/single_scene.zarr'}"],
    }


def _runs(valid: np.ndarray) -> int:
    """The number of observed stretches of one track."""
    v = valid.astype(np.int8)
    return int((np.diff(np.r_[0, v]) == 1).sum())


def stats(scene: Scene) -> dict[str, float]:
    ag, dt = scene.agents, scene.dt
    out: dict[str, float] = {}
    a, t = ag.valid.shape
    out["agents a frame"] = float(ag.valid.sum(0).mean()) if a else 0.0
    runs = np.array([_runs(ag.valid[i]) for i in range(a)]) if a else np.zeros(0)
    out["tracks with a gap"] = float((runs > 1).mean()) if a else 0.0
    seconds = ag.valid.sum() * dt
    out["track starts /agent-s"] = float(runs.sum() / max(seconds, 1e-9))
    # jitter: second differences where three consecutive frames are observed
    ok3 = ag.valid[:, 2:] & ag.valid[:, 1:-1] & ag.valid[:, :-2]
    dd = ag.xy[:, 2:] - 2 * ag.xy[:, 1:-1] + ag.xy[:, :-2]
    speed = np.linalg.norm(ag.velocity[:, 1:-1], axis=-1)
    veh = (ag.kind == AgentKind.VEHICLE)[:, None]
    moving = ok3 & veh & (speed > 2.0)
    out["position jitter (m)"] = (
        float(np.sqrt((dd[moving] ** 2).sum(-1).mean())) if moving.any() else float("nan")
    )
    ok2 = ag.valid[:, 1:] & ag.valid[:, :-1]
    dyaw = np.angle(np.exp(1j * np.diff(ag.yaw, axis=1)))
    still = ok2 & (np.linalg.norm(ag.velocity[:, 1:], axis=-1) < 0.3)
    out["standing yaw jitter (rad)"] = (
        float(np.sqrt((dyaw[still] ** 2).mean())) if still.any() else float("nan")
    )
    sdv_v = scene.sdv.speed[0]
    out["SDV mean speed (m/s)"] = float(sdv_v.mean())
    out["SDV top speed (m/s)"] = float(sdv_v.max())
    acc = np.diff(sdv_v) / dt
    out["SDV accel change (m/s^2 a step)"] = float(np.sqrt((np.diff(acc) ** 2).mean()))
    kinds = ag.kind[ag.valid.any(1)] if a else np.zeros(0)
    for k, name in ((AgentKind.VEHICLE, "vehicles"), (AgentKind.PEDESTRIAN, "pedestrians"),
                    (AgentKind.CYCLIST, "cyclists")):  # fmt: skip
        out[f"share {name}"] = float((kinds == k).mean()) if len(kinds) else 0.0
    out["share other kinds"] = (
        1.0 - sum(out[f"share {n}"] for n in ("vehicles", "pedestrians", "cyclists"))
        if len(kinds)
        else 0.0
    )
    path = scene.sdv.xy[0][scene.sdv.valid[0]]
    standing_peds = 0
    for i in np.flatnonzero(ag.kind == AgentKind.PEDESTRIAN):
        v = ag.valid[i]
        if v.sum() >= 10 and np.median(np.linalg.norm(ag.velocity[i][v], axis=-1)) < 0.5:
            d = np.linalg.norm(ag.xy[i][v][:, None] - path[None], axis=-1).min()
            standing_peds += int(d < 8.0)
    out["standing pedestrians within 8 m"] = float(standing_peds)
    vl = ag.size[ag.kind == AgentKind.VEHICLE, 0]
    out["vehicle length (m)"] = float(np.median(vl)) if len(vl) else float("nan")
    mp = scene.map
    pts = mp.points
    if mp.num_polylines:
        owner = np.repeat(np.arange(mp.num_polylines), np.diff(mp.starts))
        frames = np.arange(0, t, 10)
        near = [
            len(np.unique(owner[np.linalg.norm(pts - scene.sdv.xy[0, f], axis=-1) < 70.0]))
            for f in frames
        ]
        out["polylines within 70 m"] = float(np.mean(near))
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
        inside = np.diff(owner) == 0
        out["point spacing (m)"] = float(np.median(seg[inside])) if inside.any() else float("nan")
        centre = np.isin(owner, np.flatnonzero(mp.kind == PolylineKind.LANE_CENTER))
        side = np.isin(
            owner,
            np.flatnonzero(np.isin(mp.kind, (PolylineKind.LANE_BOUNDARY, PolylineKind.ROAD_EDGE))),
        )
        if centre.any() and side.any():
            c = pts[centre][:: max(1, centre.sum() // 2000)]
            s_ = pts[side]
            d = (
                np.min(np.linalg.norm(c[:, None] - s_[None], axis=-1), axis=1)
                if len(s_) < 20000
                else np.full(len(c), np.nan)
            )
            out["lane width (m)"] = float(2 * np.median(d))
        else:
            out["lane width (m)"] = float("nan")
    r = scene.route
    if len(r) > 3:
        from core.geometry import resample

        rr = resample(r, step=1.0)
        h = np.unwrap(np.arctan2(np.diff(rr[:, 1]), np.diff(rr[:, 0])))
        kappa = np.abs(h[5:] - h[:-5]) / 5.0 if len(h) > 5 else np.zeros(1)
        out["route curvature p95 (1/m)"] = float(np.percentile(kappa, 95))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--synth", type=int, default=40, help="synthetic scenes (every family)")
    ap.add_argument("--lots", type=int, default=10, help="synthetic parking lots")
    args = ap.parse_args()
    if not DATA.is_dir():
        raise SystemExit(f"no real data at {DATA}")
    groups = {name: [stats(load_scene(u)) for u in uris] for name, uris in real_uris().items()}
    synth = [load_scene(f"synth:{950000 + i}") for i in range(args.synth)]
    groups["synthetic"] = [stats(s) for s in synth]
    # as training's domain randomisation draws them (`spn-viz train --realism`)
    groups["realistic"] = [
        stats(realistic(s, np.random.default_rng(i), RealismConfig())) for i, s in enumerate(synth)
    ]
    off = {"warp_probability": 0.0, "noise_probability": 0.0, "clutter_probability": 0.0}
    by = RealismConfig(**off, bystander_probability=1.0)  # `spn-viz train --bystanders 1`
    groups["bystanders"] = [
        stats(realistic(s, np.random.default_rng(i), by)) for i, s in enumerate(synth)
    ]
    # the parking lot (a family outside the seed cycle), beside nuScenes 0916's
    groups["parking lot"] = [
        stats(load_scene(f"synth:{950000 + i}?family=parking_lot")) for i in range(args.lots)
    ]
    nu = real_uris()["nuScenes"]  # 0916's statistics, already taken among nuScenes'
    groups["0916"] = [r for u, r in zip(nu, groups["nuScenes"]) if "0916" in u]
    keys = list(groups["synthetic"][0])
    counts = {g: len(v) for g, v in groups.items()}
    head = f"{'statistic':34s}" + "".join(f"{g + f' ({counts[g]})':>16s}" for g in groups)
    print(head)
    print("-" * len(head))
    for k in keys:
        cells = []
        for rows in groups.values():
            vals = np.array([r.get(k, np.nan) for r in rows], float)
            cells.append(f"{np.nanmean(vals):16.3g}" if np.isfinite(vals).any() else f"{'-':>16s}")
        print(f"{k:34s}" + "".join(cells))


if __name__ == "__main__":
    main()
