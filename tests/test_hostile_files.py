"""Hostile inputs, second round (issue: the report and the debugger run no one's script, no
read is unbounded, no file of someone else's is touched). A test per defect, through the
command line (one `error:` line, exit 1, within 10 s, nothing written) or in Chromium; the
inputs are built here, none committed."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from core.errors import SpnVizError
from core.evaluation import Job, aggregate, run_jobs
from core.results import Report
from spn_viz.cli import main
from tests.conftest import SHARED_DATA

ROOT = Path(__file__).resolve().parents[1]
needs_data = pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"no real data at {SHARED_DATA}")

# markup that runs script or injects an element if it reaches HTML unescaped
PAYLOADS = (
    '<img src=x onerror="window.__pwned=1" data-pwn>',
    "<script data-pwn>window.__pwned=1</script>",
    '<iframe data-pwn srcdoc="<script>parent.__pwned=1</script>"></iframe>',
    '"><svg data-pwn onload="window.__pwned=1">',
    "[x](javascript:window.__pwned=1) `x` **b** <b data-pwn>b</b>",
)


def _tree(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink() or not (p.is_file() or p.is_dir()):
            out[rel] = f"special {os.lstat(p).st_mode:o}"
        else:
            out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def refused(args: list[str], message: str, tmp: Path, capsys) -> str:
    """Run the CLI in this process: one `error:` line matching `message`, exit 1, < 10 s,
    nothing under `tmp` written or changed."""
    before = _tree(tmp)
    capsys.readouterr()
    t0 = time.time()
    code = main(args)
    took = time.time() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "unexpected" not in err[0], err[0]
    assert re.search(message, err[0]), (message, err[0])
    assert took < 10, took
    assert _tree(tmp) == before, "a bad input wrote or changed files"
    return err[0]


def refused_in_child(args: list[str], message: str, timeout: float = 30) -> str:
    """The CLI in a child process (an input that would hang or crash the process): one
    `error:` line matching `message` and exit 1, well within `timeout`."""
    t0 = time.time()
    r = subprocess.run(
        [sys.executable, "-c", "import sys; from spn_viz.cli import main; sys.exit(main(sys.argv[1:]))", *args],  # fmt: skip
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    err = r.stderr.strip().splitlines()
    assert r.returncode == 1, (r.returncode, err[-5:])
    assert len(err) == 1 and err[0].startswith("error: ") and "unexpected" not in err[0], err
    assert re.search(message, err[0]), (message, err[0])
    assert time.time() - t0 < timeout
    return err[0]


@pytest.fixture(scope="module")
def base_eval() -> dict:
    """A real eval JSON (log replay of two scenes) with a planner policy whose scenes carry
    events, as `spn-viz eval --json` writes it."""
    res, fail = run_jobs([Job(f"synth:{s}", "log", "closed_loop") for s in (0, 3)])
    rep = json.loads(aggregate(res, fail).dumps())
    entry = copy.deepcopy(rep["policies"]["log"])
    for sc in entry["scenes"]:
        sc["events"] = [
            {"metric": "estimated_contacts", "start": 20, "end": 24, "agent": 1,
             "severity": "error", "value": 1.0, "sdv_pose": None},
            {"metric": "close_calls", "start": 30, "end": 30, "agent": -1,
             "severity": "warning", "value": 0.4, "sdv_pose": None},
        ]  # fmt: skip
    rep["policies"]["mincostcc"] = entry
    rep.update(mode="closed_loop", scenes="synth:0,synth:3", checkpoint="pretrained",
               checkpoints={"pretrained": "pretrained"})  # fmt: skip
    return rep


def write_json(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj))
    return path


# --- 1. no script from a file runs ---------------------------------------------------------


def free_text_payload(rep: dict, payload: str) -> dict:
    """`rep` with `payload` in every free-text field a reader shows (the fields whose
    grammar is not restricted: URIs, files, the gate, error lines)."""
    rep = copy.deepcopy(rep)
    rep["scenes"] = payload
    rep["checkpoint"] = payload
    rep["checkpoints"] = {"pretrained": payload}
    for e in rep["policies"].values():
        for sc in e["scenes"]:
            sc["uri"] = payload
    rep["failed"] = [{"uri": payload, "policy": "mincost", "mode": "closed_loop", "error": payload}]
    rep["baseline"] = {
        "file": payload, "fail_on": payload,
        "rows": [{"policy": "mincostcc", "metric": "estimated_contacts", "rate": 1.0,
                  "baseline": 1.0, "ratio": 1.0, "limit": 1.1, "failed": False}],
    }  # fmt: skip
    return rep


def _elements(html_text: str) -> list[tuple[str, dict]]:
    from html.parser import HTMLParser

    found = []

    class P(HTMLParser):
        def handle_starttag(self, tag, attrs):
            found.append((tag, dict(attrs)))

    P().feed(html_text)
    return found


@pytest.mark.parametrize("payload", PAYLOADS)
def test_the_report_escapes_every_free_text_field(base_eval, payload, tmp_path):
    """Every free-text field of an eval JSON holding markup: the report's HTML has no
    element or attribute the payload made, and shows its text as written."""
    from spn_viz.report import render

    p = write_json(tmp_path / "e.json", free_text_payload(base_eval, payload))
    page = render(Report.read(p))
    for tag, attrs in _elements(page):
        assert "data-pwn" not in attrs and "onerror" not in attrs and "onload" not in attrs, tag
        assert tag not in ("iframe", "svg", "img"), tag
    import html

    assert html.escape(payload, quote=True) in page  # shown, as text


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r["policies"].__setitem__("<img src=x onerror=1>", r["policies"]["log"]),
         "unknown policy"),
        (lambda r: r["policies"]["mincostcc"]["scenes"][0]["events"][0].__setitem__("metric", "<script>x</script>"),
         r"metric: '<script>x</script>' is not one of"),
        (lambda r: r["policies"]["mincostcc"]["scenes"][0].__setitem__("family", "<b>x</b>"),
         "is not a scene family"),
        (lambda r: r["policies"]["mincostcc"]["scenes"][0].__setitem__("scene", "<iframe>"),
         "is not a scene id"),
        (lambda r: r["policies"]["mincostcc"]["scenes"][0]["events"][0].__setitem__("end", "<i>9</i>"),
         r"end: must be an integer"),
        (lambda r: r["policies"]["mincostcc"]["estimated_contacts"].__setitem__("count", "<script>"),
         r"count: must be an integer"),
        (lambda r: r["baseline"]["rows"][0].__setitem__("metric", "<img onerror=1>"),
         r"baseline\.rows\[0\]\.metric"),
        (lambda r: r["policies"].__setitem__("fixed:999999", r["policies"]["log"]),
         "there is no 999999"),
    ],
)  # fmt: skip
def test_names_with_markup_are_refused_at_the_edge(base_eval, edit, message, tmp_path, capsys):
    """Fields with a grammar (policies, metrics, families, scene ids, counts, frames) that
    hold anything else: `spn-viz report` refuses the file in one line naming the field."""
    rep = free_text_payload(base_eval, "plain")
    edit(rep)
    p = write_json(tmp_path / "e.json", rep)
    refused(["report", str(p), "--out", str(tmp_path / "r.html")], message, tmp_path, capsys)


# --- 2. a pickle that would crash the process ------------------------------------------------


@needs_data
@pytest.mark.parametrize("where", ["dict key", "set item"])
def test_a_deeply_nested_pickle_is_refused_not_a_crash(where, tmp_path):
    """A 1 MB pickle holding a 10^6-deep tuple as a dict key or in a set (hashing it recurses
    in C: SIGSEGV) is refused before unpickling, in one line."""
    n = 10**6
    deep = b")" + b"\x85" * n  # EMPTY_TUPLE, then TUPLE1 n times
    body = b"}" + deep + b"K\x01s" if where == "dict key" else b"\x8f(" + deep + b"\x90"
    p = tmp_path / "deep.pkl"
    p.write_bytes(b"\x80\x04" + body + b".")
    assert p.stat().st_size > n
    refused_in_child(["scenes", "inspect", f"scenarionet:{p}"], "nested more than 100 deep")


# --- 3. no read is unbounded, no open blocks -------------------------------------------------


def _fifo(tmp: Path, name: str) -> Path:
    p = tmp / name
    os.mkfifo(p)
    return p


def _zero_link(tmp: Path, name: str) -> Path:
    p = tmp / name
    p.symlink_to("/dev/zero")
    return p


SPECIAL = {"FIFO": (_fifo, "is a FIFO"), "link to /dev/zero": (_zero_link, "character device")}


@pytest.mark.parametrize("kind", sorted(SPECIAL))
@pytest.mark.parametrize(
    "position",
    ["report", "serve --eval", "eval --baseline", "checkpoint", "scene log", "pickle",
     "eval --scenes --jobs 2", "model info"],
)  # fmt: skip
def test_special_files_in_every_input_position(kind, position, tmp_path, base_eval):
    """A FIFO, or a link to /dev/zero, where a file is read: refused in one line at once
    (before: a FIFO hung forever, /dev/zero grew past 9 GB)."""
    make, message = SPECIAL[kind]
    if position == "scene log":
        f = make(tmp_path, "s.mcap")
        args = ["scenes", "inspect", str(f)]
    elif position == "pickle":
        f = make(tmp_path, "s.pkl")
        args = ["scenes", "inspect", f"scenarionet:{f}"]
    elif position == "report":
        args = ["report", str(make(tmp_path, "e.json")), "--out", str(tmp_path / "r.html")]
    elif position == "serve --eval":
        args = ["serve", "--eval", str(make(tmp_path, "e.json")), "--port", "8890"]
    elif position == "eval --baseline":
        args = ["eval", "--scenes", "synth:1", "--baseline", str(make(tmp_path, "b.json"))]
    elif position == "checkpoint":
        args = [
            "record",
            "--scene",
            "synth:1",
            "--checkpoint",
            str(make(tmp_path, "c.safetensors")),
        ]
    elif position == "model info":
        args = ["model", "info", "--checkpoint", str(make(tmp_path, "c.safetensors"))]
    else:  # the first of the scenes is read before the workers start
        f = make(tmp_path, "s.mcap")
        args = ["eval", "--scenes", f"{f},synth:1", "--jobs", "2"]
    refused_in_child(args, message)


def test_a_file_in_a_scene_folder_that_is_a_fifo_fails_alone(tmp_path):
    """`record --scenes` with a FIFO among the scenes and two workers: the FIFO's run is
    reported failed in one line, the others are recorded, and the command ends."""
    from core.scene_log import write_scene
    from tests.hostile import small_scene

    good = write_scene(small_scene(), tmp_path / "good.mcap")
    fifo = _fifo(tmp_path, "fifo.mcap")
    out = tmp_path / "rec"
    r = subprocess.run(
        [sys.executable, "-c", "import sys; from spn_viz.cli import main; sys.exit(main(sys.argv[1:]))",
         "record", "--scenes", f"{good},{fifo}", "--out-dir", str(out), "--jobs", "2"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    index = json.loads((out / "index.json").read_text())["recordings"]
    errors = {Path(e["scene"]).name: e["error"] for e in index}
    assert errors["good.mcap"] is None and "is a FIFO" in errors["fifo.mcap"], errors
    assert r.returncode != 0  # a failed scene fails the command, after the rest is written


@needs_data
@pytest.mark.parametrize("which", ["zarray", "av2 map"])
def test_real_data_files_linked_to_dev_zero(which, tmp_path):
    """An L5Kit `.zarray` or an AV2 map JSON that is a symlink to /dev/zero (a size check
    that follows the link sees 0 bytes): refused as a character device."""
    from tests import hostile as H

    if which == "zarray":
        root = H.copy_sample(H.L5, tmp_path)
        z = root / "frames" / ".zarray"
        z.unlink()
        z.symlink_to("/dev/zero")
        uri = f"l5kit:{root}"
    else:
        root = H.copy_sample(H.AV2_F, tmp_path)
        (m,) = root.glob("log_map_archive_*.json")
        m.unlink()
        m.symlink_to("/dev/zero")
        uri = f"av2:{root}"
    refused_in_child(["scenes", "inspect", uri], "character device")


def test_one_way_to_open_a_users_file(tmp_path):
    """`open_input`: a regular file (links resolved) within its bound; a directory, a FIFO,
    a device, a missing file and one over the bound are each refused in one line."""
    from core.fileio import read_input

    f = tmp_path / "f"
    f.write_bytes(b"x" * 100)
    (tmp_path / "link").symlink_to(f)
    assert read_input(tmp_path / "link", 100) == b"x" * 100
    for path, message in [
        (tmp_path, "is a directory"),
        (_fifo(tmp_path, "p"), "is a FIFO"),
        (Path("/dev/null"), "is a character device"),
        (tmp_path / "nope", "no such file"),
        (f, "100 bytes, more than the limit of 99"),
        (tmp_path / ("x" * 300), "cannot read|no such file"),
    ]:
        with pytest.raises(SpnVizError, match=message):
            read_input(path, 99 if path == f else 10**6)


# --- 4. limits before decoding -----------------------------------------------------------------


def test_numpy_ndarray_is_never_called_from_a_pickle(tmp_path, capsys):
    """35 bytes calling numpy.ndarray((2**28,), 'O') directly (before: a 2 GB object array
    and counting): refused by name, at once, in a small process."""
    body = b"\x80\x04cnumpy\nndarray\n(J\x00\x00\x00\x10\x85X\x01\x00\x00\x00OtR."
    p = tmp_path / "nd.pkl"
    p.write_bytes(body)
    assert len(body) < 40
    refused(["scenes", "inspect", f"scenarionet:{p}"], "refusing to call numpy.ndarray",
            tmp_path, capsys)  # fmt: skip


def test_large_object_arrays_are_refused_quickly(tmp_path, capsys):
    """A pickle of a 12-million-element object array: refused within seconds."""
    import pickle

    p = tmp_path / "obj.pkl"
    with open(p, "wb") as f:
        pickle.dump(np.full(12_000_000, None, object), f, protocol=4)
    refused(["scenes", "inspect", f"scenarionet:{p}"], "opcodes|elements", tmp_path, capsys)


def test_builtins_from_a_pickle_take_scalars_or_containers_only():
    """`str` of a shared list would expand it (billion laughs by repr): refused."""
    import io
    import pickle

    from core.real.safe_pickle import RestrictedUnpickler

    shared: list = []
    for _ in range(30):  # 30 levels of doubling shared lists: 2**30 items when expanded
        shared = [shared, shared]

    class Str:
        def __reduce__(self):
            return (str, (shared,))

    ops = pickle.dumps(Str(), protocol=4)
    assert len(ops) < 1000
    with pytest.raises(pickle.UnpicklingError, match="refusing str"):
        RestrictedUnpickler(io.BytesIO(ops)).load()


@needs_data
def test_an_av2_map_whose_lanes_would_resample_beyond_the_limit(tmp_path, capsys):
    """60,000 lanes with 5 km boundaries (a small JSON that resampled at 1 m is 9 GB): the
    points are counted before resampling and the map refused."""
    from tests import hostile as H

    root = H.copy_sample(H.AV2_F, tmp_path)
    (m,) = root.glob("log_map_archive_*.json")
    lanes = {
        str(i): {"id": i, "left_lane_boundary": [{"x": 0.0, "y": float(i)}, {"x": 5000.0, "y": float(i)}],
                 "right_lane_boundary": [{"x": 0.0, "y": i + 0.5}, {"x": 5000.0, "y": i + 0.5}],
                 "successors": []}
        for i in range(60_000)
    }  # fmt: skip
    m.write_text(json.dumps({"lane_segments": lanes}))
    refused(["scenes", "inspect", f"av2:{root}"], "resample to more than", tmp_path, capsys)


@needs_data
@pytest.mark.parametrize("kind", ["parquet", "feather"])
def test_compressed_tables_are_bounded_before_decoding(kind, tmp_path, capsys):
    """A zstd parquet or feather of 20 M rows (a few hundred KB): refused from its metadata,
    before it is decompressed."""
    import pyarrow as pa

    from tests import hostile as H

    t = pa.table({"x": np.zeros(20_000_000)})
    if kind == "parquet":
        import pyarrow.parquet as pq

        root = H.copy_sample(H.AV2_F, tmp_path)
        (f,) = root.glob("scenario_*.parquet")
        pq.write_table(t, f, compression="zstd")
        uri = f"av2:{root}"
    else:
        import pyarrow.feather as pf

        root = H.copy_sample(H.AV2_S, tmp_path)
        f = root / "annotations.feather"
        pf.write_feather(t, f, compression="zstd")
        uri = f"av2:{root}"
    del t
    assert f.stat().st_size < 5 * 2**20
    refused(["scenes", "inspect", uri], "20000000 rows", tmp_path, capsys)


def test_feather_extent_reads_rows_and_decoded_bytes_from_metadata(tmp_path):
    import pyarrow as pa
    import pyarrow.feather as pf

    from core.real.av2 import feather_extent

    for comp in ("zstd", "lz4", "uncompressed"):
        t = pa.table({"a": np.arange(10_000, dtype=np.int64), "b": np.ones(10_000)})
        pf.write_feather(t, tmp_path / "t.feather", compression=comp)
        rows, size = feather_extent((tmp_path / "t.feather").read_bytes())
        assert rows == 10_000 and 160_000 <= size <= 160_000 + 64, (comp, size)


def test_rates_and_tests_of_huge_counts_take_constant_time():
    """A study or eval claiming 10^10 events: the interval and the p-value at once (before:
    a list of count + 1 terms, 5 GB)."""
    from core.metrics import poisson_ci
    from core.study import rate_p_value

    t0 = time.time()
    lo, hi = poisson_ci(10**10)
    p = rate_p_value(10**10, 1.0, 10**10, 1.0)
    assert time.time() - t0 < 5
    assert lo < 10**10 < hi and hi - lo < 10**6 and p == pytest.approx(1.0)
    # and the exact values where they are known (Garwood)
    assert poisson_ci(0)[1] == pytest.approx(3.6889, abs=1e-4)
    assert poisson_ci(10) == pytest.approx((4.7954, 18.3904), abs=1e-4)


# --- 5. ranges ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, message",
    [
        (["scenes", "generate", "--seeds", "0..100000000", "--out", "{t}/g"], "more than 100000"),
        (["train", "--scenes", "synth:0..100000000", "--out", "{t}/r"], "more than 20000"),
        (["train", "--dagger-scenes", "synth:0..100000000", "--dagger", "pretrained", "--out", "{t}/r"],
         "more than 20000"),
        (["train", "--scenes", "synth:0..10", "--dagger-scenes", "synth:0..20", "--dagger",
          "pretrained", "--out", "{t}/r"], r"synth:0..20: not among the training scenes"),
        (["train", "--dagger-scenes", "synth:0..5?family=parked_truck", "--dagger", "pretrained",
          "--out", "{t}/r"], "give --family-scenes parked_truck:A..B holding 0..5"),
        (["train", "--dagger-scenes", "synth:0..5?fam=x", "--dagger", "pretrained", "--out",
          "{t}/r"], r"expected synth:A..B\?family=NAME"),
        (["study", "ablations", "--train-scenes", "synth:0..100000000", "--out", "{t}/s",
          "--docs", "{t}/d"], "more than 20000"),
        (["study", "scaling", "--eval-scenes", "synth:0..100000000", "--out", "{t}/s",
          "--docs", "{t}/d"], "more than 20000"),
    ],
)  # fmt: skip
def test_ranges_are_bounded(args, message, tmp_path, capsys):
    refused([a.format(t=tmp_path) for a in args], message, tmp_path, capsys)


def test_serve_a_folder_of_many_scene_logs_loads_none_until_chosen(tmp_path, monkeypatch):
    """`serve --scenes-dir` with 2,000 scene logs: it serves after loading one (the first),
    not all 2,000 (before: not serving after 90 s with 10,000)."""
    import core.sources
    import spn_viz.debugger
    from core.scene_log import write_scene
    from tests.hostile import small_scene

    one = write_scene(small_scene(), tmp_path / "one.mcap")
    d = tmp_path / "many"
    d.mkdir()
    for i in range(2000):
        (d / f"s{i:04d}.mcap").symlink_to(one)
    loads, served = [], {}
    real = core.sources.load_scene
    monkeypatch.setattr(core.sources, "load_scene", lambda u: loads.append(u) or real(u))
    monkeypatch.setattr(spn_viz.debugger, "serve", lambda scenes, *a, **k: served.update(scenes))
    t0 = time.time()
    assert main(["serve", "--scenes-dir", str(d)]) == 0
    assert time.time() - t0 < 10
    assert len(served) == 2000 and len(loads) == 1, (len(served), len(loads))


# --- 6. nobody else's files ----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["FIFO", "link to /dev/null"])
def test_outputs_never_replace_special_files(kind, tmp_path, capsys):
    """`scenes export --out X` where X is a FIFO or a link to /dev/null (as root, /dev/null
    itself would have been replaced by a regular file): refused, X untouched."""
    x = tmp_path / "null"
    if kind == "FIFO":
        os.mkfifo(x)
        message = "is a FIFO"
    else:
        x.symlink_to("/dev/null")
        message = "is a character device"
    refused(["scenes", "export", "synth:1", "--out", str(x)], message, tmp_path, capsys)
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    for cmd in (["record", "--scene", "synth:1", "--out", str(x)],
                ["eval", "--scenes", "synth:1", "--json", str(x)]):  # fmt: skip
        refused(cmd, message, tmp_path, capsys)


def test_the_sweep_takes_only_our_own_temporary_files(tmp_path):
    """Stale-looking files of the old pattern, another user's marked file and a marked
    link are kept; only our own marked, old, plain temporary file goes."""
    from core.fileio import STALE_TMP_S, atomic_path

    old = time.time() - STALE_TMP_S - 60
    ours = tmp_path / ".s.json.spn-viz-abcdefgh.tmp"
    theirs = [tmp_path / ".budget.2023_Q4x.tmp", tmp_path / ".notes.12345678.tmp"]
    link = tmp_path / ".l.json.spn-viz-zyxwvuts.tmp"
    for p in (ours, *theirs):
        p.write_text("mine")
        os.utime(p, (old, old))
    link.symlink_to(theirs[0])
    with atomic_path(tmp_path / "s.json") as tmp:
        tmp.write_text("{}")
    assert not ours.exists() and all(p.exists() for p in theirs) and link.is_symlink()


def test_train_refuses_a_folder_of_someone_elses_files(tmp_path, capsys):
    """`train --out` a folder holding a user's last.json (no checkpoint of ours beside it):
    refused before anything is written; the file keeps its content."""
    d = tmp_path / "mine"
    d.mkdir()
    (d / "last.json").write_text('{"my": "notes"}')
    (d / "dagger_states.npz").write_text("not ours either")
    refused(["train", "--out", str(d), "--epochs", "1"], "not a training run's folder",
            tmp_path, capsys)  # fmt: skip
    (d / "last.json").unlink()
    refused(["train", "--out", str(d), "--epochs", "1"], "dagger_states.npz is not",
            tmp_path, capsys)  # fmt: skip


def test_a_study_never_overwrites_a_file_that_is_not_its_result(tmp_path):
    from core.study import _read_result

    (tmp_path / "log.json").write_text('{"mine": 1}')
    with pytest.raises(SpnVizError, match="not a study result of spn-viz"):
        _read_result(tmp_path / "log.json", {"log": True})
    # a result of ours whose figures were edited: refused, naming the field
    (tmp_path / "log.json").write_text(json.dumps({"key": {"log": True}, "log": {"miles": "x"}}))
    with pytest.raises(SpnVizError, match=r"log\.miles: must be a number"):
        _read_result(tmp_path / "log.json", {"log": True}, ("log",))


def test_two_records_into_one_folder_are_both_listed(tmp_path):
    """`write_index` holds the folder's lock while it reads, merges and writes: a second
    writer waits for the first, and the index lists both runs' recordings."""
    import fcntl

    from spn_viz.batch import write_index

    def entry(name):
        (tmp_path / f"{name}.rrd").write_bytes(b"rrd")
        return {"scene": f"synth:{name}", "policy": "mincostcc", "mode": "closed_loop",
                "scene_id": name, "family": "x", "file": f"{name}.rrd", "bytes": 3,
                "frames": [10, 20], "events": [], "metrics": {"progress": 1.0}, "error": None}  # fmt: skip

    write_index([entry("a")], tmp_path)
    with open(tmp_path / ".index.lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another record is writing the index
        t = threading.Thread(target=write_index, args=([entry("b")], tmp_path))
        t.start()
        time.sleep(0.5)
        assert t.is_alive()  # it waits for the lock
    t.join(10)
    files = [r["file"] for r in json.loads((tmp_path / "index.json").read_text())["recordings"]]
    assert files == ["a.rrd", "b.rrd"]
    assert "a.rrd" in (tmp_path / "index.html").read_text()
    # an index that is not ours is never overwritten
    (tmp_path / "index.json").write_text('{"my": "index"}')
    with pytest.raises(SpnVizError, match="not an spn-viz recordings index"):
        write_index([entry("c")], tmp_path)


# --- 7. the gate ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda b: b["policies"]["mincostcc"].__setitem__("miles", float("nan")), r"miles: must be a finite"),
        (lambda b: b["policies"]["mincostcc"]["estimated_contacts"].__setitem__("per_1k_miles", float("inf")),
         "per_1k_miles: must be a finite"),
        (lambda b: b["policies"]["mincostcc"]["passiveness"]["ci95"].__setitem__(0, float("nan")),
         r"ci95\[0\]"),
        (lambda b: b["policies"]["mincostcc"].__setitem__("miles", 0.0), "drove no miles|over no miles"),
        (lambda b: b.__setitem__("policies", {"fixed:3": b["policies"]["log"]}), "shares no policy"),
    ],
)  # fmt: skip
def test_a_nonsense_baseline_fails_before_the_evaluation(
    base_eval, edit, message, tmp_path, capsys
):
    b = copy.deepcopy(base_eval)
    edit(b)
    p = tmp_path / "b.json"
    p.write_text(json.dumps(b))  # NaN and Infinity as Python writes them
    args = ["eval", "--scenes", "synth:1", "--policies", "mincostcc", "--baseline", str(p),
            "--json", str(tmp_path / "out.json")]  # fmt: skip
    refused(args, message, tmp_path, capsys)


