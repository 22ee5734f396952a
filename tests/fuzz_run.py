"""Seeded mutations of a scene .mcap, a ScenarioNet pickle, an eval JSON and a checkpoint's
metadata, each read as a user's file would be. Run as a child process by test_fuzz.py
(`python -m tests.fuzz_run OUT.json SEED N_MCAP N_PICKLE [N_EVAL N_META]`) so its peak
memory is its own; writes one JSON report.

Eval JSONs are mutated field by field (markup, wrong types, NaN, huge and negative numbers,
deep nesting, missing keys) and go where such a file goes: the report, the Triage tab's text,
the gate as a baseline; every string that reaches a sink is checked for markup the file put
there. Checkpoint metadata likewise, into `model info`'s text and a recording's provenance.

Per case: the mutation, the time it took, and the outcome: `equal` (loaded, and equal to
the original), `valid` (loaded a different scene that passes validate()), `error` (the
project's SceneError), or `crash: TYPE: message` (anything else, or over 10 s).
"""

from __future__ import annotations

import json
import resource
import signal
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType

from core import SceneError, load_scene
from core.scene_log import read_scene, write_scene
from tests import hostile as H
from tests.test_synth import _arrays

CASE_LIMIT_S = 10


def _peak_rss_mb() -> float:
    """This process's own peak resident memory (MB): Linux's VmHWM, which an exec starts
    afresh. (`ru_maxrss` keeps, across the exec, the parent's size when it forked: a child
    of a 1 GB pytest process reads 1 GB before it has done anything.)"""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Hang(Exception):
    pass


def _alarm(*_):
    raise Hang(f"over {CASE_LIMIT_S} s")


def same(a, b) -> bool:
    if (a.id, a.dt, a.source) != (b.id, b.dt, b.source):
        return False
    x, y = _arrays(a), _arrays(b)
    return all(x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes() for k in x)


def data_section_end(data: bytes) -> int:
    """Where the summary starts: every byte before it is covered by a CRC; after it nothing
    the reader uses."""
    (summary_start,) = struct.unpack("<Q", data[-8 - 20 : -8 - 12])
    return summary_start or len(data)


def chunk_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each top-level chunk record."""
    spans, pos = [], 8
    end = data_section_end(data)
    while pos < end:
        op = data[pos]
        (length,) = struct.unpack("<Q", data[pos + 1 : pos + 9])
        if op == 0x06:
            spans.append((pos, pos + 9 + length))
        pos += 9 + length
    return spans


BYTE_KINDS = ("flip", "flips", "overwrite", "truncate", "insert", "delete")
MCAP_KINDS = (*BYTE_KINDS, "dup_chunk", "swap_chunks")


def mutate(data: bytes, rng: np.random.Generator, kinds=MCAP_KINDS) -> tuple[str, bytes, int]:
    """(kind, mutated bytes, first original offset the mutation touches)."""
    n = len(data)
    kind = str(rng.choice(kinds))
    b = bytearray(data)
    if kind in ("flip", "flips"):
        pos = rng.integers(0, n, 1 if kind == "flip" else int(rng.integers(2, 9)))
        for p in pos:
            b[p] ^= 1 << int(rng.integers(8))
        return kind, bytes(b), int(pos.min())
    if kind == "overwrite":
        p, k = int(rng.integers(0, n)), int(rng.integers(1, 17))
        b[p : p + k] = rng.integers(0, 256, min(k, n - p), dtype=np.uint8).tobytes()
        return kind, bytes(b), p
    if kind == "truncate":
        p = int(rng.integers(0, n))
        return kind, data[:p], p
    if kind == "insert":
        p = int(rng.integers(0, n + 1))
        return (
            kind,
            data[:p]
            + rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
            + data[p:],
            p,
        )
    if kind == "delete":
        p = int(rng.integers(0, n))
        return kind, data[:p] + data[p + int(rng.integers(1, 33)) :], p
    spans = chunk_spans(data)
    if kind == "dup_chunk":
        a, e = spans[int(rng.integers(len(spans)))]
        return kind, data[:e] + data[a:e] + data[e:], e
    i, j = sorted(rng.choice(len(spans), 2, replace=False))
    (a0, a1), (b0, b1) = spans[i], spans[j]
    return kind, data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:], a0


def run_case(fn) -> tuple[str, object]:
    signal.alarm(CASE_LIMIT_S)
    try:
        return "ok", fn()
    except SceneError:
        return "error", None
    except Exception as e:  # noqa: BLE001 - the fuzz records anything that is not ours
        return f"crash: {type(e).__name__}: {str(e)[:200]}", None
    finally:
        signal.alarm(0)


PAYLOAD = '<img src=x onerror="window.__pwned=1" data-pwn>'
VALUES = (PAYLOAD, "soon", "", [], {}, [[[[[]]]]], True, None, float("nan"), float("inf"),
          -1, 10**30, 10**400, 1.5, "fixed:99", "\x1b[2J")  # fmt: skip


def _paths(x, at=()):
    """Every path into a JSON value (keys and indices), the value's own first."""
    yield at
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, (*at, k))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, (*at, i))


