"""Closed-loop evaluation over many scenes and policies: the paper's Table 1 and Fig. 3a,
with every scene's result and events kept (the way from a rate to the failure)."""

from __future__ import annotations

import multiprocessing as mp
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.metrics import EVENT_METRICS, RunMetrics, evaluate_run, rate
from core.sim import Run, simulate

LOG = "log"
FORMAT = "spn-viz-eval"
VERSION = 2  # 1: totals only (before per-scene results)


def family_of(scene) -> str:
    """A scene's family: the synthetic family from its id, else its source (`av2`, ...), as
    a lower-case word (a scene log names its own source: whatever it says becomes one)."""
    fam = scene.id.split("-", 2)[-1] if scene.source == "synth" else scene.source
    fam = re.sub(r"[^a-z0-9_]+", "_", str(fam).lower()).strip("_")[:64]
    return fam or "unknown"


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
    _PLANNER.clear()  # a planner of another checkpoint, loaded earlier in this process, goes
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
    from dataclasses import replace

    from core.sources import load_scene

    scene = load_scene(job.uri)
    run = log_run(scene) if job.policy == LOG else simulate(scene, _planner(job.policy), job.mode)
    return job, replace(evaluate_run(run), scene=scene.id, family=family_of(scene))


def _try_job(job: Job) -> tuple[Job, RunMetrics | str]:
    """`run_job`, with a scene that cannot be read or run reported as its one-line reason."""
    from core.errors import SpnVizError

    try:
        return run_job(job)
    except (SpnVizError, OSError, ValueError) as e:
        return job, " ".join(str(e).split())


def _map(fn, jobs: Sequence[Job], checkpoint, processes: int, progress) -> list:
    """`fn` over `jobs` in this process or a pool of `processes`, each process loading the
    checkpoint once; results as they finish."""
    out = []
    if processes <= 1:
        _init(checkpoint)
        for j in jobs:
            out.append(fn(j))
            if progress:
                progress()
        return out
    ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
    with ctx.Pool(processes, initializer=_init, initargs=(checkpoint,)) as pool:
        for res in pool.imap_unordered(fn, jobs, chunksize=1):
            out.append(res)
            if progress:
                progress()
    return out


def run_jobs(
    jobs: Sequence[Job],
    checkpoint: str | None = None,
    processes: int = 1,
    progress: Callable[[], None] | None = None,
) -> tuple[list[tuple[Job, RunMetrics]], list[tuple[Job, str]]]:
    """The jobs in this process or a pool of `processes` (the checkpoint loaded once per
    process). Returns (results, failures): a scene that fails is reported with why, the
    others are kept."""
    out = _map(_try_job, jobs, checkpoint, processes, progress)
    ok = [(j, m) for j, m in out if not isinstance(m, str)]
    return ok, [(j, m) for j, m in out if isinstance(m, str)]


def _open_loop_job(job: Job):
    """One scene's open-loop samples (`core.openloop.scene_samples`), or its one-line reason."""
    from core.errors import SpnVizError
    from core.openloop import scene_samples
    from core.sources import load_scene

    try:
        scene = load_scene(job.uri)
        return job, scene_samples(scene, _planner("mincost"), family_of(scene))
    except (SpnVizError, OSError, ValueError) as e:
        return job, " ".join(str(e).split())


def open_loop(
    uris: Sequence[str],
    checkpoint: str | None = None,
    processes: int = 1,
    progress: Callable[[], None] | None = None,
) -> tuple[dict, list[tuple[Job, str]]]:
    """The open-loop section of the eval JSON over `uris` (`core.openloop.summarize`): the
    checkpoint's predictions at the log's own states every 0.5 s. Returns (section,
    failures)."""
    from core.openloop import summarize

    jobs = [Job(u, "open_loop", "open_loop") for u in uris]
    out = _map(_open_loop_job, jobs, checkpoint, processes, progress)
    ok = sorted((s for _, s in out if not isinstance(s, str)), key=lambda s: s.scene)
    return summarize(ok), [(j, s) for j, s in out if isinstance(s, str)]


def _totals(ms: Sequence[RunMetrics]) -> dict:
    mi = sum(m.miles for m in ms)
    entry = {"miles": mi, "runs": len(ms)}
    for kind in EVENT_METRICS:
        entry[kind] = rate(sum(1 for m in ms for e in m.events if e.kind == kind), mi)
    for key in ("sdv_min_ade_3s", "agent_min_ade_3s", "progress"):
        vals = [m.values[key] for m in ms if m.values.get(key) is not None]
        entry[key] = float(np.mean(vals)) if vals else None
    chosen = [m.chosen for m in ms if m.chosen]
    if chosen and len({len(c) for c in chosen}) == 1:  # frames each expert was chosen
        entry["chosen"] = np.sum(chosen, 0).astype(int).tolist()
    return entry


