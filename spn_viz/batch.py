"""Many scenes to rerun recordings in one command, for a user's CI: one `.rrd` per scene,
`index.json` (scene, policy, file, frames, events, metrics per recording) and `index.html`
linking each file with its events. A scene that fails is kept in the index with its error;
the others are still written."""

from __future__ import annotations

import html
import json
import multiprocessing as mp
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

# worker processes load the checkpoint once, as the evaluation's do
from core.evaluation import _PLANNER, _init, _planner

INDEX_FORMAT = "spn-viz-recordings"
INDEX_VERSION = 3
"""1: events of their own keys; 2: events as the eval JSON writes them (`core.results.Event`);
3: with red-light violations (a version 2 index's recordings are made again)."""


@dataclass(frozen=True)
class RecordJob:
    uri: str
    policy: str
    mode: str
    experts: bool  # also every FixedExpert(k), closed loop
    out_dir: str
    explain: bool = False  # also the why per frame (`core.explain.explain_run`)


def _provenance() -> dict[str, str]:
    """This process's checkpoint as the recordings name it (hashed once per process)."""
    from core.plugins import provenance

    if "provenance" not in _PLANNER:
        _PLANNER["provenance"] = provenance(_PLANNER.get("checkpoint"), _PLANNER.get("base"))
    return _PLANNER["provenance"]


def record_one(job: RecordJob) -> dict:
    """Simulate and record one scene; its index entry (with `error` set if it failed)."""
    from core.errors import SpnVizError
    from core.evaluation import Job, family_of, scene_result
    from core.fileio import output_file
    from core.metrics import evaluate_run
    from core.sim import check_runnable, simulate
    from core.sources import load_scene
    from spn_viz.recording import entity_name, record

    entry = {"scene": job.uri, "policy": job.policy, "mode": job.mode, "file": None}
    try:
        scene = check_runnable(load_scene(job.uri))
        planner = _planner(job.policy)
        run = simulate(scene, planner, job.mode)
        m = evaluate_run(run)
        run = replace(run, events=m.events)
        extra = {}
        if job.experts:
            mode = "closed_loop" if job.mode == "open_loop" else job.mode
            for k in range(planner.num_plans):
                extra[f"fixed:{k}"] = simulate(scene, _planner(f"fixed:{k}"), mode)
        tail = "-experts" if extra else ""
        out = output_file(
            job.out_dir, f"{scene.id}-{job.mode}-{entity_name(job.policy)}{tail}", ".rrd"
        )
        explanation = None
        if job.explain:
            from core.explain import explain_run

            explanation = explain_run(planner, run)
        path = record(run, out, extra, checkpoint=_provenance(), explanation=explanation)
        entry.update(
            scene_id=scene.id,
            family=family_of(scene),
            file=path.name,
            bytes=path.stat().st_size,
            frames=[int(run.frames[0]), int(run.frames[-1])],
            events=[asdict(e) for e in scene_result(Job(job.uri, job.policy, job.mode), m).events],
            metrics={"miles": m.miles, **{k: v for k, v in m.values.items()}},
            error=None,
        )
    except (SpnVizError, OSError, ValueError) as e:
        entry["error"] = " ".join(str(e).split())
    return entry


def record_many(
    jobs: Sequence[RecordJob],
    checkpoint: str | None,
    processes: int = 1,
    progress: Callable[[dict], None] | None = None,
    executor: str = "processes",
    address: str | None = None,
) -> list[dict]:
    """Every job's index entry, in the jobs' order (processes > 1: a pool, the checkpoint
    loaded once per process; executor "ray": Ray tasks at `address`, `core.evaluation.
    ray_map`, each recording sent back and written here)."""
    out: dict[int, dict] = {}
    if executor == "ray":
        return _record_ray(jobs, checkpoint, address, progress)
    if processes <= 1:
        _init(checkpoint)
        for i, j in enumerate(jobs):
            out[i] = record_one(j)
            if progress:
                progress(out[i])
    else:
        from core.evaluation import prepare_backend

        prepare_backend(checkpoint)  # an ONNX export made once here, not in every worker
        ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
        with ctx.Pool(processes, initializer=_init, initargs=(checkpoint,)) as pool:
            for i, e in pool.imap_unordered(_indexed, list(enumerate(jobs)), chunksize=1):
                out[i] = e
                if progress:
                    progress(e)
    return [out[i] for i in range(len(jobs))]