def mutate_json(obj, rng: np.random.Generator):
    """(kind, the JSON text of obj with one field replaced, deleted, nested deep or given
    markup)."""
    import copy

    obj = copy.deepcopy(obj)
    paths = [p for p in _paths(obj) if p]
    path = paths[int(rng.integers(len(paths)))]
    parent = obj
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    kind = str(rng.choice(["value", "value", "delete", "deep", "key markup"]))
    if kind == "value":
        parent[last] = VALUES[int(rng.integers(len(VALUES)))]
    elif kind == "delete":
        del parent[last]
    elif kind == "deep":  # written as text: nesting that deep does not encode
        inner, parent[last] = json.dumps(parent[last]), "__DEEP__"
        n = int(rng.integers(50, 100_000))
        return kind, json.dumps(obj).replace('"__DEEP__"', "[" * n + inner + "]" * n, 1)
    elif isinstance(parent, dict):
        parent[PAYLOAD] = parent.pop(last)
    else:
        parent[last] = PAYLOAD
    return kind, json.dumps(obj)


def _markup_in_html(page: str) -> list[str]:
    from html.parser import HTMLParser

    bad = []

    class P(HTMLParser):
        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            if "data-pwn" in a or any(k.startswith("on") for k in a) or tag in ("img", "iframe"):
                bad.append(tag)

    P().feed(page)
    return bad


def eval_sinks(path: Path, base: dict) -> str:
    """Read a (mutated) eval JSON as each reader does; "error" (refused in one line) or
    "valid" (read, and every sink holds only text)."""
    from core.analysis import compare, parse_gate
    from core.errors import SpnVizError
    from core.results import Report
    from spn_viz.debugger import TriagePanel, triage_events
    from spn_viz.report import render

    try:
        rep = Report.read(path)
    except SpnVizError as e:
        assert "\n" not in str(e)
        return "error"
    bad = _markup_in_html(render(rep))
    assert not bad, f"the report holds markup from the file: {bad}"
    for k, e in enumerate(triage_events(rep)[:50]):
        md = TriagePanel.detail(e)
        assert "<" not in md and ">" not in md, md
        TriagePanel.label(k, e)
    try:
        compare(Report.from_json(base), rep, parse_gate("estimated_contacts>1.1,passiveness>1.5"))
    except SpnVizError:
        pass  # a baseline sharing no policy, or with no miles: said in one line
    return "valid"


def meta_sinks(path: Path) -> str:
    """A checkpoint with (mutated) metadata into `model info` and a recording's provenance."""
    import contextlib
    import io

    from core.checkpoint import provenance
    from core.errors import SpnVizError
    from spn_viz.cli import main as cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli(["model", "info", "--checkpoint", str(path)])
    lines = err.getvalue().strip().splitlines()
    if code != 0:
        assert code == 1 and len(lines) == 1 and lines[0].startswith("error: "), lines
        assert "unexpected" not in lines[0], lines
        return "error"
    assert all(c.isprintable() for line in out.getvalue().splitlines() for c in line)
    try:
        prov = provenance(path)
    except SpnVizError:
        return "error"
    assert all(isinstance(v, str) for v in prov.values())
    return "valid"


def run_json_case(fn) -> tuple[str, object]:
    signal.alarm(CASE_LIMIT_S)
    try:
        return fn(), None
    except AssertionError as e:
        return f"crash: sink: {str(e)[:200]}", None
    except Exception as e:  # noqa: BLE001 - the fuzz records anything that is not ours
        return f"crash: {type(e).__name__}: {str(e)[:200]}", None
    finally:
        signal.alarm(0)


