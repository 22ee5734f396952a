"""Closed-loop evaluation over many scenes, policies and checkpoints: the paper's Table 1 and
Fig. 3a, with every scene's result and events kept (the way from a rate to the failure),
and the open-loop section; the result is a `core.results.Report`.

`closed_loop(EvalSpec(...))`, then `add_open_loop` and `against_baseline`, is `spn-viz
eval`; `run_jobs` / `run_jobs_ray` and `aggregate` are its parts (the studies and the
benchmarks use them alone)."""

from __future__ import annotations

import multiprocessing as mp
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.metrics import RunMetrics, evaluate_run
from core.openloop import OpenLoopSection
from core.results import LOG, Event, Failure, PolicyResult, Report, SceneResult
from core.sim import Run, simulate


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
    from core.plugins import load_planner

    if "base" not in _PLANNER:  # a checkpoint or another planner (`core.plugins`)
        _PLANNER["base"] = load_planner(_PLANNER.get("checkpoint"), "mincost")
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


def run_scene_jobs(jobs: Sequence[Job]) -> list[tuple[Job, RunMetrics]]:
    """The jobs of one scene and mode: the log replayed, the policies simulated together in
    lockstep (`core.sim.simulate_policies`: one network forward per frame while the
    policies agree; each run exactly what it would be alone)."""
    from dataclasses import replace

    from core.sim import simulate_policies
    from core.sources import load_scene

    scene = load_scene(jobs[0].uri)
    sims = [j for j in jobs if j.policy != LOG]
    runs = (
        simulate_policies(scene, [_planner(j.policy) for j in sims], jobs[0].mode) if sims else []
    )
    by_job = dict(zip(sims, runs))
    out = []
    for j in jobs:
        run = log_run(scene) if j.policy == LOG else by_job[j]
        out.append((j, replace(evaluate_run(run), scene=scene.id, family=family_of(scene))))
    return out


def _try_scene(jobs: tuple[Job, ...]) -> list[tuple[Job, RunMetrics | str]]:
    """`run_scene_jobs`, with a scene that cannot be read or run reported, for each of its
    jobs, as its one-line reason."""
    from core.errors import SpnVizError

    try:
        return run_scene_jobs(jobs)
    except (SpnVizError, OSError, ValueError) as e:
        return [(j, " ".join(str(e).split())) for j in jobs]


def by_scene(jobs: Sequence[Job]) -> list[tuple[Job, ...]]:
    """The jobs grouped by (scene, mode), in the order they first appear."""
    groups: dict[tuple[str, str], list[Job]] = {}
    for j in jobs:
        groups.setdefault((j.uri, j.mode), []).append(j)
    return [tuple(g) for g in groups.values()]


def _map(fn, jobs: Sequence, checkpoint, processes: int, progress, ticks=lambda res: 1) -> list:
    """`fn` over `jobs` in this process or a pool of `processes`, each process loading the
    checkpoint once; results as they finish, `progress` called `ticks(result)` times each."""
    out = []

    def done(res):
        out.append(res)
        for _ in range(ticks(res) if progress else 0):
            progress()

    if processes <= 1:
        _init(checkpoint)
        for j in jobs:
            done(fn(j))
        return out
    prepare_backend(checkpoint)  # an export needed is made once, here, not in every worker
    ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
    with ctx.Pool(processes, initializer=_init, initargs=(checkpoint,)) as pool:
        for res in pool.imap_unordered(fn, jobs, chunksize=1):
            done(res)
    return out


def prepare_backend(checkpoint: str | None) -> None:
    """Make the checkpoint's inference backend once in this process (an ONNX export, when
    it is not in the cache yet, is made and checked here), so that the workers find it."""
    from core.backend import default_backend, onnx_available
    from core.plugins import is_checkpoint, load_planner

    if default_backend() == "torch" or not onnx_available() or not is_checkpoint(checkpoint):
        return
    from core.backend import forget_sessions

    load_planner(checkpoint, "mincost")
    forget_sessions()  # the workers are forked next: no session's threads in this process


