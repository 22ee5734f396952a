"""The evaluation's sections beyond Table 1: the α sweep (which policies form one, which α is
best at a given progress), expert use per run and policy, and the report's sections for
them, on eval JSONs built here."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from core.analysis import sweeps
from core.evaluation import Job, aggregate, run_jobs
from core.metrics import EVENT_METRICS
from core.results import Event, PolicyResult, Rate, Report, SceneResult


def _entry(contacts: int, progress: float, miles: float = 10.0, scenes=()) -> PolicyResult:
    rates = {m: Rate.of(contacts if m == "estimated_contacts" else 1, miles) for m in EVENT_METRICS}
    return PolicyResult(miles, 5, **rates, progress=progress, chosen=(5, 3, 0, 2),
                        scenes=tuple(scenes))  # fmt: skip


def _report(entries: dict) -> Report:
    return Report(entries, miles=10.0)


def test_a_sweep_is_three_alphas_of_one_check_and_its_best_keeps_progress():
    rep = _report({
        "mincost": _entry(30, 1.0),
        "mincostcc:0:0.1": _entry(20, 1.0),
        "mincostcc:0.05:0.1": _entry(8, 0.96),
        "mincostcc": _entry(8, 0.96),  # the same policy by its short name: one point
        "mincostcc:0.2:0.1": _entry(2, 0.85),  # fewest contacts, but below the progress bar
        "mincostcc:0.05:0": _entry(9, 0.97),  # another check: not this sweep
        "log": _entry(0, 1.0),
    })  # fmt: skip
    (sw,) = sweeps(rep)
    assert sw.alphas == (0.0, 0.05, 0.2) and "0.1 m margin" in sw.check
    assert sw.best in ("mincostcc:0.05:0.1", "mincostcc")
    del rep.policies["mincostcc:0:0.1"]
    assert sweeps(rep) == []  # two α are not a sweep


def test_sweep_from_the_command_line_runs_each_alpha_once_and_the_report_draws_it(tmp_path):
    """`eval --policies mincostcc --sweep 0,0.05,0.2` runs MinCostCC at 0 and 0.2 beside the
    default (0.05 is the default: not run twice); the report has the sweep with its best α."""
    from spn_viz.cli import main
    from spn_viz.report import render

    out = tmp_path / "e.json"
    args = ["eval", "--scenes", "synth:1", "--policies", "mincostcc", "--sweep", "0,0.05,0.2",
            "--json", str(out)]  # fmt: skip
    assert main(args) == 0
    rep = Report.read(out)
    assert sorted(rep.policies) == ["mincostcc", "mincostcc:0.2:0.1", "mincostcc:0:0.1"]
    page = render(rep)
    assert "an α sweep" in page and "α = 0, 0.05, 0.2" in page
    assert main([*args[:-2], "--sweep", "0,x"]) == 1  # a bad α: one line, nothing run


def test_chosen_counts_per_run_and_policy_add_up_to_the_frames():
    res, _ = run_jobs(
        [Job("synth:1", "mincostcc", "closed_loop"), Job("synth:1", "log", "closed_loop")]
    )
    rep = aggregate(res)
    sc = rep.policies["mincostcc"].scenes[0]
    from core.sources import load_scene

    frames = load_scene("synth:1").num_frames - 10  # a run: from 1 s in to the last frame
    assert sum(sc.chosen) == frames and len(sc.chosen) == 10
    assert rep.policies["mincostcc"].chosen == sc.chosen
    assert rep.policies["log"].scenes[0].chosen == ()  # log replay chooses nothing


def test_the_report_shows_calibration_and_expert_use(tmp_path):
    """An eval with an open-loop section: the report has the reliability diagrams, the
    table per family, the expert-use bars and names the experts never used."""
    from spn_viz.cli import main
    from spn_viz.report import render

    out = tmp_path / "e.json"
    assert main(["eval", "--scenes", "synth:1", "--policies", "mincostcc", "--open-loop",
                 "--json", str(out)]) == 0  # fmt: skip
    rep = Report.read(out)
    ol = rep.open_loop["pretrained"]
    assert ol.states > 0 and 0 <= ol.sdv.calibration.ece <= 1
    assert sum(b.count for b in ol.sdv.calibration.bins) == ol.states * 10
    page = render(rep)
    for text in ("How good the probabilities are", "agent modes (closest over 3 s)",
                 "How the experts are used", "Never used", "pairwise end distance"):  # fmt: skip
        assert text in page, text
    # the section is checked like the rest of the file
    bad = rep.to_json()
    bad["open_loop"]["pretrained"]["sdv"]["calibration"]["ece"] = "low"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(Exception, match=r"open_loop\['pretrained'\]\.sdv\.calibration\.ece"):
        Report.read(tmp_path / "bad.json")


def _scene(uri, events, family="cut_in"):
    return SceneResult(uri, uri.replace(":", "-"), family, "closed_loop", 1.0, 1.0,
                       events=tuple(events))  # fmt: skip


def _ev(metric, start=20, value=1.0, agent=-1, **ctx):
    return Event(metric, start, start + 2, agent, value, **ctx)


def test_scene_diff_classifies_every_scene_and_metric_against_a_brute_force():
    """Random events on both sides: each scene-metric's status agrees with the definition,
    the counts add up to the scenes, and unchanged ones are counted, not listed."""
    import itertools

    import numpy as np

    from core.analysis import scene_diff
    from core.results import STATUSES

    rng = np.random.default_rng(0)
    uris = [f"synth:{k}" for k in range(30)]
    sides = []
    for _ in range(2):
        scenes = [_scene(u, [_ev(m, value=float(rng.uniform(0.1, 3))) for m in EVENT_METRICS
                             if rng.random() < 0.3]) for u in uris]  # fmt: skip
        sides.append(_report({"mincostcc": _entry(0, 1.0, scenes=scenes)}))
    new, old = sides
    d = scene_diff(new, old, "old.json", None)
    got = {(r.uri, r.metric): r.status for r in d.rows}
    for (i, u), m in itertools.product(enumerate(uris), EVENT_METRICS):
        a = any(e.metric == m for e in new.policies["mincostcc"].scenes[i].events)
        b = any(e.metric == m for e in old.policies["mincostcc"].scenes[i].events)
        want = (
            "newly failing"
            if a and not b
            else "fixed"
            if b and not a
            else "still failing"
            if a
            else None
        )
        assert got.get((u, m)) == want
    for r in d.summary:
        assert sum(getattr(r, s.replace(" ", "_")) for s in STATUSES) == r.scenes == 30
    ranks = [STATUSES.index(r.status) for r in d.rows]
    assert ranks == sorted(ranks)  # newly failing first


def test_failures_group_by_signature_and_name_their_worst():
    from core.analysis import failure_groups

    scenes = [
        _scene("synth:1", [_ev("close_calls", value=0.9, agent=3, agent_kind="vehicle", where="ahead", sdv_speed=8.0)]),
        _scene("synth:2", [_ev("close_calls", value=0.2, agent=4, agent_kind="vehicle", where="ahead", sdv_speed=9.0)]),
        _scene("synth:3", [_ev("close_calls", value=0.5, agent=5, agent_kind="pedestrian", where="side", sdv_speed=3.0)]),
    ]  # fmt: skip
    g = failure_groups(_report({"mincostcc": _entry(0, 1.0, scenes=scenes)}))
    assert [x.count for x in g] == [2, 1]
    assert (g[0].agent_kind, g[0].where, g[0].speed_band) == ("vehicle", "ahead", "5-10 m/s")
    assert g[0].worst.uri == "synth:2"  # the smallest time to collision
    assert g[1].speed_band == "< 5 m/s"


def test_eval_against_a_baseline_writes_the_diff_and_the_report_shows_it(tmp_path):
    """`eval --baseline OLD.json`: the JSON has every scene's status per metric, the report
    a table of them with the commands that open both checkpoints there, and the groups."""
    from spn_viz.cli import main
    from spn_viz.debugger import triage_events
    from spn_viz.report import render

    old = tmp_path / "old.json"
    assert (
        main(
            [
                "eval",
                "--scenes",
                "synth:300000,synth:300006",
                "--policies",
                "mincost",
                "--json",
                str(old),
            ]
        )
        == 0
    )
    rep = Report.read(old)
    # the baseline with every event taken away: what the new run has is newly failing
    p = rep.policies["mincost"]
    clean = replace(p, scenes=tuple(replace(sc, events=()) for sc in p.scenes))
    replace(rep, policies={"mincost": clean}).write(tmp_path / "clean.json")
    new = tmp_path / "new.json"
    args = ["eval", "--scenes", "synth:300000,synth:300006", "--policies", "mincost", "--baseline",
            str(tmp_path / "clean.json"), "--fail-on", "estimated_contacts>1000", "--json", str(new)]  # fmt: skip
    assert main(args) == 0
    got = Report.read(new)
    rows = got.diff.rows
    n_events = sum(len(sc.events) for sc in got.policies["mincost"].scenes)
    assert len(rows) == n_events > 0 and {r.status for r in rows} == {"newly failing"}
    page = render(got)
    assert "What changed, scene by scene" in page and "Failures grouped" in page
    assert "--frame" in page
    assert {e.status for e in triage_events(got)} == {"newly failing"}


def test_the_printed_table_fits_100_columns_with_its_key():
    """`eval`'s table: within 100 columns (a name over 18 characters on a line of its own,
    whole, above its figures), each rate with its
    count and its interval under it, the progress, and a key naming the units."""
    from spn_viz.tables import format_table

    rep = _report({
        "mincostcc:0.05:0.1 (24 chars)"[:24]: _entry(40, 0.93, miles=0.01),
        "mincost": _entry(3, 1.0),
        "log": _entry(0, 1.0),
    })  # fmt: skip
    text = format_table(rep)
    lines = text.splitlines()
    assert all(len(ln) <= 100 for ln in lines), max(lines, key=len)
    assert "per 1,000 miles" in text and "95 % interval" in text and "progress" in lines[0]
    # head, rule, a row and its intervals each, the long name's line, the key
    assert len(lines) == 2 + 2 * 3 + 1 + 3
    assert lines[2] == "mincostcc:0.05:0.1 (24 chars)"[:24] and "(40)" in lines[3]
    assert lines[3].startswith(" ") and "0.93" in lines[3]  # its figures under it
    assert "(3)" in lines[5] and "1.00" in lines[5]  # mincost's count and progress


def test_the_reports_header_names_its_checkpoints_once():
    from core.checkpoint import PRETRAINED_VERSION
    from spn_viz.report import checkpoints_text

    shipped = f"the shipped one ({PRETRAINED_VERSION})"
    assert checkpoints_text({"pretrained": "pretrained"}) == f"checkpoint: {shipped}"
    assert checkpoints_text({"": "runs/x.safetensors"}) == "checkpoint: runs/x.safetensors"
    two = checkpoints_text({"x": "runs/x.safetensors", "pretrained": "pretrained"})
    assert two == f"checkpoints: x: runs/x.safetensors, {shipped}"
    mixed = checkpoints_text({"pretrained": "pretrained", "idm": "idm"})
    assert mixed == f"planners: {shipped}, planner idm"