def small_eval(tmp: Path) -> dict:
    """An eval JSON of log replay over a small scene log, its planner policy given events
    at every metric (what the report and Triage show)."""
    import copy

    from core.evaluation import Job, aggregate, run_jobs
    from core.metrics import EVENT_METRICS

    log = write_scene(H.small_scene(frames=40, agents=6), tmp / "eval-scene.mcap")
    res, fail = run_jobs([Job(str(log), "log", "closed_loop")])
    rep = json.loads(aggregate(res, fail).dumps())
    entry = copy.deepcopy(rep["policies"]["log"])
    entry["scenes"][0]["events"] = [
        {"metric": m, "start": 12 + i, "end": 14 + i, "agent": i - 1, "severity": "warning",
         "value": 0.5, "sdv_pose": None}
        for i, m in enumerate(EVENT_METRICS)
    ]  # fmt: skip
    rep["policies"]["mincostcc"] = entry
    rep.update(mode="closed_loop", scenes=str(log), checkpoint="pretrained")
    return rep


def main(out: str, seed: int, n_mcap: int, n_pickle: int, n_eval: int = 0, n_meta: int = 0) -> None:
    signal.signal(signal.SIGALRM, _alarm)
    rng = np.random.default_rng(seed)
    tmp = Path(tempfile.mkdtemp(prefix="spn-viz-fuzz-"))
    orig = H.small_scene(frames=40, agents=6)
    src = write_scene(orig, tmp / "src.mcap")
    sources = {
        "zstd": H.rewrite(src, tmp / "zstd.mcap", lambda t, d: d, CompressionType.ZSTD, 4096),
        "none": H.rewrite(src, tmp / "none.mcap", lambda t, d: d, CompressionType.NONE, 4096),
    }
    cases = []
    for k in range(n_mcap):
        variant = "zstd" if k % 2 == 0 else "none"
        data = sources[variant].read_bytes()
        kind, bad, first = mutate(data, rng)
        p = tmp / "case.mcap"
        p.write_bytes(bad)
        t0 = time.time()
        outcome, s = run_case(lambda p=p: read_scene(p))
        if outcome == "ok":
            outcome = "equal" if same(s, orig) else "valid" if s.validate() else "invalid"
        cases.append(
            {
                "input": "mcap",
                "variant": variant,
                "kind": kind,
                "intact": first >= data_section_end(data),
                "outcome": outcome,
                "seconds": time.time() - t0,
            }
        )
    if n_pickle:
        d = H.scenarionet_dict()
        keep = list(d["tracks"])[:8]
        if d["metadata"]["sdc_id"] not in keep:
            keep.append(d["metadata"]["sdc_id"])
        d["tracks"] = {k: d["tracks"][k] for k in keep}
        d["map_features"] = dict(list(d["map_features"].items())[:20])
        base = H.write_pickle(d, tmp / "base.pkl").read_bytes()
        ref = load_scene(f"scenarionet:{tmp / 'base.pkl'}")
        for _ in range(n_pickle):
            kind, bad, _first = mutate(base, rng, BYTE_KINDS)
            p = tmp / "case.pkl"
            p.write_bytes(bad)
            t0 = time.time()
            outcome, s = run_case(lambda p=p: load_scene(f"scenarionet:{p}"))
            if outcome == "ok":
                outcome = "equal" if same(s, ref) else "valid" if s.validate() else "invalid"
            cases.append(
                {"input": "pickle", "kind": kind, "outcome": outcome, "seconds": time.time() - t0}
            )
    if n_eval:
        base = small_eval(tmp)
        for _ in range(n_eval):
            kind, text = mutate_json(base, rng)
            p = tmp / "case.json"
            p.write_text(text)
            t0 = time.time()
            outcome, _ = run_json_case(lambda p=p: eval_sinks(p, base))
            cases.append(
                {"input": "eval", "kind": kind, "outcome": outcome, "seconds": time.time() - t0}
            )
    if n_meta:
        from safetensors.torch import save_file

        from core.checkpoint import PRETRAINED, read_checkpoint

        ts, meta = read_checkpoint(PRETRAINED)
        for _ in range(n_meta):
            kind, text = mutate_json(meta, rng)
            p = tmp / "case.safetensors"
            save_file(ts, str(p), metadata={"spn_viz": text})
            t0 = time.time()
            outcome, _ = run_json_case(lambda p=p: meta_sinks(p))
            cases.append(
                {"input": "meta", "kind": kind, "outcome": outcome, "seconds": time.time() - t0}
            )
    report = {
        "cases": cases,
        "maxrss_mb": _peak_rss_mb(),
    }
    Path(out).write_text(json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1], *map(int, sys.argv[2:]))