@pytest.mark.parametrize(
    "gate, message",
    [
        ("estimated_contacts>１.５", "ASCII digits"),
        ("estimated_contacts>١٫٥", "ASCII digits"),
        ("estimated_contacts>1_0", "ASCII digits"),
        ("estimated_contacts>nan", "ASCII digits"),
    ],
)
def test_fail_on_reads_ascii_ratios_only(base_eval, gate, message, tmp_path, capsys):
    p = write_json(tmp_path / "b.json", base_eval)
    args = ["eval", "--scenes", "synth:1", "--baseline", str(p), "--fail-on", gate]
    refused(args, message, tmp_path, capsys)


def test_fail_on_without_a_baseline_is_an_error(tmp_path, capsys):
    refused(["eval", "--scenes", "synth:1", "--fail-on", "estimated_contacts>1.5"],
            "only with --baseline", tmp_path, capsys)  # fmt: skip


# --- 8. every malformed file gets its own line -----------------------------------------------------


def _deep_json(n: int) -> str:
    return "[" * n + "]" * n


MALFORMED = {
    "policy entry a list": (lambda r: r["policies"].__setitem__("mincostcc", []), r"policies\['mincostcc'\]: must be an object"),
    "scene without events": (lambda r: r["policies"]["mincostcc"]["scenes"][0].pop("events"), r"scenes\[0\]\.events: missing"),
    "event start soon": (lambda r: r["policies"]["mincostcc"]["scenes"][0]["events"][0].__setitem__("start", "soon"), r"start: must be an integer, not a string"),
    "miles a string": (lambda r: r["policies"]["mincostcc"].__setitem__("miles", "12"), r"miles: must be a number, not a string"),
    "miles 4000 digits": (lambda r: r["policies"]["mincostcc"].__setitem__("miles", 10**3999), r"miles: must be a number in"),
    "agent a string": (lambda r: r["policies"]["mincostcc"]["scenes"][0]["events"][0].__setitem__("agent", "7"), r"agent: must be an integer"),
    "unknown mode": (lambda r: r["policies"]["mincostcc"]["scenes"][0].__setitem__("mode", "warp"), r"mode: 'warp' is not one of"),
    "unknown policy": (lambda r: r["policies"].__setitem__("bogus", r["policies"]["log"]), "unknown policy 'bogus'"),
    "ci95 of one number": (lambda r: r["policies"]["mincostcc"]["close_calls"].__setitem__("ci95", [1.0]), "ci95: must be two numbers"),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(MALFORMED))
