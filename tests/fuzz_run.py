"""Seeded mutations of a scene .mcap and of a ScenarioNet pickle, each read as a user's file
would be. Run as a child process by test_fuzz.py (`python -m tests.fuzz_run OUT.json SEED
N_MCAP N_PICKLE`) so its peak memory is its own; writes one JSON report.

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


def main(out: str, seed: int, n_mcap: int, n_pickle: int) -> None:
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
    report = {
        "cases": cases,
        "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    Path(out).write_text(json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