def run_jobs(
    jobs: Sequence[Job],
    checkpoint: str | None = None,
    processes: int = 1,
    progress: Callable[[], None] | None = None,
) -> tuple[list[tuple[Job, RunMetrics]], list[tuple[Job, str]]]:
    """The jobs in this process or a pool of `processes` (the checkpoint loaded once per
    process). Returns (results, failures): a scene that fails is reported with why, the
    others are kept."""
    # a scene's jobs finish together: a tick for each
    per_scene = _map(_try_scene, by_scene(jobs), checkpoint, processes, progress, len)
    out = [r for rs in per_scene for r in rs]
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
) -> tuple[OpenLoopSection, list[tuple[Job, str]]]:
    """The open-loop section over `uris` (`core.openloop.summarize`): the checkpoint's
    predictions at the log's own states every 0.5 s. Returns (section, failures)."""
    from core.openloop import summarize

    jobs = [Job(u, "open_loop", "open_loop") for u in uris]
    out = _map(_open_loop_job, jobs, checkpoint, processes, progress)
    ok = sorted((s for _, s in out if not isinstance(s, str)), key=lambda s: s.scene)
    return summarize(ok), [(j, s) for j, s in out if isinstance(s, str)]


def scene_result(job: Job, m: RunMetrics) -> SceneResult:
    """One run's result: where it is, how far it got, and its events (scene frames, the
    numbering the debugger uses)."""
    poses = m.event_poses or (None,) * len(m.events)
    ctx = m.event_context or ({},) * len(m.events)
    return SceneResult(
        job.uri, m.scene, m.family, job.mode, m.miles, m.values.get("progress"), tuple(m.chosen),
        tuple(Event.of(e, p, c) for e, p, c in zip(m.events, poses, ctx, strict=True)),
    )  # fmt: skip


def run_jobs_ray(
    jobs: Sequence[Job],
    checkpoint: str | None = None,
    address: str | None = None,
    progress: Callable[[], None] | None = None,
    workers: int | None = None,
) -> tuple[list[tuple[Job, RunMetrics]], list[tuple[Job, str]]]:
    """The jobs as Ray tasks (`ray_map`), a scene's jobs in one task so that its policies
    step in lockstep there as in a process pool (`run_scene_jobs`). Returns (results,
    failures); `progress` is called once a job."""
    out = ray_map(
        _try_scene,
        by_scene(jobs),
        checkpoint,
        address,
        (lambda group, _: [progress() for _ in group]) if progress else None,
        workers,
    )
    results, failures = [], []
    for group, got in out:
        if isinstance(got, str):  # the task or its worker failed: each of its jobs
            failures += [(j, got) for j in group]
            continue
        for j, m in got:
            (failures if isinstance(m, str) else results).append((j, m))
    return results, failures


