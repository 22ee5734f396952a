"""The Triage tab (`serve --eval`): an evaluation's events, filtered, most severe first."""

from __future__ import annotations

from typing import TYPE_CHECKING

from core.results import Located, Report
from spn_viz import look
from spn_viz.debugger.common import _plain
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.scenes import scene_label

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


def triage_events(report: Report) -> list[Located]:
    """An evaluation's events over the planner policies this server's model runs (not a
    checkpoint comparison's `LABEL/POLICY`), most severe first within each metric (contacts
    first)."""
    from core.metrics import EVENT_METRICS

    order = {m: i for i, m in enumerate(EVENT_METRICS)}
    out = [e for e in report.events() if "/" not in e.policy]
    out.sort(key=lambda e: (order.get(e.event.metric, 99), -e.event.badness()))
    return out


ALL = "all"


class TriagePanel(Panel):
    """An evaluation's events (`serve --eval`): filter by metric, policy and family, most
    severe first; choosing one opens its scene's run under its policy at its first frame
    with its agent selected; previous / next walk through them."""

    LIMIT = 300  # events listed at once (the filters narrow the rest)

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        self.events = session.shared.triage or []
        ev = self.events

        def opts(values):
            return (ALL, *sorted(set(values)))

        self.metric_dd = g.add_dropdown(
            "Metric", opts(e.event.metric for e in ev), initial_value=ALL
        )
        self.policy_dd = g.add_dropdown("Policy", opts(e.policy for e in ev), initial_value=ALL)
        self.family_dd = g.add_dropdown("Family", opts(e.family for e in ev), initial_value=ALL)
        # against a baseline (eval --baseline): newly failing or still failing
        statuses = sorted({e.status for e in ev if e.status})
        self.status_dd = (
            g.add_dropdown("Status", (ALL, *statuses), initial_value=ALL) if statuses else None
        )
        self.count_md = g.add_markdown("")
        self.event_dd = g.add_dropdown("Event", ("—",), initial_value="—")
        self.walk = g.add_button_group("Walk", ("◀ previous", "open", "next ▶"))
        self.detail_md = g.add_markdown("")
        self.shown: list[Located] = []
        self._labels: list[str] = []
        for dd in (self.metric_dd, self.policy_dd, self.family_dd, self.status_dd):
            if dd is not None:
                dd.on_update(lambda _: self.refilter())
        self.event_dd.on_update(lambda _: self.open_selected())
        self.walk.on_click(lambda e: self.step(e.target.value))
        self.refilter()

    @staticmethod
    def label(k: int, e: Located) -> str:
        ev = e.event
        who = f" agent {ev.agent}" if ev.agent >= 0 else ""
        return f"{k + 1}. {ev.metric.replace('_', ' ')} · {e.policy} · {e.scene} @ {ev.start}{who}"

    @staticmethod
    def detail(e: Located) -> str:
        """The event as the Triage tab's markdown (every string from the file escaped)."""
        ev = e.event
        who = f", agent **{ev.agent}**" if ev.agent >= 0 else ""
        return (
            f"**{look.md_text(ev.metric.replace('_', ' '))}** under {look.md_code(e.policy)} "
            f"in {look.md_text(e.scene)} ({look.md_text(e.family)}): frames "
            f"{ev.start}–{ev.end}{who}, value {ev.value:.2f}; {look.md_text(scene_label(e.uri))}"
            + (f"; **{look.md_text(e.status)}** against the baseline" if e.status else "")
        )

    def refilter(self) -> None:
        status = ALL if self.status_dd is None else self.status_dd.value
        want = (
            (self.metric_dd.value, lambda e: e.event.metric),
            (self.policy_dd.value, lambda e: e.policy),
            (self.family_dd.value, lambda e: e.family),
            (status, lambda e: e.status),
        )
        self.shown = [e for e in self.events if all(v == ALL or key(e) == v for v, key in want)]
        self._labels = [self.label(k, e) for k, e in enumerate(self.shown[: self.LIMIT])]
        n = len(self.shown)
        self.count_md.content = f"**{n}** events, most severe first" + (
            f" (first {self.LIMIT} listed)" if n > self.LIMIT else ""
        )
        self.event_dd.options = ("—", *self._labels)
        self.event_dd.value = "—"

    def index(self) -> int:
        v = self.event_dd.value
        return self._labels.index(v) if v in self._labels else -1

    def step(self, what: str) -> None:
        if not self._labels:
            return
        k = self.index()
        if what.startswith("next"):
            k = min(k + 1, len(self._labels) - 1)
        elif what.startswith("◀"):
            k = max(k - 1, 0)
        else:
            k = max(k, 0)
            if self.event_dd.value == self._labels[k]:
                self.open_selected()
                return
        self.event_dd.value = self._labels[k]  # its callback opens it

    def open_selected(self) -> None:
        k = self.index()
        if k < 0:
            return
        e = self.shown[k]
        s = self.s
        label = next((lb for lb, u in s.shared.scenes.items() if u == e.uri), e.uri)
        self.detail_md.content = self.detail(e)
        try:
            s.open_at(label, e.mode, e.policy, e.event.start, e.event.agent)
        except (KeyError, ValueError, StopIteration) as err:  # checked at load; never fatal
            s.notify(f"event not opened: {_plain(str(err))}")