@pytest.mark.parametrize("where", ["report", "baseline", "serve --eval"])
def test_a_malformed_eval_json_names_its_field(base_eval, name, where, tmp_path, capsys):
    """Each malformed field, wherever the file is read: one line naming the field, before
    any work (with --baseline the evaluation never starts, so nothing is half done)."""
    edit, message = MALFORMED[name]
    rep = copy.deepcopy(base_eval)
    edit(rep)
    p = tmp_path / "e.json"
    p.write_text(json.dumps(rep))
    args = {
        "report": ["report", str(p), "--out", str(tmp_path / "r.html")],
        "baseline": ["eval", "--scenes", "synth:1", "--policies", "mincostcc", "--baseline", str(p),
                     "--json", str(tmp_path / "o.json")],
        "serve --eval": ["serve", "--eval", str(p), "--port", "8891"],
    }[where]  # fmt: skip
    refused(args, message, tmp_path, capsys)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda t: (t / "deep.json").write_text(_deep_json(100_000)) and t / "deep.json", "nested too deep"),
        (lambda t: (t / "bin.json").write_bytes(b"\xff\xfe\x00garbage") and t / "bin.json", "not an eval JSON"),
        (lambda t: t / ("x" * 300 + ".json"), "File name too long|no such file"),
    ],
)  # fmt: skip
def test_unreadable_eval_jsons(make, message, tmp_path, capsys):
    p = make(tmp_path)
    refused(["report", str(p), "--out", str(tmp_path / "r.html")], message, tmp_path, capsys)