def ray_map(
    fn: Callable,
    items: Sequence,
    checkpoint: str | None = None,
    address: str | None = None,
    progress: Callable | None = None,
    workers: int | None = None,
    state: dict | None = None,
) -> list[tuple]:
    """`fn(item)` for every item as Ray tasks on `address` (None: a local Ray started here,
    stopped after), as (item, result) in the items' order; a task or worker that fails gives
    (item, its reason) and the rest go on. `fn` must be a module-level function (Ray sends it
    by reference) and may use this process's planner (`_planner`).

    One actor per CPU of the cluster (or `workers`) holds the planner: a checkpoint's bytes
    go into Ray's object store once and each actor reads them once, not once per task
    (another planner goes as its source, `core.plugins`). Scenes are generated or read on
    the workers. Results stream back as they finish (`progress(item, result)` for each). `state`:
    entries each actor puts in its process's `_PLANNER` (e.g. the planner's provenance, which
    a worker that has no copy of the file cannot hash)."""
    try:
        import ray
    except ImportError:
        from core.errors import SpnVizError

        raise SpnVizError(
            '--executor ray: Ray is not installed (pip install -e ".[ray]")'
        ) from None
    from core.checkpoint import PRETRAINED
    from core.plugins import is_checkpoint

    prepare_backend(checkpoint)  # an ONNX export made once here, not by every actor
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

        if is_checkpoint(checkpoint):
            path = Path(checkpoint if checkpoint not in (None, "pretrained") else PRETRAINED)
            blob = ray.put(
                read_input(path, limits.MAX_CHECKPOINT_BYTES, "a checkpoint", CheckpointError)
            )
        else:  # another planner (`core.plugins`): its source, importable on the workers
            blob = ray.put(checkpoint)
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        worker = ray.remote(num_cpus=1)(_EvalWorker)
        actors = [worker.remote(blob, state) for _ in range(n)]
        pending, done_items = {}, {}
        queue = list(enumerate(items))
        for actor in actors:  # one task in flight per actor; refill as they finish
            if queue:
                k, item = queue.pop(0)
                pending[actor.call.remote(fn, item)] = (k, item, actor)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            k, item, actor = pending.pop(ref)
            try:
                done_items[k] = (item, ray.get(ref))
            except Exception as e:  # a task that raised, or a worker that died
                done_items[k] = (item, f"{type(e).__name__}: {' '.join(str(e).split())[:300]}")
                if isinstance(e, ray.exceptions.RayActorError):  # replace the dead worker
                    actor = worker.remote(blob, state)
            if progress:
                progress(*done_items[k])
            if queue:
                k2, nxt = queue.pop(0)
                pending[actor.call.remote(fn, nxt)] = (k2, nxt, actor)
        return [done_items[k] for k in range(len(items))]
    finally:
        if started:
            ray.shutdown()


class _EvalWorker:
    """A Ray actor: the planner built once from the checkpoint's bytes (or, for another
    planner, its source); `call` runs a function of `ray_map` on it."""

    def __init__(self, blob: bytes | str, state: dict | None = None):
        import tempfile

        import torch

        torch.set_num_threads(1)
        if isinstance(blob, str):  # another planner's source
            _init(blob)
            _planner("mincost")
        else:
            fd, path = tempfile.mkstemp(suffix=".safetensors")
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
            _init(path)
            _planner("mincost")  # load now, once
            os.unlink(path)
        _PLANNER.update(state or {})

    def call(self, fn: Callable, item):
        return fn(item)


def aggregate(
    results: Sequence[tuple[Job, RunMetrics]], failures: Sequence[tuple[Job, str]] = ()
) -> Report:
    """Per policy, rates with 95 % CIs and the ADE values, the same per scene family, and
    every scene's result with its events; the jobs that failed, with why."""
    policies: dict[str, list[tuple[Job, RunMetrics]]] = {}
    for job, m in results:
        policies.setdefault(job.policy, []).append((job, m))
    out = {
        name: PolicyResult.of_runs(
            [(scene_result(j, m), m) for j, m in sorted(jm, key=lambda x: x[0].uri)]
        )
        for name, jm in policies.items()
    }
    return Report(
        policies=out,
        miles=max((e.miles for e in out.values()), default=0.0),
        failed=tuple(Failure(j.uri, j.policy, j.mode, why) for j, why in failures),
    )