def scene_result(job: Job, m: RunMetrics) -> dict:
    """One run's entry in the eval JSON: where it is, how far it got, and its events (scene
    frames, the numbering the debugger uses)."""
    return {
        "uri": job.uri,
        "scene": m.scene,
        "family": m.family,
        "mode": job.mode,
        "miles": m.miles,
        "progress": m.values.get("progress"),
        **({"chosen": list(m.chosen)} if m.chosen else {}),
        "events": [
            {
                "metric": e.kind,
                "start": e.start,
                "end": e.end,
                "agent": e.agent,
                "severity": e.severity,
                "value": e.value,
                "sdv_pose": list(pose) if pose else None,
                **ctx,
            }
            for e, pose, ctx in zip(
                m.events,
                m.event_poses or [()] * len(m.events),
                m.event_context or [{}] * len(m.events),
                strict=True,
            )
        ],
    }


def run_jobs_ray(
    jobs: Sequence[Job],
    checkpoint: str | None = None,
    address: str | None = None,
    progress: Callable[[], None] | None = None,
    workers: int | None = None,
) -> tuple[list[tuple[Job, RunMetrics]], list[tuple[Job, str]]]:
    """The jobs as Ray tasks on `address` (None: a local Ray started here, stopped after).

    One actor per CPU of the cluster (or `workers`) holds the planner: the checkpoint's
    bytes go into Ray's object store once and each actor reads them once, not once per
    task. Scenes are generated or read on the workers. Results stream back as they finish;
    a task or worker that fails marks its job failed, with the reason, and the rest go on.
    Returns (results, failures)."""
    try:
        import ray
    except ImportError:
        from core.errors import SpnVizError

        raise SpnVizError(
            '--executor ray: Ray is not installed (pip install -e ".[ray]")'
        ) from None
    from core.checkpoint import PRETRAINED

    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
            ignore_reinit_error=True,
        )
    try:
        from core import limits
        from core.errors import CheckpointError
        from core.fileio import read_input

        path = Path(checkpoint or PRETRAINED)
        blob = ray.put(
            read_input(path, limits.MAX_CHECKPOINT_BYTES, "a checkpoint", CheckpointError)
        )
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        worker = ray.remote(num_cpus=1)(_EvalWorker)
        actors = [worker.remote(blob) for _ in range(n)]
        pending, results, failures = {}, [], []
        queue = list(jobs)
        for actor in actors:  # one task in flight per actor; refill as they finish
            if queue:
                job = queue.pop(0)
                pending[actor.run.remote(job)] = (job, actor)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            job, actor = pending.pop(ref)
            try:
                job, got = ray.get(ref)
                if isinstance(got, str):  # the scene could not be read or run
                    failures.append((job, got))
                else:
                    results.append((job, got))
            except Exception as e:  # a task that raised, or a worker that died
                failures.append((job, f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"))
                if isinstance(e, ray.exceptions.RayActorError):  # replace the dead worker
                    actor = worker.remote(blob)
            if progress:
                progress()
            if queue:
                nxt = queue.pop(0)
                pending[actor.run.remote(nxt)] = (nxt, actor)
        return results, failures
    finally:
        if started:
            ray.shutdown()


class _EvalWorker:
    """A Ray actor: the planner built once from the checkpoint's bytes."""

    def __init__(self, blob: bytes):
        import tempfile

        import torch

        torch.set_num_threads(1)
        fd, path = tempfile.mkstemp(suffix=".safetensors")
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
        _init(path)
        _planner("mincost")  # load now, once
        os.unlink(path)

    def run(self, job: Job) -> tuple[Job, RunMetrics | str]:
        return _try_job(job)


def aggregate(
    results: Sequence[tuple[Job, RunMetrics]], failures: Sequence[tuple[Job, str]] = ()
) -> dict:
    """The eval JSON: per policy, rates with 95 % CIs and the ADE values, the same per scene
    family, and every scene's result with its events; the jobs that failed, with why."""
    policies: dict[str, list[tuple[Job, RunMetrics]]] = {}
    for job, m in results:
        policies.setdefault(job.policy, []).append((job, m))
    out = {"format": FORMAT, "version": VERSION, "miles": 0.0, "policies": {}}
    for name, jm in policies.items():
        jm = sorted(jm, key=lambda x: x[0].uri)
        ms = [m for _, m in jm]
        entry = _totals(ms)
        fams: dict[str, list[RunMetrics]] = {}
        for m in ms:
            fams.setdefault(m.family, []).append(m)
        entry["families"] = {f: _totals(v) for f, v in sorted(fams.items())}
        entry["scenes"] = [scene_result(j, m) for j, m in jm]
        out["policies"][name] = entry
    out["miles"] = max((e["miles"] for e in out["policies"].values()), default=0.0)
    out["failed"] = [
        {"uri": j.uri, "policy": j.policy, "mode": j.mode, "error": why} for j, why in failures
    ]
    return out


def event_severity(ev: dict) -> float:
    """How bad an event (of the eval JSON) is, larger worse, comparable within a metric:
    contacts by how many frames they last, close calls by the smallest time to collision or
    headway, brakes by the deceleration, passiveness / aggressiveness by the speed gap."""
    metric, v = ev["metric"], float(ev["value"])
    if metric == "estimated_contacts":
        return float(ev["end"] - ev["start"] + 1)
    if metric == "aggressiveness":
        return v
    return -v  # close calls (s), discomfort brakes (m/s^2, < 0), passiveness (m/s, < 0)


def read_eval(path) -> dict:
    """An eval JSON written by `spn-viz eval --json`, read by the one way to open a user's
    file and checked field by field (`core.schema.check_eval`); a foreign, older or broken
    file is a `SpnVizError` naming it and the field (one line)."""
    from core import limits
    from core.errors import SpnVizError
    from core.fileio import read_input_json
    from core.schema import check_eval

    report = read_input_json(path, limits.MAX_JSON_BYTES, "an eval JSON")
    if not isinstance(report, dict) or report.get("format") != FORMAT:
        raise SpnVizError(f"{path}: not an spn-viz eval JSON (no format {FORMAT!r})")
    if report.get("version") != VERSION:
        raise SpnVizError(
            f"{path}: eval JSON version {str(report.get('version'))[:20]}; this spn-viz reads "
            f"version {VERSION} (rerun spn-viz eval)"
        )
    return check_eval(report, str(path))


def format_table(report: dict, rows: dict | None = None, label: str = "policy") -> str:
    """Table 1 layout: a row per policy (or per entry of `rows`), events per 1k miles with
    the 95 % CI and the raw count."""
    cols = list(EVENT_METRICS)
    rows = report["policies"] if rows is None else rows
    width = max([12] + [len(k) for k in rows])
    head = f"{label:<{width}} {'miles':>7}  " + "  ".join(
        f"{c.replace('_', ' '):>30}" for c in cols
    )
    lines = [head, "-" * len(head)]
    for name, e in rows.items():
        cells = []
        for c in cols:
            r = e[c]
            cells.append(
                f"{r['per_1k_miles']:7.0f} ({r['ci95'][0]:5.0f}, {r['ci95'][1]:5.0f}) n={r['count']:<3d}".rjust(
                    30
                )
            )
        lines.append(f"{name:<{width}} {e['miles']:7.1f}  " + "  ".join(cells))
    return "\n".join(lines)


def format_families(report: dict) -> str:
    """The rates per scene family, a table per policy."""
    out = []
    for name, e in report["policies"].items():
        out.append(f"{name}:")
        out.append(format_table(report, e["families"], label="family"))
        out.append("")
    return "\n".join(out).rstrip()


_RATIO = re.compile(r"[0-9]+(\.[0-9]*)?|\.[0-9]+")


def parse_gate(spec: str) -> list[tuple[str, float]]:
    """`estimated_contacts>1.1,passiveness>1.2` -> [(metric, the ratio to the baseline that
    fails)]; `SpnVizError` on an unknown metric or a ratio that is not a number > 0."""
    from core.errors import SpnVizError

    out = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        metric, sep, num = part.partition(">")
        metric = metric.strip()
        if not sep or metric not in EVENT_METRICS:
            raise SpnVizError(
                f"--fail-on {part!r}: want METRIC>RATIO with METRIC one of {', '.join(EVENT_METRICS)}"
            )
        num = num.strip()
        ratio = float(num) if _RATIO.fullmatch(num) else float("nan")
        if not (np.isfinite(ratio) and ratio > 0):
            raise SpnVizError(
                f"--fail-on {part!r}: RATIO must be a number > 0 in ASCII digits (e.g. 1.5)"
            )
        out.append((metric, ratio))
    if not out:
        raise SpnVizError(f"--fail-on {spec!r}: names no metric")
    return out


def compare(report: dict, baseline: dict, gate: list[tuple[str, float]]) -> tuple[list, list]:
    """Each gated metric of each policy in both reports: rows (policy, metric, rate, baseline
    rate, ratio, limit, failed) and the one-line reasons of the failures. A baseline rate of
    0 counts as one event over its miles (the least it could have measured), so a metric
    that was never seen fails only beyond that."""
    from core.errors import SpnVizError

    rows, fails, shared = [], [], []
    for name, e in report["policies"].items():
        b = baseline["policies"].get(name)
        if b is None:
            continue
        if not b["miles"] > 0:
            raise SpnVizError(f"the baseline's {name} drove no miles: nothing to compare with")
        shared.append(name)
        if not e["miles"] > 0:  # no rate to compare: a regression, never a silent pass
            fails.append(f"regression: {name} drove no miles in this evaluation (the baseline: "
                         f"{b['miles']:.1f})")  # fmt: skip
            continue
        for metric, limit in gate:
            new, old = e[metric]["per_1k_miles"], b[metric]["per_1k_miles"]
            floor = old if old > 0 else 1000.0 / max(b["miles"], 1e-9)
            ratio = new / floor
            failed = not ratio <= limit  # a NaN never passes
            rows.append((name, metric, new, old, ratio, limit, failed))
            if failed:
                fails.append(
                    f"regression: {name} {metric.replace('_', ' ')} {new:.0f} /1k mi vs "
                    f"{old:.0f} in the baseline ({ratio:.2f}x > {limit:g}x)"
                )
    if not shared:
        raise SpnVizError(
            "the baseline shares no policy with this evaluation (baseline: "
            f"{', '.join(baseline['policies']) or 'none'}): the gate would pass on nothing"
        )
    return rows, fails


STATUSES = ("newly failing", "fixed", "still failing", "unchanged")
SPEED_BANDS = (5.0, 10.0, 15.0)
"""Edges (m/s) of the SDV speed bands failures are grouped by."""


def speed_band(v: float) -> str:
    lo = [b for b in SPEED_BANDS if b <= v]
    hi = [b for b in SPEED_BANDS if b > v]
    if not lo:
        return f"< {hi[0]:g} m/s"
    if not hi:
        return f">= {lo[-1]:g} m/s"
    return f"{lo[-1]:g}-{hi[0]:g} m/s"


def _first(sc: dict, metric: str) -> dict | None:
    return next((e for e in sc["events"] if e["metric"] == metric), None)


def scene_diff(new: dict, old: dict, pairs: Sequence[tuple[str, str]] | None = None) -> dict:
    """What changed scene by scene between two evaluations (or two checkpoints' policies of
    one): for each pair (policy in `new`, policy in `old`; default every planner policy in
    both) and each scene run in both, each metric is `newly failing` (an event now, none
    before), `fixed`, `still failing` or `unchanged` (no event in either). Returns {"rows":
    every scene-metric but the unchanged, most severe first within each status, "summary":
    per policy and metric the count of each status and the rates before and after}."""
    if pairs is None:
        pairs = [(n, n) for n in new["policies"] if n != LOG and n in old["policies"]]
    rows, summary = [], []
    order = {s: i for i, s in enumerate(STATUSES)}
    for pn, po in pairs:
        a_sc = {(sc["uri"], sc["mode"]): sc for sc in new["policies"][pn].get("scenes", [])}
        b_sc = {(sc["uri"], sc["mode"]): sc for sc in old["policies"][po].get("scenes", [])}
        both = sorted(a_sc.keys() & b_sc.keys())
        for metric in EVENT_METRICS:
            counts = dict.fromkeys(STATUSES, 0)
            for key in both:
                ea, eb = _first(a_sc[key], metric), _first(b_sc[key], metric)
                status = STATUSES[0 if ea and not eb else 1 if eb and not ea else 2 if ea else 3]
                counts[status] += 1
                if status == "unchanged":
                    continue
                sc = a_sc[key]
                rows.append({
                    "policy": pn, "baseline_policy": po, "uri": sc["uri"], "scene": sc["scene"],
                    "family": sc["family"], "mode": sc["mode"], "metric": metric,
                    "status": status, "event": ea, "baseline_event": eb,
                })  # fmt: skip
            summary.append({
                "policy": pn, "baseline_policy": po, "metric": metric, "scenes": len(both),
                **{k.replace(" ", "_"): v for k, v in counts.items()},
                "rate": new["policies"][pn][metric]["per_1k_miles"],
                "baseline_rate": old["policies"][po][metric]["per_1k_miles"],
            })  # fmt: skip
    rows.sort(
        key=lambda r: (order[r["status"]], -event_severity(r["event"] or r["baseline_event"]))
    )
    return {"rows": rows, "summary": summary}


def failure_groups(report: dict) -> list[dict]:
    """The planner policies' events grouped by a signature (family, metric, agent kind,
    where the agent was, SDV speed band), groups by count, each with its worst event."""
    groups: dict[tuple, list[dict]] = {}
    for name, e in report["policies"].items():
        if name == LOG:
            continue
        for sc in e.get("scenes", []):
            for ev in sc["events"]:
                sig = (sc["family"], ev["metric"], ev.get("agent_kind", "none"),
                       ev.get("where", "none"), speed_band(ev.get("sdv_speed", 0.0)))  # fmt: skip
                groups.setdefault(sig, []).append(
                    dict(ev, policy=name, uri=sc["uri"], scene=sc["scene"], mode=sc["mode"])
                )
    out = []
    for (fam, metric, kind, where, band), evs in groups.items():
        worst = max(evs, key=event_severity)
        out.append({"family": fam, "metric": metric, "agent_kind": kind, "where": where,
                    "speed_band": band, "count": len(evs), "worst": worst})  # fmt: skip
    out.sort(key=lambda g: (-g["count"], -event_severity(g["worst"])))
    return out


SWEEP_PROGRESS = 0.9
"""The progress (a fraction of the log's) a sweep's best α must keep: the behaviour bar."""


def sweeps(report: dict) -> list[dict]:
    """The α sweeps in an eval: MinCostCC policies of one checkpoint sharing a check (margin,
    obstacles) at 3 or more α, each {"check", "alphas", "policies", "best"}, α ascending; "best" is the
    policy with the fewest estimated contacts per mile among those whose progress is at
    least SWEEP_PROGRESS (ties: the larger progress), or None."""
    from core.policy import MinCostCC, parse_policy

    groups: dict[tuple, list[tuple[float, str]]] = {}
    for name in report["policies"]:
        if name == LOG:
            continue
        label, _, pname = name.rpartition("/")  # a checkpoint's, in a comparison
        pol = parse_policy(pname)
        if isinstance(pol, MinCostCC):
            groups.setdefault((label, pol.margin, pol.obstacles), []).append((pol.alpha, name))
    out = []
    for (label, margin, obstacles), members in sorted(groups.items()):
        members = sorted(dict(sorted(members, reverse=True)).items())  # one policy per α
        if len(members) < 3:
            continue
        ok = [
            (report["policies"][n]["estimated_contacts"]["per_1k_miles"],
             -(report["policies"][n]["progress"] or 0.0), n)
            for _, n in members
            if (report["policies"][n]["progress"] or 0.0) >= SWEEP_PROGRESS
        ]  # fmt: skip
        out.append({
            "check": f"{label + ': ' if label else ''}"
                     f"{'agents and static obstacles' if obstacles else 'agents only'}, "
                     f"{margin:g} m margin",
            "alphas": [a for a, _ in members],
            "policies": [n for _, n in members],
            "best": min(ok)[2] if ok else None,
        })  # fmt: skip
    return out


def format_open_loop(report: dict) -> str:
    """The open-loop section per checkpoint: displacement errors, and the calibration of the
    plan and agent-mode probabilities."""

    def f(x, spec=".2f"):
        return "—" if x is None else format(x, spec)

    lines = [
        f"{'open loop':<14} {'states':>6} {'minADE 3s':>9} {'minFDE 4.5s':>11} {'top ADE 3s':>10} "
        f"{'plan ECE':>8} {'Brier':>6} {'NLL':>5} {'agent minADE':>12} {'agent ECE':>9}"
    ]
    for label, sec in (report.get("open_loop") or {}).items():
        sd, ag = sec["sdv"], sec["agents"]
        lines.append(
            f"{label:<14} {sec['states']:>6} {f(sd['min_ade_3s']):>9} {f(sd['min_fde_4_5s']):>11} "
            f"{f(sd['top_ade_3s']):>10} {f(sd['calibration']['ece'], '.3f'):>8} "
            f"{f(sd['calibration']['brier']):>6} {f(sd['calibration']['nll']):>5} "
            f"{f(ag['min_ade_3s']):>12} {f(ag['calibration']['ece'], '.3f'):>9}"
        )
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