def _checkpoint_with(meta_edit, tmp: Path) -> Path:
    from safetensors.torch import save_file

    from core.checkpoint import PRETRAINED, read_checkpoint

    ts, meta = read_checkpoint(PRETRAINED)
    meta_s = meta_edit(meta)
    p = tmp / "c.safetensors"
    save_file(
        ts, str(p), metadata={"spn_viz": meta_s if isinstance(meta_s, str) else json.dumps(meta_s)}
    )
    return p


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: [m], "spn_viz metadata is not an object"),
        (lambda m: _deep_json(100_000), "nested too deep"),
        (lambda m: {**m, "history": {"-1": 1}}, "history: must be a list"),
        (lambda m: {**m, "epoch": "3"}, "epoch: must be an integer"),
        (lambda m: {**m, "config": [1, 2]}, "config: must be an object"),
        (lambda m: {**m, "trained_on": "synth\x1b[2J"}, "trained_on: holds control characters"),
    ],
)  # fmt: skip
def test_checkpoint_metadata_is_checked_field_by_field(edit, message, tmp_path, capsys):
    p = _checkpoint_with(edit, tmp_path)
    refused(["model", "info", "--checkpoint", str(p)], message, tmp_path, capsys)


def test_a_dagger_file_without_its_arrays(tmp_path):
    from core.training import read_states

    np.savez(tmp_path / "d.npz", seed=np.zeros(3, np.int64))
    with pytest.raises(SpnVizError, match=r"not a DAgger states file \(no frame, sdv, speeds\)"):
        read_states(tmp_path / "d.npz")
    np.savez(tmp_path / "d.npz", seed=np.zeros(3, np.int64), frame=np.zeros(2, np.int64),
             sdv=np.zeros((3, 5)), speeds=np.zeros((3, 4)))  # fmt: skip
    with pytest.raises(SpnVizError, match="do not agree"):
        read_states(tmp_path / "d.npz")
    np.savez(tmp_path / "d.npz", seed=np.zeros(3), frame=np.zeros(3, np.int64),
             sdv=np.zeros((3, 5)), speeds=np.zeros((3, 4)))  # fmt: skip
    with pytest.raises(SpnVizError, match="seed is float64, not integer"):
        read_states(tmp_path / "d.npz")
    np.savez(tmp_path / "d.npz", seed=np.zeros(3, np.int64), frame=np.zeros(3, np.int64),
             sdv=np.zeros((3, 5)), speeds=np.zeros((3, 4)), family=np.array([0, 1, 99]))  # fmt: skip
    with pytest.raises(SpnVizError, match="family column is not 3 codes of 0..8"):
        read_states(tmp_path / "d.npz")
    base = dict(seed=np.zeros(3, np.int64), frame=np.zeros(3, np.int64), sdv=np.zeros((3, 5)),
                speeds=np.zeros((3, 4)))  # fmt: skip
    np.savez(tmp_path / "d.npz", **base, family=np.array([0, -1, 0]), uri=np.array(["", "", ""]))
    with pytest.raises(SpnVizError, match=r"family column .* \(-1 where a state names a real"):
        read_states(tmp_path / "d.npz")  # -1 without a real scene's uri
    np.savez(tmp_path / "d.npz", **base, family=np.array([0, 0, 0]), uri=np.array([1, 2, 3]))
    with pytest.raises(SpnVizError, match="uri is int64, not text"):
        read_states(tmp_path / "d.npz")
    np.savez(tmp_path / "d.npz", **base, family=np.array([0, -1, 0]),
             uri=np.array(["", "x" * 5000, ""]))  # fmt: skip
    with pytest.raises(SpnVizError, match="uri holds text over 4096 chars"):
        read_states(tmp_path / "d.npz")


