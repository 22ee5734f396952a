"""The evaluation's views in the debugger, in Chromium through their own controls: the
Triage tab's Status filter (an evaluation against a baseline) and the Plots tab's expert
use for the run at hand."""

from __future__ import annotations

import copy
import time
from dataclasses import replace

from spn_viz.debugger import serve, triage_events
from tests.test_hostile_files import base_eval  # noqa: F401
from tests.test_ui import needs_browser, open_page, tab, wait_for


@needs_browser
def test_triage_filters_by_status_against_a_baseline(base_eval, browser):  # noqa: F811
    """Events newly failing and still failing against a baseline: choosing a status in the
    Triage tab's Status dropdown lists only those events, and the detail names the status."""
    from core.analysis import scene_diff
    from core.results import Report

    rep = Report.from_json(base_eval)
    old_json = copy.deepcopy(base_eval)
    old_json["policies"]["mincostcc"]["scenes"][0]["events"] = []  # scene 0's events are new
    rep = replace(rep, diff=scene_diff(rep, Report.from_json(old_json), "old.json", None))
    events = triage_events(rep)
    want = {st: [e for e in events if e.status == st] for st in ("newly failing", "still failing")}
    assert all(want.values())
    a = serve({"signal": "synth:0"}, None, port=8810, block=False, triage=events)
    try:
        page, s = open_page(a, browser)
        tab(page, "Triage")
        for st, evs in want.items():
            page.get_by_role("combobox", name="Status").click()
            page.get_by_role("option", name=st, exact=True).click()
            wait_for(lambda evs=evs: s.triage.shown == evs, 20, f"only the {st} events")
            page.get_by_role("combobox", name="Event").click()
            opts = page.get_by_role("option").all_inner_texts()
            assert len([o for o in opts if o != "—"]) == len(evs), opts
            page.get_by_role("option", name=s.triage.label(0, evs[0]), exact=True).click()
            wait_for(lambda st=st: st in s.triage.detail_md.content, 20, "the status in the detail")
        page.close()
    finally:
        a.server.stop()


@needs_browser
def test_plots_tab_shows_the_runs_expert_use(browser):  # noqa: F811
    """The Plots tab draws how the run used its experts: frames each was chosen, adding up
    to the run's frames, and names those never chosen."""
    a = serve({"signal": "synth:0"}, None, port=8811, block=False)
    try:
        page, s = open_page(a, browser)
        tab(page, "Plots")
        wait_for(lambda: s.plots.usage is not None, 30, "the expert-use plot")
        fig = s.plots.usage.figure
        chosen = fig.data[0]
        assert chosen.name == "chosen" and sum(chosen.y) == len(s.state.run.frames)
        never = [str(k) for k, v in enumerate(chosen.y) if v == 0]
        title = fig.layout.title.text
        assert ("never chosen: " + ", ".join(never)) in title if never else "never" not in title
        time.sleep(1.0)
        assert page.locator(".js-plotly-plot").count() >= 3  # drawn in the page
        page.close()
    finally:
        a.server.stop()