def _indexed(arg: tuple[int, RecordJob]) -> tuple[int, dict]:
    return arg[0], record_one(arg[1])


def record_returned(job: RecordJob) -> tuple[dict, bytes | None]:
    """`record_one` into a folder of the worker's own; the entry and the recording's bytes
    (a Ray worker may be another machine)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        entry = record_one(replace(job, out_dir=tmp))
        data = (Path(tmp) / entry["file"]).read_bytes() if entry.get("file") else None
    return entry, data


def _record_ray(jobs, checkpoint, address, progress) -> list[dict]:
    """`record_many` on Ray: each recording comes back and is written into its job's folder
    here, under a temporary name and renamed, as it finishes."""
    from core.evaluation import ray_map
    from core.fileio import atomic_path, output_file
    from core.plugins import provenance

    written: dict[int, dict] = {}

    def write(job: RecordJob, got) -> None:
        if isinstance(got, str):  # the task or its worker failed
            entry = {"scene": job.uri, "policy": job.policy, "mode": job.mode, "file": None,
                     "error": got}  # fmt: skip
        else:
            entry, data = got
            if data is not None:
                out = output_file(job.out_dir, Path(entry["file"]).stem, ".rrd")
                with atomic_path(out) as tmp:
                    tmp.write_bytes(data)
        written[id(job)] = entry
        if progress:
            progress(entry)

    state = {"provenance": provenance(checkpoint)}  # hashed here, where the file is
    ray_map(record_returned, list(jobs), checkpoint, address, write, state=state)
    return [written[id(j)] for j in jobs]


def index_html(index: dict) -> str:
    """A page linking each recording with its events and the command that opens it."""
    rows = []
    for r in index["recordings"]:
        if r.get("error"):
            rows.append(
                f"<tr class='fail'><td>{html.escape(r['scene'])}</td><td>{html.escape(r['policy'])}</td>"
                f"<td colspan='4'>failed: {html.escape(r['error'])}</td></tr>"
            )
            continue
        evs = "<br>".join(
            f"{html.escape(e['metric'].replace('_', ' '))} frames {int(e['start'])}–{int(e['end'])}"
            + (f", agent {int(e['agent'])}" if e["agent"] >= 0 else "")
            for e in r["events"]
        )
        prog = r["metrics"].get("progress")
        rows.append(
            f"<tr><td>{html.escape(r['scene_id'])}</td><td>{html.escape(r['policy'])}</td>"
            f"<td><a href='{html.escape(r['file'])}'>{html.escape(r['file'])}</a><br>"
            f"<code>rerun {html.escape(r['file'])}</code></td>"
            f"<td>{int(r['frames'][0])}–{int(r['frames'][1])}</td>"
            f"<td>{'' if prog is None else f'{prog:.2f}'}</td><td>{evs or '—'}</td></tr>"
        )
    failed = sum(1 for r in index["recordings"] if r.get("error"))
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>spn-viz recordings</title><style>"
        "body{background:#111318;color:#e6e6e6;font:14px/1.45 system-ui,sans-serif;margin:24px}"
        "a{color:#8ab4ff}td,th{border-bottom:1px solid #2c2f38;padding:4px 10px;text-align:left;"
        "vertical-align:top}table{border-collapse:collapse}code{background:#1d2029;padding:1px 4px;"
        "font-size:12px}tr.fail td{color:#ff6b6b}th{color:#9aa0aa}</style></head><body>"
        f"<h1>spn-viz recordings</h1><p>{len(index['recordings'])} recordings, {failed} failed; "
        "open a file with <code>rerun FILE.rrd</code> (rerun-sdk's viewer).</p>"
        "<table><tr><th>scene</th><th>policy</th><th>file</th><th>frames</th><th>progress</th>"
        f"<th>events</th></tr>{''.join(rows)}</table></body></html>\n"
    )


def write_index(entries: list[dict], out_dir: str | Path) -> tuple[Path, Path]:
    """DIR/index.json and DIR/index.html, written atomically under a lock on the folder's
    index: the recordings an earlier or concurrent `record` into the same folder listed are
    kept (those whose file is still there and that this run did not redo), so two runs at
    once both end up listed."""
    import fcntl

    from core.fileio import atomic_path

    out_dir = Path(out_dir)
    with open(out_dir / ".index.lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        mine = {_key(e) for e in entries}
        kept = [
            e for e in _earlier(out_dir / "index.json")
            if _key(e) not in mine and e.get("file") and (out_dir / e["file"]).is_file()
        ]  # fmt: skip
        index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "recordings": kept + entries}
        with atomic_path(out_dir / "index.json") as tmp:
            tmp.write_text(json.dumps(index, indent=1) + "\n")
        with atomic_path(out_dir / "index.html") as tmp:
            tmp.write_text(index_html(index), encoding="utf-8")
    return out_dir / "index.json", out_dir / "index.html"


_RRD = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,200}\.rrd")


def _key(e: dict) -> tuple:
    return (e.get("file") or "", e.get("scene"), e.get("policy"), e.get("mode"))


def _earlier(path: Path) -> list[dict]:
    """The entries of an index this program wrote, checked as `index_html` reads them; a
    missing file has none, and a file that is not such an index is refused (it is not
    overwritten)."""
    from core.errors import SpnVizError
    from core.fileio import read_input_json
    from core.schema import Check

    if not (path.exists() or path.is_symlink()):
        return []
    idx = read_input_json(path, 256 * 2**20, "a recordings index")
    if not isinstance(idx, dict) or idx.get("format") != INDEX_FORMAT:
        raise SpnVizError(f"{path}: not an spn-viz recordings index; give another --out-dir")
    if idx.get("version") != INDEX_VERSION:
        return []  # an older layout of ours: written anew
    c = Check(str(path))
    out = []
    for i, e in enumerate(c.items(c.key(idx, "recordings", ""), "recordings", 10**6)):
        w = f"recordings[{i}]"
        c.obj(e, w)
        for k in ("scene", "policy", "mode"):
            c.text(c.key(e, k, w), f"{w}.{k}")
        if e.get("error") is not None:
            c.text(e["error"], f"{w}.error")
            continue  # a failed scene of an earlier run: not kept
        c.text(c.key(e, "scene_id", w), f"{w}.scene_id")
        c.text(c.key(e, "file", w), f"{w}.file", _RRD, "a recording in the folder")
        fr = c.items(c.key(e, "frames", w), f"{w}.frames", 2)
        if len(fr) != 2:
            c.fail(f"{w}.frames", "must be [first, last]")
        for j, v in enumerate(fr):
            c.integer(v, f"{w}.frames[{j}]", 0, 10**7)
        c.obj(c.key(e, "metrics", w), f"{w}.metrics")
        c.maybe_number(e["metrics"].get("progress"), f"{w}.metrics.progress")
        for j, ev in enumerate(c.items(c.key(e, "events", w), f"{w}.events", 10**5)):
            c.obj(ev, f"{w}.events[{j}]")
            c.text(c.key(ev, "metric", f"{w}.events[{j}]"), f"{w}.events[{j}].metric")
            for k in ("start", "end", "agent"):
                c.integer(c.key(ev, k, f"{w}.events[{j}]"), f"{w}.events[{j}].{k}", -1, 2**63 - 1)
        out.append(e)
    return out