# --- 9. the debugger's server ----------------------------------------------------------------------


def test_serve_eval_refuses_an_event_its_model_cannot_run(base_eval, tmp_path, capsys):
    rep = copy.deepcopy(base_eval)
    rep["policies"]["fixed:40"] = rep["policies"].pop("mincostcc")
    p = write_json(tmp_path / "e.json", rep)
    refused(["serve", "--eval", str(p), "--port", "8892"], "there is no 40", tmp_path, capsys)


def test_an_eval_of_a_scene_log_naming_any_source_reads_back(tmp_path):
    """A scene log whose source is free text (markup, capitals, spaces): the eval JSON's
    family is a word the reader accepts, so the file `spn-viz eval` wrote is read back."""
    from core.scene_log import write_scene
    from tests.hostile import small_scene

    s = small_scene().replace(source="My <b>Source</b> v2", id="odd-scene")
    log = write_scene(s, tmp_path / "odd.mcap")
    res, fail = run_jobs([Job(str(log), "log", "closed_loop")])
    assert not fail
    p = tmp_path / "e.json"
    aggregate(res, fail).write(p)
    (sc,) = Report.read(p).policies["log"].scenes
    assert sc.family == "my_b_source_b_v2"


def test_an_eval_whose_sdv_never_moves_reads_back(tmp_path):
    """Log replay of a scene whose SDV stands still: no miles, so its rates are NaN as
    `rate` writes them; the file is read back and the report renders it."""
    import dataclasses

    from core.scene_log import write_scene
    from spn_viz.report import render
    from tests.hostile import small_scene

    s = small_scene()
    sdv = dataclasses.replace(
        s.sdv, xy=np.broadcast_to(s.sdv.xy[:, :1], s.sdv.xy.shape).copy(),
        velocity=np.zeros_like(s.sdv.velocity),
    )  # fmt: skip
    log = write_scene(s.replace(sdv=sdv), tmp_path / "still.mcap")
    res, fail = run_jobs([Job(str(log), "log", "closed_loop")])
    p = tmp_path / "e.json"
    aggregate(res, fail).write(p)
    rep = Report.read(p)
    assert rep.policies["log"].miles == 0
    assert "log" in render(rep)


def test_the_gate_fails_a_policy_that_drove_no_miles(base_eval):
    """An evaluation whose policy never moved has no rates (NaN): the gate says so as a
    regression, never a pass on NaN."""
    from core.analysis import compare, parse_gate

    new = copy.deepcopy(base_eval)
    e = new["policies"]["mincostcc"]
    e["miles"] = 0.0
    for m in (
        "estimated_contacts",
        "close_calls",
        "discomfort_brakes",
        "passiveness",
        "aggressiveness",
        "red_light_violations",
    ):
        e[m] = {"count": 0, "per_1k_miles": float("nan"), "ci95": [float("nan")] * 2}
    rows, fails = compare(
        Report.from_json(new), Report.from_json(base_eval), parse_gate("estimated_contacts>1.5")
    )
    assert any("mincostcc drove no miles" in f for f in fails)
    assert all(r.policy != "mincostcc" for r in rows)
