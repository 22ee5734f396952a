"""Closed-loop evaluation over many scenes and policies: the paper's Table 1 and Fig. 3a."""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core.metrics import EVENT_METRICS, RunMetrics, evaluate_run, rate
from core.sim import Run, simulate

LOG = "log"


def log_run(scene, start: int | None = None, end: int | None = None) -> Run:
    """Log replay as a Run (the floor of every metric): the SDV and agents as logged."""
    from core.features import sdv_state_at
    from core.sim import check_runnable

    check_runnable(scene)
    start = min(10, scene.num_frames - 2) if start is None else start
    end = scene.num_frames - 1 if end is None else end
    frames = np.arange(start, end + 1)
    sdv = np.stack([sdv_state_at(scene, f) for f in frames])
    ag = scene.agents
    return Run(
        scene, "log", LOG, frames, sdv, ag.xy[:, frames], ag.yaw[:, frames], ag.valid[:, frames], ()
    )


@dataclass(frozen=True)
class Job:
    uri: str
    policy: str
    mode: str


_PLANNER = {}


def _init(checkpoint: str | None) -> None:
    import torch

    torch.set_num_threads(1)
    _PLANNER["checkpoint"] = checkpoint


def _planner(policy: str):
    """This process's planner for `policy`: the checkpoint is loaded once, shared by all."""
    from core.planner import Planner

    if "base" not in _PLANNER:
        ck = _PLANNER.get("checkpoint")
        _PLANNER["base"] = (
            Planner.from_checkpoint(ck, "mincost") if ck else Planner.from_pretrained("mincost")
        )
    return _PLANNER["base"].with_policy(policy)


def run_job(job: Job) -> tuple[Job, RunMetrics]:
    from core.sources import load_scene

    scene = load_scene(job.uri)
    run = log_run(scene) if job.policy == LOG else simulate(scene, _planner(job.policy), job.mode)
    return job, evaluate_run(run)


def run_jobs(
    jobs: Sequence[Job],
    checkpoint: str | None = None,
    processes: int = 1,
    progress: Callable[[], None] | None = None,
) -> list[tuple[Job, RunMetrics]]:
    out = []
    if processes <= 1:
        _init(checkpoint)
        for j in jobs:
            out.append(run_job(j))
            if progress:
                progress()
        return out
    ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
    with ctx.Pool(processes, initializer=_init, initargs=(checkpoint,)) as pool:
        for res in pool.imap_unordered(run_job, jobs, chunksize=1):
            out.append(res)
            if progress:
                progress()
    return out


def aggregate(results: Sequence[tuple[Job, RunMetrics]]) -> dict:
    """The eval JSON: total miles and, per policy, rates with 95 % CIs and the ADE values."""
    policies: dict[str, list[RunMetrics]] = {}
    for job, m in results:
        policies.setdefault(job.policy, []).append(m)
    out = {"miles": 0.0, "policies": {}}
    for name, ms in policies.items():
        mi = sum(m.miles for m in ms)
        entry = {"miles": mi, "runs": len(ms)}
        for kind in EVENT_METRICS:
            entry[kind] = rate(sum(1 for m in ms for e in m.events if e.kind == kind), mi)
        for key in ("sdv_min_ade_3s", "agent_min_ade_3s", "progress"):
            vals = [m.values[key] for m in ms if m.values.get(key) is not None]
            entry[key] = float(np.mean(vals)) if vals else None
        out["policies"][name] = entry
    out["miles"] = max((e["miles"] for e in out["policies"].values()), default=0.0)
    return out


def format_table(report: dict) -> str:
    """Table 1 layout: a row per policy, events per 1k miles with the 95 % CI."""
    cols = list(EVENT_METRICS)
    head = f"{'policy':<12} {'miles':>7}  " + "  ".join(f"{c.replace('_', ' '):>24}" for c in cols)
    lines = [head, "-" * len(head)]
    for name, e in report["policies"].items():
        cells = []
        for c in cols:
            r = e[c]
            cells.append(
                f"{r['per_1k_miles']:7.0f} ({r['ci95'][0]:5.0f}, {r['ci95'][1]:5.0f})".rjust(24)
            )
        lines.append(f"{name:<12} {e['miles']:7.1f}  " + "  ".join(cells))
    return "\n".join(lines)


def format_expert_profile(report: dict) -> str:
    """Fig. 3a: aggressiveness and passiveness per fixed expert."""
    rows = [(k, v) for k, v in report["policies"].items() if k.startswith("fixed:")]
    if not rows:
        return ""
    rows.sort(key=lambda kv: int(kv[0].split(":")[1]))
    lines = [
        f"{'expert':<10} {'aggressiveness /1k mi':>22} {'passiveness /1k mi':>20} {'progress':>9}"
    ]
    for k, v in rows:
        lines.append(
            f"{k:<10} {v['aggressiveness']['per_1k_miles']:22.0f} "
            f"{v['passiveness']['per_1k_miles']:20.0f} {v['progress'] or 0:9.2f}"
        )
    return "\n".join(lines)
