"""Fuzzing the readers of users' files: 600 seeded mutations of a scene .mcap (byte flips,
overwrites, truncations, insertions, deletions, duplicated and swapped chunks; zstd and
uncompressed), 250 of a ScenarioNet pickle, 200 of an eval JSON (into the report, the
Triage tab's text and the gate) and 60 of a checkpoint's metadata (into `model info` and a
recording's provenance), run in a child process (tests/fuzz_run.py) so its peak memory is
measured alone. Every string from an eval JSON or metadata that reaches a sink must be
text there (no markup of the file's in the report's HTML or the Triage markdown, no control
characters on the terminal); a refused file is one line. Every case must load a scene equal to the original
when the bytes it depends on are intact, else load a scene that passes validate() (pickles:
a flipped float is still a float) or raise SceneError; none may take 10 s, and the child
must stay under 1 GB."""

import collections
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import SHARED_DATA

N_MCAP, N_PICKLE, N_EVAL, N_META, SEED = 600, 250, 200, 60, 20261214
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("fuzz") / "report.json"
    n_pickle = N_PICKLE if SHARED_DATA.is_dir() else 0
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tests.fuzz_run",
            str(out),
            str(SEED),
            str(N_MCAP),
            str(n_pickle),
            str(N_EVAL),
            str(N_META),
        ],  # fmt: skip
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(out.read_text())


def test_no_case_crashes_hangs_or_loads_a_changed_scene(report):
    cases = report["cases"]
    crashes = [c for c in cases if c["outcome"].startswith("crash")]
    assert not crashes, crashes[:5]
    assert max(c["seconds"] for c in cases) < 10
    mcap = [c for c in cases if c["input"] == "mcap"]
    assert len(mcap) == N_MCAP and {c["variant"] for c in mcap} == {"zstd", "none"}
    kinds = collections.Counter(c["kind"] for c in mcap)
    assert {"flip", "truncate", "dup_chunk", "swap_chunks", "insert", "delete"} <= set(kinds)
    for c in mcap:
        if c["intact"]:
            assert c["outcome"] == "equal", c  # only the summary was touched
        else:
            assert c["outcome"] in ("equal", "error"), c  # never a silently changed scene
    assert sum(c["outcome"] == "error" for c in mcap) > N_MCAP // 2


@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"no real data at {SHARED_DATA}")
def test_pickle_mutations_load_valid_scenes_or_fail_cleanly(report):
    pk = [c for c in report["cases"] if c["input"] == "pickle"]
    assert len(pk) == N_PICKLE
    assert {c["outcome"] for c in pk} <= {"equal", "valid", "error"}
    assert sum(c["outcome"] == "error" for c in pk) > 0


@pytest.mark.parametrize("kind", ["eval", "meta"])
def test_json_mutations_are_refused_in_one_line_or_reach_sinks_as_text(report, kind):
    """Each mutated eval JSON / checkpoint metadata is refused in one line or read, and then
    every sink it reaches holds its strings as text (a sink check failing is a crash)."""
    cs = [c for c in report["cases"] if c["input"] == kind]
    assert len(cs) == (N_EVAL if kind == "eval" else N_META)
    assert {c["outcome"] for c in cs} <= {"valid", "error"}, [
        c for c in cs if c["outcome"] not in ("valid", "error")
    ][:5]
    assert (
        sum(c["outcome"] == "valid" for c in cs) > 0
        and sum(c["outcome"] == "error" for c in cs) > 0
    )
    assert {"value", "delete", "deep", "key markup"} <= {c["kind"] for c in cs}


def test_the_fuzz_stays_under_one_gigabyte(report):
    assert report["maxrss_mb"] < 1024, report["maxrss_mb"]