@dataclass(frozen=True)
class EvalSpec:
    """One `spn-viz eval`: `policies` (names; `log` once) on `uris` in `mode` for each
    checkpoint, `checkpoints` as (label, as given, path or None for the shipped one); with
    several, a policy is named `LABEL/POLICY` and the last is diffed against the first.
    `open_loop`: also the open-loop section per checkpoint. `executor`: processes (a pool
    of `processes`) or ray (at `address`)."""

    uris: tuple[str, ...]
    policies: tuple[str, ...]
    checkpoints: tuple[tuple[str, str, str | None], ...] = (("pretrained", "pretrained", None),)
    mode: str = "closed_loop"
    scenes: str = ""
    processes: int = 1
    executor: str = "processes"
    address: str | None = None
    open_loop: bool = False

    @property
    def runs(self) -> int:
        """The closed-loop runs it will make (log replay once)."""
        planners = len([n for n in self.policies if n != LOG])
        return len(self.uris) * (planners * len(self.checkpoints) + (LOG in self.policies))

    def policy_names(self) -> list[str]:
        """The report's policy names."""
        if len(self.checkpoints) == 1:
            return list(self.policies)
        return [n if n == LOG else f"{lb}/{n}" for n in self.policies
                for lb, _, _ in self.checkpoints]  # fmt: skip


def closed_loop(spec: EvalSpec, progress: Callable[[], None] | None = None) -> Report:
    """Every policy of `spec` on every scene, per checkpoint, as one report (without the
    open-loop section: `add_open_loop`)."""
    from dataclasses import replace

    multi = len(spec.checkpoints) > 1
    results, failures = [], []
    for i, (label, _, ck) in enumerate(spec.checkpoints):
        # log replay does not depend on the checkpoint: once
        todo = [
            Job(u, p, spec.mode) for p in spec.policies if p != LOG or i == 0 for u in spec.uris
        ]
        if spec.executor == "ray":
            res, fail = run_jobs_ray(todo, ck, spec.address, progress=progress)
        else:
            res, fail = run_jobs(todo, ck, processes=spec.processes, progress=progress)
        if multi:  # policies named by checkpoint: "new/mincostcc"

            def named(j: Job, label: str = label) -> Job:
                return j if j.policy == LOG else replace(j, policy=f"{label}/{j.policy}")

            res = [(named(j), m) for j, m in res]
            fail = [(named(j), w) for j, w in fail]
        results += res
        failures += fail
    report = aggregate(results, failures)
    report = replace(
        report, mode=spec.mode, scenes=spec.scenes,
        checkpoint=spec.checkpoints[0][1] if not multi else None,
        checkpoints={lb: given for lb, given, _ in spec.checkpoints},
    )  # fmt: skip
    if multi:  # the last checkpoint against the first, scene by scene
        from core.analysis import scene_diff

        first, last = spec.checkpoints[0][0], spec.checkpoints[-1][0]
        pairs = [(f"{last}/{p}", f"{first}/{p}") for p in spec.policies if p != LOG]
        pairs = [(a, b) for a, b in pairs if a in report.policies and b in report.policies]
        diff = scene_diff(report, report, first, spec.checkpoints[0][1], pairs)
        report = replace(report, diff=diff)
    return report


def add_open_loop(
    report: Report, spec: EvalSpec, progress: Callable[[], None] | None = None
) -> Report:
    """`report` with the open-loop section of each of `spec`'s checkpoints (the scenes that
    failed among its failures, as `LABEL/open_loop`)."""
    from dataclasses import replace

    sections, failed = {}, list(report.failed)
    for label, _, ck in spec.checkpoints:
        sections[label], fail = open_loop(spec.uris, ck, processes=spec.processes,
                                          progress=progress)  # fmt: skip
        failed += [Failure(j.uri, f"{label}/open_loop", "open_loop", w) for j, w in fail]
    return replace(report, open_loop=sections, failed=tuple(failed))


def against_baseline(
    report: Report, base: Report, file: str, fail_on: str
) -> tuple[Report, list[str]]:
    """`report` gated against `base` (`core.analysis.compare` with the `--fail-on` spec) and
    diffed with it scene by scene; and the one-line reasons of the gate's failures."""
    from dataclasses import replace

    from core.analysis import compare, parse_gate, scene_diff
    from core.results import Gate

    rows, fails = compare(report, base, parse_gate(fail_on))
    return replace(
        report,
        baseline=Gate(file, fail_on, rows),
        diff=scene_diff(report, base, file, base.checkpoint),
    ), fails
