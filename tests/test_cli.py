"""The spn-viz command line: outputs, and one-line errors without tracebacks."""

import json
import re
import subprocess
import sys

import pytest

from core.errors import SpnVizError
from spn_viz.cli import main

INSPECT_KEYS = {
    "id",
    "source",
    "num_frames",
    "dt",
    "duration_s",
    "num_agents",
    "agent_kinds",
    "sdv_path_length_m",
    "sdv_max_speed_mps",
    "map_polylines",
    "traffic_lights",
}


def test_inspect_json_is_one_object_with_the_keys(capsys):
    assert main(["scenes", "inspect", "synth:0", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    info = json.loads(out[0])
    assert INSPECT_KEYS <= set(info)
    assert info["source"] == "synth" and info["dt"] == 0.1
    assert info["num_agents"] == sum(info["agent_kinds"].values())
    assert info["traffic_lights"] == 4  # seed 0: the signalised intersection
    assert info["map_polylines"]["lane_center"] > 0


def test_inspect_figures_match_the_scene(capsys):
    from tests.conftest import scene

    s = scene(5)
    main(["scenes", "inspect", "synth:5", "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["num_frames"] == s.num_frames and info["num_agents"] == s.agents.num_objects
    assert info["duration_s"] == pytest.approx((s.num_frames - 1) * 0.1)
    assert info["sdv_max_speed_mps"] == pytest.approx(s.sdv.speed.max(), abs=1e-3)


def test_export_then_inspect_the_file(tmp_path, capsys):
    out = tmp_path / "a.mcap"
    assert main(["scenes", "export", "synth:2", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["scenes", "inspect", str(out), "--json"]) == 0
    from_file = json.loads(capsys.readouterr().out)
    main(["scenes", "inspect", "synth:2", "--json"])
    direct = json.loads(capsys.readouterr().out)
    assert from_file == direct


def test_generate_writes_one_file_per_seed(tmp_path, capsys):
    assert (
        main(
            ["scenes", "generate", "--seeds", "3..6", "--family", "cut_in", "--out", str(tmp_path)]
        )
        == 0
    )
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [f"synth-{i:06d}-cut_in.mcap" for i in (3, 4, 5)]


def test_families_lists_the_eight_of_the_cycle_then_those_by_name(capsys):
    assert main(["scenes", "families"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == [str(i) for i in range(8)] + ["-"]
    assert lines[-1].split()[1] == "parking_lot"


@pytest.mark.parametrize(
    "args, message",
    [
        (["scenes", "inspect", "/no/such/file.mcap"], "error: /no/such/file.mcap: no such file"),
        (["scenes", "inspect", "bogus:1"], "error: bogus:1: unknown scene source 'bogus'"),
        (["scenes", "inspect", "synth:x"], "error: synth:x: the seed must be ASCII digits"),
        (
            ["scenes", "generate", "--seeds", "5..2", "--out", "/tmp/x"],
            "error: --seeds 5..2: need 0 <= A < B",
        ),
        (
            ["scenes", "generate", "--seeds", "1..2", "--family", "nope", "--out", "/tmp/x"],
            "error: --family nope",
        ),
    ],
)
def test_bad_input_is_one_line_on_stderr(capsys, args, message):
    assert main(args) == 1
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), cap.err
    assert "Traceback" not in cap.err


def test_not_mcap_file_via_console_script(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x00" * 100)
    r = subprocess.run(
        [sys.executable, "-m", "spn_viz.cli", "scenes", "inspect", str(bad)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1
    assert r.stderr.strip() == f"error: {bad}: not an MCAP file (bad magic bytes)"


def test_debug_shows_the_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "spn_viz.cli", "--debug", "scenes", "inspect", "nope:1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_the_help_says_how_to_see_a_traceback(capsys):
    assert main(["--help"]) == 0
    assert "add --debug anywhere" in " ".join(capsys.readouterr().out.split())


def test_eval_json_layout(tmp_path, capsys):
    out = tmp_path / "eval.json"
    args = [
        "eval",
        "--scenes",
        "synth:200000..200002",
        "--policies",
        "mincost,fixed:3,log",
        "--json",
        str(out),
        "--per-family",
        "--report",
        str(tmp_path / "report.html"),
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "estimated contacts" in printed and "fixed:3" in printed
    assert "family" in printed and "signalised_intersection" in printed
    out_lines = printed.splitlines()
    at = next(i for i, ln in enumerate(out_lines) if ln == "signalised_intersection")
    assert re.search(r"\d+ \(\d+\)", out_lines[at + 1])  # its rates with counts, under it
    rep = json.loads(out.read_text())
    assert rep["format"] == "spn-viz-eval" and rep["version"] == 4
    assert rep["miles"] > 0 and set(rep["policies"]) == {"mincost", "fixed:3", "log"}
    for entry in rep["policies"].values():
        assert entry["miles"] > 0
        for k in (
            "estimated_contacts",
            "close_calls",
            "discomfort_brakes",
            "passiveness",
            "aggressiveness",
            "red_light_violations",
        ):
            r = entry[k]
            assert (
                set(r) == {"count", "per_1k_miles", "ci95"}
                and r["ci95"][0] <= r["per_1k_miles"] <= r["ci95"][1]
            )
        assert "sdv_min_ade_3s" in entry and "agent_min_ade_3s" in entry
        # every scene's result, and the totals add up from them
        assert [sc["uri"] for sc in entry["scenes"]] == [f"synth:{s}" for s in (200000, 200001)]
        assert sum(sc["miles"] for sc in entry["scenes"]) == pytest.approx(entry["miles"])
        for k in ("estimated_contacts", "passiveness"):
            n = sum(ev["metric"] == k for sc in entry["scenes"] for ev in sc["events"])
            assert n == entry[k]["count"]
        for sc in entry["scenes"]:
            assert sc["family"] in entry["families"] and sc["scene"].startswith("synth-")
            for ev in sc["events"]:
                keys = {"metric", "start", "end", "agent", "severity", "value", "sdv_pose",
                        "agent_kind", "where", "sdv_speed"}  # fmt: skip
                assert set(ev) == keys and len(ev["sdv_pose"]) == 3
                assert (ev["agent_kind"] == "none") == (ev["agent"] < 0)
                assert ev["where"] in ("none", "ahead", "side", "behind") and ev["sdv_speed"] >= 0
                assert 10 <= ev["start"] <= ev["end"]  # scene frames
    assert rep["policies"]["log"]["estimated_contacts"]["count"] == 0
    from core.results import Report

    typed = Report.read(out)  # the file as read is the file as written
    assert json.loads(typed.dumps()) == rep
    for v in (1, 2):  # an older layout: one line that says so and what to do
        (tmp_path / "old.json").write_text(json.dumps(dict(rep, version=v)))
        with pytest.raises(SpnVizError, match=f"version {v} \\(an older spn-viz's\\).*rerun"):
            Report.read(tmp_path / "old.json")
    (tmp_path / "foreign.json").write_text("{}")
    with pytest.raises(SpnVizError, match="not an spn-viz eval JSON"):
        Report.read(tmp_path / "foreign.json")
    # the report: one file that opens offline, with a debugger command per worst event
    page = (tmp_path / "report.html").read_text()
    assert "<script src=" not in page and "<link" not in page  # nothing fetched: offline
    assert "Plotly.newPlot" in page and "Table 1" in page and "Rates per family" in page
    from spn_viz.report import debugger_command, worst_events

    worst = worst_events(typed)
    assert worst and all(w.policy != "log" for w in worst)
    for w in worst:
        cmd = debugger_command(w, typed)
        assert cmd.startswith(f"spn-viz serve --scene {w.uri} --frame {w.event.start}")
        assert cmd in page
    assert main(["report", str(out), "--out", str(tmp_path / "again.html")]) == 0
    assert main(["report", str(tmp_path / "old.json"), "--out", str(tmp_path / "x.html")]) == 1
    assert (
        "version 2 (an older spn-viz's)" in capsys.readouterr().err
        and not (tmp_path / "x.html").exists()
    )


def test_eval_takes_a_seed_range_of_one_family(tmp_path, capsys):
    """`synth:A..B?family=F`, the range a training run's `--family-scenes F:A..B` names."""
    import json

    out = tmp_path / "eval.json"
    spec = "synth:2000000..2000002?family=parked_truck"
    assert main(["eval", "--scenes", spec, "--policies", "log", "--json", str(out)]) == 0
    ids = [s["scene"] for s in json.loads(out.read_text())["policies"]["log"]["scenes"]]
    assert ids == ["synth-2000000-parked_truck", "synth-2000001-parked_truck"], ids
    capsys.readouterr()
    assert main(["eval", "--scenes", "synth:0..2?family=nope", "--policies", "log"]) == 1
    err = capsys.readouterr().err
    assert "synth:0?family=nope: unknown family" in err and "Traceback" not in err


def test_dagger_scenes_name_training_scenes_of_the_cycle_and_of_families():
    from spn_viz.cli import _dagger_scenes

    named = (("parked_truck", 2000000, 2000300),)
    got = _dagger_scenes("synth:0..3, synth:2000010..2000012?family=parked_truck", (0, 800), named)
    assert got == [(0, None), (1, None), (2, None), (2000010, "parked_truck"),
                   (2000011, "parked_truck")]  # fmt: skip


def test_eval_rejects_bad_policy_and_mode(capsys):
    assert main(["eval", "--scenes", "synth:0..1", "--policies", "maxprob"]) == 1
    assert "unknown policy 'maxprob'" in capsys.readouterr().err
    assert main(["eval", "--scenes", "synth:0..1", "--mode", "fast"]) == 1
    assert "--mode fast: unknown mode" in capsys.readouterr().err


def test_eval_regression_gate(tmp_path, capsys):
    """A baseline of the same run passes; one with half the rate of a metric fails with one
    line per regressed metric and exit 3; the comparison is kept in the JSON."""
    base = tmp_path / "base.json"
    args = ["eval", "--scenes", "synth:300000..300008", "--policies", "log"]
    assert main([*args, "--json", str(base)]) == 0
    rep = json.loads(base.read_text())
    seen = [k for k, r in rep["policies"]["log"].items() if isinstance(r, dict) and r.get("count")]
    assert "close_calls" in seen  # log replay has close calls in these scenes
    capsys.readouterr()
    same = [*args, "--baseline", str(base), "--fail-on", "close_calls>1.1,estimated_contacts>1.1"]
    assert main([*same, "--json", str(tmp_path / "same.json")]) == 0
    assert "1.00x (limit 1.1x) ok" in capsys.readouterr().out
    kept = json.loads((tmp_path / "same.json").read_text())["baseline"]
    assert {r["metric"] for r in kept["rows"]} == {"close_calls", "estimated_contacts"}
    better = json.loads(base.read_text())
    better["policies"]["log"]["close_calls"]["per_1k_miles"] /= 2
    (tmp_path / "better.json").write_text(json.dumps(better))
    worse = [*args, "--baseline", str(tmp_path / "better.json"), "--fail-on", "close_calls>1.5"]
    assert main(worse) == 3
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("regression")]
    assert (
        len(err) == 1
        and err[0].startswith("regression: log close calls")
        and "2.00x > 1.5x" in err[0]
    )
    assert main([*args, "--baseline", str(base), "--fail-on", "speed>2"]) == 1
    assert "want METRIC>RATIO" in capsys.readouterr().err


def test_record_many_scenes_with_an_index_and_partial_results(tmp_path, capsys):
    """`record --scenes` for a user's CI: one .rrd per scene, index.json and index.html; a
    scene that fails is listed with its error, the others are written, exit code 4."""
    bad = tmp_path / "missing.mcap"
    out = tmp_path / "recs"
    args = ["record", "--scenes", f"synth:300003,{bad},synth:300004", "--out-dir", str(out)]
    assert main([*args, "--jobs", "2", "--policy", "mincost"]) == 4
    assert "1 of 3 scenes failed" in capsys.readouterr().err
    index = json.loads((out / "index.json").read_text())
    assert index["format"] == "spn-viz-recordings" and index["version"] == 3
    recs = index["recordings"]
    assert [r["scene"] for r in recs] == ["synth:300003", str(bad), "synth:300004"]
    assert recs[1]["error"].startswith(str(bad)) and recs[1]["file"] is None
    page = (out / "index.html").read_text()
    for r in (recs[0], recs[2]):
        assert r["error"] is None and (out / r["file"]).stat().st_size > 10_000
        assert r["policy"] == "mincost" and r["frames"][0] == 10
        assert {"miles", "progress"} <= set(r["metrics"])
        assert f"href='{r['file']}'" in page
    assert "failed: " in page
    assert main(["record", "--scene", "synth:1", "--scenes", "synth:0..2"]) == 1
    assert "one of the two" in capsys.readouterr().err


def test_ray_executor_gives_the_process_executors_json(tmp_path, capsys):
    """`eval --executor ray` (a local Ray started by the command) writes the same JSON as
    `--jobs 2`; a scene that fails on a worker is marked failed, the rest are kept, with
    either executor."""
    pytest.importorskip("ray", reason="the ray extra is not installed (CI installs it)")
    scenes = "synth:300005,synth:300006"
    common = ["eval", "--scenes", scenes, "--policies", "mincostcc,log"]
    assert main([*common, "--jobs", "2", "--json", str(tmp_path / "p.json")]) == 0
    assert main([*common, "--executor", "ray", "--json", str(tmp_path / "r.json")]) == 0
    p, r = (json.loads((tmp_path / f).read_text()) for f in ("p.json", "r.json"))
    assert p == r and p["failed"] == []
    capsys.readouterr()
    bad = tmp_path / "gone.mcap"
    args = ["eval", "--scenes", f"synth:300005,{bad}", "--policies", "log", "--executor", "ray"]
    assert main([*args, "--json", str(tmp_path / "f.json")]) == 4
    f = json.loads((tmp_path / "f.json").read_text())
    assert [x["uri"] for x in f["failed"]] == [str(bad)] and "no such file" in f["failed"][0][
        "error"
    ]
    assert [s["uri"] for s in f["policies"]["log"]["scenes"]] == ["synth:300005"]
    out = capsys.readouterr()
    assert f"failed: log {bad}" in out.out and "1 of 2 runs failed" in out.err
    args[-1] = "processes"
    assert main([*args, "--json", str(tmp_path / "g.json")]) == 4
    assert json.loads((tmp_path / "g.json").read_text()) == f


def test_ray_executor_records_and_studies_as_the_process_executor(tmp_path):
    """`record --scenes --executor ray` writes the same recordings' index as `--jobs 2`
    (each recording sent back and written here), and a study's closed loop on Ray gives the
    same totals as on a process pool."""
    pytest.importorskip("ray", reason="the ray extra is not installed (CI installs it)")
    from core.study import Recipe, _closed_loop

    args = ["record", "--scenes", "synth:300005,synth:300006", "--policy", "mincostcc"]
    assert main([*args, "--jobs", "2", "--out-dir", str(tmp_path / "p")]) == 0
    assert main([*args, "--executor", "ray", "--out-dir", str(tmp_path / "r")]) == 0
    p, r = (json.loads((tmp_path / d / "index.json").read_text()) for d in ("p", "r"))

    def same(entries):  # a recording's size varies by a few bytes from run to run (its ids)
        return [{k: v for k, v in e.items() if k != "bytes"} for e in entries]

    assert same(p["recordings"]) == same(r["recordings"]) and len(p["recordings"]) == 2
    for e in r["recordings"]:
        assert (tmp_path / "r" / e["file"]).stat().st_size == e["bytes"] > 0
    assert not list((tmp_path / "r").glob(".*tmp"))
    recipe = Recipe(eval_scenes=(300005, 300007))
    on_pool = _closed_loop(None, ["mincost", "log"], recipe, 2)
    on_ray = _closed_loop(None, ["mincost", "log"], recipe, 2, "ray")
    assert on_pool == on_ray and set(on_ray) == {"mincost", "log"}
    one = ["record", "--scene", "synth:300005", "--out", str(tmp_path / "one.rrd")]
    assert main([*one, "--executor", "ray"]) == 1  # --executor only with --scenes


def test_eval_compares_checkpoints_on_the_same_scenes(tmp_path, capsys):
    import shutil

    from core.checkpoint import PRETRAINED

    twin = tmp_path / "twin.safetensors"
    shutil.copy(PRETRAINED, twin)
    args = ["eval", "--scenes", "synth:300002..300004", "--policies", "mincostcc,log"]
    args += [
        "--checkpoint",
        "pretrained",
        "--checkpoint",
        str(twin),
        "--json",
        str(tmp_path / "c.json"),
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "pretrained/mincostcc" in printed and "twin/mincostcc" in printed
    rep = json.loads((tmp_path / "c.json").read_text())
    assert set(rep["policies"]) == {"pretrained/mincostcc", "twin/mincostcc", "log"}
    assert rep["checkpoints"] == {"pretrained": "pretrained", "twin": str(twin)}
    a, b = rep["policies"]["pretrained/mincostcc"], rep["policies"]["twin/mincostcc"]
    assert a["scenes"] == b["scenes"]  # the same weights: the same runs
    from core.results import Event, Located, Report
    from spn_viz.report import debugger_command

    ev = Located(Event("close_calls", 40, 41, -1, 0.5), "twin/mincostcc", "synth:1", "synth-1",
                 "cut_in", "closed_loop")  # fmt: skip
    assert debugger_command(ev, Report.read(tmp_path / "c.json")).endswith(
        f"--policy mincostcc --checkpoint {twin}"
    )


def test_model_export_drops_the_optimizer_state(tmp_path, capsys):
    """A training checkpoint (weights + optimizer state in one file) exported for shipping:
    the same weights and metadata, no optimizer tensors, a fraction of the size; a wrong
    suffix or the shipped checkpoint is refused in one line."""
    import torch
    from safetensors import safe_open

    from core.checkpoint import OPTIMIZER_PREFIX, load_model, save_checkpoint
    from core.model import SafePathNet, get_config

    model = SafePathNet(get_config("small"))
    opt = torch.optim.Adam(model.parameters())
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()  # the optimizer now has state to save
    src = save_checkpoint(tmp_path / "last.safetensors", model, {"epoch": 2}, optimizer=opt)
    out = tmp_path / "ship" / "w.safetensors"
    assert main(["model", "export", str(src), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    with safe_open(out, "pt") as f:
        assert not any(k.startswith(OPTIMIZER_PREFIX) for k in f.keys())
    assert out.stat().st_size < 0.5 * src.stat().st_size
    a, meta = load_model(out)
    b, _ = load_model(src)
    assert meta["epoch"] == 2 and "optimizer" not in meta
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    assert main(["model", "export", str(src), "--out", str(tmp_path / "w.pt")]) == 1
    assert main(["model", "export", "pretrained", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("error:") for e in err)


def test_model_blend_interpolates_two_fine_tunes_and_refuses_a_mismatch(tmp_path, capsys):
    """`spn-viz model blend A B --weight W`: every float tensor (1 - W) * A + W * B (W = 0
    is A, 1 is B), the metadata A's with both named; two configs, other input features, a
    weight outside [0, 1] or a wrong suffix are refused in one line and nothing is written."""
    from dataclasses import replace

    import torch

    from core.checkpoint import load_model, save_checkpoint
    from core.model import SafePathNet, get_config

    torch.manual_seed(0)
    feats = {"max_agents": 32, "route_lights": True}
    a = save_checkpoint(tmp_path / "a.safetensors", SafePathNet(get_config("small")),
                        {"trained_on": "A", "features": feats})  # fmt: skip
    b = save_checkpoint(tmp_path / "b.safetensors", SafePathNet(get_config("small")),
                        {"trained_on": "B", "features": feats})  # fmt: skip
    ma, mb = load_model(a)[0].state_dict(), load_model(b)[0].state_dict()
    for w in (0.0, 0.3, 1.0):
        out = tmp_path / f"w{w}.safetensors"
        assert main(["model", "blend", str(a), str(b), "--weight", str(w), "--out", str(out)]) == 0
        model, meta = load_model(out)
        for k, v in model.state_dict().items():
            want = ma[k] if w == 0 else mb[k] if w == 1 else ma[k] + w * (mb[k] - ma[k])
            torch.testing.assert_close(v, want, rtol=0, atol=1e-6, msg=k)
        assert meta["trained_on"] == "A" and meta["blend"]["b_trained_on"] == "B"
        assert meta["blend"]["weight"] == w and meta["blend"]["b"] == str(b)
    assert any(not torch.equal(ma[k], mb[k]) for k in ma)  # two models, not one twice
    fewer = replace(get_config("small"), name="small-n5", num_plans=5)
    other = save_checkpoint(tmp_path / "o.safetensors", SafePathNet(fewer), {"features": feats})
    unlit = save_checkpoint(tmp_path / "f.safetensors", SafePathNet(get_config("small")),
                            {"features": {**feats, "route_lights": False}})  # fmt: skip
    capsys.readouterr()
    before = sorted(tmp_path.iterdir())
    bad = tmp_path / "bad.safetensors"
    for args in ([str(a), str(other)], [str(a), str(unlit)], [str(a), str(b), "--weight", "1.5"],
                 [str(a), str(b), "--weight", "nan"]):  # fmt: skip
        assert main(["model", "blend", *args, "--out", str(bad)]) == 1
    assert main(["model", "blend", str(a), str(b), "--out", str(tmp_path / "x.pt")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(e.startswith("error:") for e in err), err
    assert "does not match" in err[0] and "route_lights" in err[1] and "[0, 1]" in err[2]
    assert sorted(tmp_path.iterdir()) == before


def test_an_unknown_file_or_folder_says_which_forms_are_known(tmp_path, capsys):
    from spn_viz.cli import main

    junk = tmp_path / "notes.txt"
    junk.write_text("hello")
    empty = tmp_path / "folder"
    empty.mkdir()
    for path, what in (
        (junk, "not a scene file spn-viz knows"),
        (empty, "a folder of no scene format"),
    ):
        assert main(["scenes", "inspect", str(path)]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {path}: {what}") and "Traceback" not in err
        assert "ScenarioNet pickle (.pkl)" in err and "Argoverse 2" in err and "L5Kit" in err
        assert len(err.splitlines()) == 1


def _commands(group, path=()):
    """Every command path of the CLI, groups included (typer's own click, duck-typed)."""
    yield path
    if hasattr(group, "list_commands"):
        ctx = group.context_class(group)
        for name in group.list_commands(ctx):
            yield from _commands(group.get_command(ctx, name), (*path, name))


@pytest.mark.parametrize("width", [80, 120])
def test_every_help_reads_whole_at_80_and_120_columns(width):
    """`spn-viz --help` and each command's: no line beyond the terminal's width, no short
    help cut off with "...", no value placeholder on a flag (`<bool>`), and the seed ranges
    say that B is excluded."""
    from typer.main import get_command
    from typer.testing import CliRunner

    from spn_viz.cli import app

    root = get_command(app)
    runner = CliRunner()
    seen = 0
    for path in _commands(root):
        r = runner.invoke(app, [*path, "--help"], env={"COLUMNS": str(width)}, terminal_width=width)
        assert r.exit_code == 0, (path, r.output)
        lines = r.output.splitlines()
        assert all(len(line) <= width for line in lines), (path, max(lines, key=len))
        cut = [ln for ln in lines if ln.rstrip().endswith("...") and "Usage:" not in ln]
        assert not cut, (path, cut)
        assert "<bool>" not in r.output and "…" not in r.output, (path, r.output)
        if "A..B" in r.output:
            assert "excluded" in r.output or "B-1" in r.output, (path, r.output)
        seen += 1
    assert seen >= 16


def test_demo_takes_a_port_and_prints_its_url_once():
    """`spn-viz demo --port P`: one line naming the URL (viser's own banner kept out)."""
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "spn_viz.cli", "demo", "--port", "8897"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        t0 = time.time()
        line = proc.stdout.readline()
        assert time.time() - t0 < 120
        assert line.strip().startswith("spn-viz debugger: http://127.0.0.1:88"), line
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    assert "viser" not in out and "Websocket" not in out and "http" not in out, out


def test_train_dagger_real_rolls_out_the_real_scenes_beside_the_synthetic(tmp_path):
    """`spn-viz train --dagger-real`: the round's states file holds the real scene's states
    (named by its URI) beside the synthetic ones', and the run trains on both."""
    from core.checkpoint import read_metadata
    from core.scene_log import write_scene
    from core.synth import generate
    from core.training import read_states, real_key

    log = tmp_path / "log.mcap"
    write_scene(generate(3), log)
    out = tmp_path / "run"
    args = ["train", "--scenes", "synth:0..1", "--val-scenes", "synth:100000..100001",
            "--epochs", "1", "--dagger", "pretrained", "--dagger-scenes", "synth:0..1",
            "--real-scene", str(log), "--real-repeat", "2", "--dagger-real", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    st = read_states(out / "dagger_states.npz")
    real = st["uri"] == real_key(str(log))
    assert real.any() and (~real).any() and (st["seed"][~real] == 0).all()
    # each synthetic state gives one sample at most: more than those, the real ones are in
    assert read_metadata(out / "last.safetensors")["dagger_samples"] > (~real).sum()


def test_train_bystanders_is_recorded_and_a_bad_probability_is_one_line(tmp_path, capsys):
    """`spn-viz train --bystanders P`: the checkpoint keeps the augmentation (only the
    bystanders: no warp, clutter or noise without --realism); a probability out of [0, 1]
    is refused in one line before anything runs."""
    from core.checkpoint import read_metadata

    out = tmp_path / "run"
    base = ["train", "--scenes", "synth:0..1", "--val-scenes", "synth:100000..100001",
            "--epochs", "1", "--out", str(out)]  # fmt: skip
    assert main([*base, "--bystanders", "1.5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --bystanders 1.5: a probability, in [0, 1]"]
    assert not out.exists()
    assert main([*base, "--bystanders", "0.5"]) == 0
    realism = read_metadata(out / "last.safetensors")["train"]["realism"]
    assert realism["bystander_probability"] == 0.5
    assert realism["warp_probability"] == realism["clutter_probability"] == 0.0
