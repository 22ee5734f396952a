"""The evaluation's one contract (`core.results.Report`): what is written is what is read
back, every reader gets types, and an older, foreign or unknown file is one line."""

from __future__ import annotations

import json
import math

import pytest

from core.errors import SpnVizError
from core.evaluation import EvalSpec, add_open_loop, against_baseline, closed_loop
from core.metrics import EVENT_METRICS
from core.results import VERSION, Event, Located, PolicyResult, Rate, Report, Totals


@pytest.fixture(scope="module")
def report() -> Report:
    """Two scenes, log replay and two planner policies, with the open-loop section."""
    spec = EvalSpec(("synth:3", "synth:300006"), ("log", "mincost", "mincostcc"),
                    scenes="synth:3,synth:300006")  # fmt: skip
    return add_open_loop(closed_loop(spec), spec)


def test_a_report_reads_back_as_it_was_written(report, tmp_path):
    """write -> read is the identity on every field, nested types included; the file is
    plain JSON with the format and version."""
    p = tmp_path / "e.json"
    report.write(p)
    raw = json.loads(p.read_text())
    assert raw["format"] == "spn-viz-eval" and raw["version"] == VERSION
    back = Report.read(p)
    assert back == report
    assert isinstance(back.policies["mincost"], PolicyResult)
    assert isinstance(back.policies["mincost"].families["cut_in"], Totals)
    sc = back.policies["mincost"].scenes[0]
    assert all(isinstance(e, Event) for e in sc.events) and isinstance(sc.chosen, tuple)
    assert back.open_loop["pretrained"].sdv.calibration.samples > 0


def test_totals_add_up_from_the_scenes(report):
    """Each policy's counts are its scenes' events; its miles their miles; a family's
    totals its scenes'."""
    for name, p in report.policies.items():
        for m in EVENT_METRICS:
            assert p.rate(m).count == sum(e.metric == m for sc in p.scenes for e in sc.events)
        assert p.miles == pytest.approx(sum(sc.miles for sc in p.scenes))
        assert p.runs == len(p.scenes) == 2
        for fam, t in p.families.items():
            mine = [sc for sc in p.scenes if sc.family == fam]
            assert t.runs == len(mine) and t.miles == pytest.approx(sum(s.miles for s in mine))
        if name != "log":
            assert sum(p.chosen) == sum(sum(sc.chosen) for sc in p.scenes) > 0
    with pytest.raises(KeyError):
        report.policies["log"].rate("miles")


def test_events_are_every_planner_event_with_where_it_happened(report):
    located = list(report.events())
    want = sum(len(sc.events) for n, p in report.policies.items() if n != "log" for sc in p.scenes)
    assert len(located) == want
    assert all(isinstance(e, Located) and e.policy != "log" for e in located)
    everything = list(report.events(planners_only=False))
    assert len(everything) == want + sum(len(sc.events) for sc in report.policies["log"].scenes)


def test_a_rate_over_no_miles_is_nan_and_reads_back():
    r = Rate.of(0, 0.0)
    assert r.count == 0 and math.isnan(r.per_1k_miles) and all(math.isnan(x) for x in r.ci95)
    lo, hi = Rate.of(3, 2.0).ci95
    assert lo < 1500 < hi


def test_against_a_baseline_is_kept_typed(report, tmp_path):
    gated, fails = against_baseline(report, report, "base.json", "estimated_contacts>1.1")
    assert fails == [] and {r.policy for r in gated.baseline.rows} == set(report.policies)
    assert all(r.ratio in (0.0, 1.0) and not r.failed for r in gated.baseline.rows)
    assert gated.diff.against == "base.json"
    assert {r.status for r in gated.diff.rows} <= {"still failing"}  # the same runs
    gated.write(tmp_path / "g.json")
    assert Report.read(tmp_path / "g.json") == gated


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(version=2), r"version 2 \(an older spn-viz's\); this spn-viz reads version 4: rerun"),
        (lambda d: d.update(version=99), r"version 99; this spn-viz reads version 4"),
        (lambda d: d.update(format="other"), "not an spn-viz eval JSON"),
        (lambda d: d["policies"]["mincost"].update(colour="red"), 'can not match "colour"'),
        (lambda d: d["policies"]["mincost"]["scenes"][0].update(seed=3), 'can not match "seed"'),
    ],
)  # fmt: skip
def test_an_older_foreign_or_unknown_file_is_one_line(report, edit, message, tmp_path):
    d = json.loads(report.dumps())
    edit(d)
    p = tmp_path / "e.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SpnVizError, match=message) as e:
        Report.read(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)
