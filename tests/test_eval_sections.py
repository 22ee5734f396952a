"""The evaluation's sections beyond Table 1: the α sweep (which policies form one, which α is
best at a given progress), expert use per run and policy, and the report's sections for
them, on eval JSONs built here."""

from __future__ import annotations

import copy
import json

import pytest

from core.evaluation import Job, aggregate, read_eval, run_jobs, sweeps
from core.metrics import EVENT_METRICS, rate


def _entry(contacts: int, progress: float, miles: float = 10.0) -> dict:
    e = {"miles": miles, "runs": 5, "progress": progress, "sdv_min_ade_3s": None,
         "agent_min_ade_3s": None, "families": {}, "scenes": [], "chosen": [5, 3, 0, 2]}  # fmt: skip
    for m in EVENT_METRICS:
        e[m] = rate(contacts if m == "estimated_contacts" else 1, miles)
    return e


def _report(entries: dict) -> dict:
    return {"format": "spn-viz-eval", "version": 2, "miles": 10.0, "policies": entries,
            "failed": []}  # fmt: skip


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
    assert sw["alphas"] == [0.0, 0.05, 0.2] and "0.1 m margin" in sw["check"]
    assert sw["best"] in ("mincostcc:0.05:0.1", "mincostcc")
    del rep["policies"]["mincostcc:0:0.1"]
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
    rep = read_eval(out)
    assert sorted(rep["policies"]) == ["mincostcc", "mincostcc:0.2:0.1", "mincostcc:0:0.1"]
    page = render(rep)
    assert "an α sweep" in page and "α = 0, 0.05, 0.2" in page
    assert main([*args[:-2], "--sweep", "0,x"]) == 1  # a bad α: one line, nothing run


def test_chosen_counts_per_run_and_policy_add_up_to_the_frames():
    res, _ = run_jobs(
        [Job("synth:1", "mincostcc", "closed_loop"), Job("synth:1", "log", "closed_loop")]
    )
    rep = aggregate(res)
    sc = rep["policies"]["mincostcc"]["scenes"][0]
    from core.sources import load_scene

    frames = load_scene("synth:1").num_frames - 10  # a run: from 1 s in to the last frame
    assert sum(sc["chosen"]) == frames and len(sc["chosen"]) == 10
    assert rep["policies"]["mincostcc"]["chosen"] == sc["chosen"]
    assert "chosen" not in rep["policies"]["log"]["scenes"][0]  # log replay chooses nothing


def test_the_report_shows_calibration_and_expert_use(tmp_path):
    """An eval with an open-loop section: the report has the reliability diagrams, the
    table per family, the expert-use bars and names the experts never used."""
    from spn_viz.cli import main
    from spn_viz.report import render

    out = tmp_path / "e.json"
    assert main(["eval", "--scenes", "synth:1", "--policies", "mincostcc", "--open-loop",
                 "--json", str(out)]) == 0  # fmt: skip
    rep = read_eval(out)
    ol = rep["open_loop"]["pretrained"]
    assert ol["states"] > 0 and 0 <= ol["sdv"]["calibration"]["ece"] <= 1
    assert sum(b["count"] for b in ol["sdv"]["calibration"]["bins"]) == ol["states"] * 10
    page = render(rep)
    for text in ("How good the probabilities are", "agent modes (closest over 3 s)",
                 "How the experts are used", "Never used", "pairwise end distance"):  # fmt: skip
        assert text in page, text
    # the section is checked like the rest of the file
    bad = copy.deepcopy(rep)
    bad["open_loop"]["pretrained"]["sdv"]["calibration"]["ece"] = "low"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(Exception, match=r"open_loop\['pretrained'\]\.sdv\.calibration\.ece"):
        read_eval(tmp_path / "bad.json")
