"""Markup from an evaluation JSON, in Chromium: the report and the debugger's Triage tab show
every string from the file as text; no script from it runs and no element of it is made
(before: `<img onerror>`, `<script>` and `<iframe srcdoc>` ran in both)."""

from __future__ import annotations

import copy
import json
import time

import pytest

from spn_viz.debugger import serve, triage_events
from tests.test_hostile_files import PAYLOADS, base_eval, free_text_payload  # noqa: F401
from tests.test_ui import needs_browser, open_page, tab, wait_for

PWNED_JS = """() => {
  const docs = [document];
  for (const f of document.querySelectorAll('iframe')) {
    try { if (f.contentDocument) docs.push(f.contentDocument); } catch (e) {}
  }
  let injected = 0;
  for (const d of docs) injected += d.querySelectorAll('[data-pwn]').length;
  return {pwned: window.__pwned !== undefined, injected, frames: docs.length - 1};
}"""


def _clean(page) -> None:
    got = page.evaluate(PWNED_JS)
    assert not got["pwned"] and got["injected"] == 0 and got["frames"] == 0, got


@needs_browser
def test_the_report_runs_no_script_from_the_file(base_eval, browser, tmp_path):  # noqa: F811
    """Each payload in every free-text field of the JSON: the report, opened in Chromium
    and given time to run its plots, has no element from the payload, no script of it ran,
    and the payload reads as text where the file's names are shown."""
    from core.results import Report
    from spn_viz.report import write_report

    for k, payload in enumerate(PAYLOADS):
        p = tmp_path / f"e{k}.json"
        p.write_text(json.dumps(free_text_payload(base_eval, payload)))
        out = write_report(Report.read(p), tmp_path / f"r{k}.html")
        page = browser.new_page()
        dialogs: list[str] = []
        page.on("dialog", lambda d, seen=dialogs: (seen.append(d.message), d.dismiss()))
        page.goto(out.resolve().as_uri())
        page.wait_for_selector(".plotly", timeout=30000)
        time.sleep(1.0)
        _clean(page)
        assert not dialogs
        assert payload.split()[0] in page.inner_text("body")  # shown as text
        page.close()


@needs_browser
def test_triage_shows_markup_in_an_eval_as_text(base_eval, browser, tmp_path):  # noqa: F811
    """`serve --eval` with events whose scene URIs hold markup (a real scene log whose file
    name is markup, and URIs that do not load): picking each in the Triage tab shows the
    names as text, runs nothing and injects nothing in the debugger's page."""
    from core.results import Report
    from core.scene_log import write_scene
    from tests.hostile import small_scene

    named = [p for p in PAYLOADS if "/" not in p] + [
        '<iframe data-pwn srcdoc="<img src=x onerror=parent.__pwned=1>">'
    ]
    rep = copy.deepcopy(base_eval)
    scenes = rep["policies"]["mincostcc"]["scenes"]
    template = scenes[0]
    rep["policies"] = {"mincostcc": rep["policies"]["mincostcc"]}
    rep["policies"]["mincostcc"]["scenes"] = []
    for k, payload in enumerate([*named, *PAYLOADS]):
        sc = copy.deepcopy(template)
        if k < len(named):  # a scene log that loads, its file name the payload
            sc["uri"] = str(write_scene(small_scene(), tmp_path / f"{payload}.mcap"))
        else:
            sc["uri"] = payload
        sc["events"] = sc["events"][:1]
        sc["events"][0]["start"] = 12
        rep["policies"]["mincostcc"]["scenes"].append(sc)
    p = tmp_path / "e.json"
    p.write_text(json.dumps(rep))
    events = triage_events(Report.read(p))
    a = serve({"signal": "synth:0"}, None, port=8809, block=False, triage=events)
    try:
        page, s = open_page(a, browser)
        dialogs = []
        page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
        tab(page, "Triage")
        for k, e in enumerate(s.triage.shown):
            page.get_by_role("combobox", name="Event").click()
            page.get_by_role("option", name=s.triage.label(k, e), exact=True).click()
            if k < len(named):  # it loads: the run opens at the event's frame
                wait_for(lambda e=e: s.state.uri == e.uri and s.state.frame == 12, 60, "opened")
            else:
                time.sleep(1.5)  # loading, then its one-line error
            _clean(page)
        tab(page, "Plans")
        _clean(page)
        assert not dialogs
        page.close()
    finally:
        a.server.stop()


@pytest.mark.parametrize("payload", PAYLOADS)
def test_markdown_text_is_inert(payload):
    """What `look.md_text` makes of markup has no tag opener, no entity of the payload's own
    and no markdown link left."""
    from spn_viz.look import md_code, md_text

    t = md_text(payload)
    assert "<" not in t and ">" not in t and "](" not in t.replace("\\](", "")
    assert md_code(payload).count("`") == 2


@pytest.mark.parametrize("payload", PAYLOADS)
def test_the_link_read_notice_keeps_a_typed_query_as_text(payload):
    """The hidden element that tells the page which Link query the server read holds a
    query typed by anyone (a link shared with markup in it) as an attribute's text: one
    element, no tag or quote of the payload's own, and the page reads back the query."""
    import html
    import re

    from spn_viz.debugger.page import LINK_READ_ID, link_read_html

    h = link_read_html(payload)
    assert h.count("<") == 2 and h.count(">") == 2  # the span's own open and close tags
    (q,) = re.fullmatch(
        f'<span id="{LINK_READ_ID}" data-q="([^"<>]*)" style="display:none"></span>', h
    ).groups()
    assert html.unescape(q) == payload
