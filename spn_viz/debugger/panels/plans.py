"""The Plans tab: the plans table, why this plan, the cost split and the visible experts."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from core.policy import (
    MinCost,
    MinCostCC,
    parse_policy,
)
from core.prediction import FramePrediction
from core.scene import Scene
from spn_viz import look
from spn_viz.debugger.common import PLOTLY_CONFIG
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


class PlansPanel(Panel):
    """The experts: visibility, probability, cost and first collision, and why this plan."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        self.why_md = g.add_markdown("")  # first: the answer to "why this plan" at a glance
        self.presets = g.add_button_group("Show", ("all", "none", "top 3"))
        self.table = g.add_html("")
        self._html = ""
        with g.add_folder("Visible experts", expand_by_default=False):
            rgb = look.expert_rgb(session.shared.num_plans)
            g.add_html(
                "<div style='font-size:12px'>"
                + " ".join(
                    f"<span style='white-space:nowrap'><span style='color:{look.hex_rgb(c)};"
                    f"font-size:15px'>■</span> {k}</span>"
                    for k, c in enumerate(rgb)
                )
                + "</div>"
            )
            self.expert_cb = [
                g.add_checkbox(f"expert {k}", True) for k in range(session.shared.num_plans)
            ]
        self.cost_plot = None
        with g.add_folder("Legend", expand_by_default=False):
            rows = [
                f"<div><span style='color:{look.hex_rgb(look.ROLE_RGB[role])};font-size:15px'>"
                f"■</span> {text}</div>"
                for role, text in look.LEGEND
            ]
            kinds = ", ".join(
                f"<span style='color:{look.hex_rgb(c)}'>■</span> {k.name.lower()}"
                for k, c in look.KIND_RGB.items()
            )
            g.add_html(
                "<div style='font-size:12px'>"
                + "".join(rows)
                + f"<div>agents by kind: {kinds}; a chevron shows the heading</div>"
                + "<div>plans: expert k's colour everywhere, a dot every second</div></div>"
            )
        self.presets.on_click(lambda e: self._preset(e.target.value))
        for cb in self.expert_cb:
            cb.on_update(lambda _: session.redraw())

    def shown(self, n: int) -> np.ndarray:
        return np.array(
            [self.expert_cb[k].value if k < len(self.expert_cb) else True for k in range(n)]
        )

    def _preset(self, what: str) -> None:
        pred = self.s.state.prediction()
        order = np.argsort(-pred.plan_probs) if pred is not None else np.arange(len(self.expert_cb))
        top = set(order[:3].tolist())
        with self.s.client.atomic():
            for k, cb in enumerate(self.expert_cb):
                cb.value = what == "all" or (what == "top 3" and k in top)

    def on_frame(self, st: State, pred: FramePrediction, hits: dict | None = None) -> None:
        """The why text and the plans table; `hits` ({plan: look.Collision}) names each
        plan's first collision (what, when, where on the SDV)."""
        scene = st.shown_scene()
        why, html = self.texts(scene, pred, hits or {})
        if why != self.why_md.content:
            self.why_md.content = why
        if html != self._html:  # the table is resent only when it changes
            self.table.content = self._html = html

    def texts(self, scene: Scene, pred: FramePrediction, hits: dict) -> tuple[str, str]:
        """(why, table) of one prediction, computed once per prediction (`prepare` does a
        run's ahead; the tabs showing it share them)."""
        memo, key = self.s.shared.drawables, ("plans_text", id(pred))
        hit = memo.get(key)
        if hit is None or hit[0] is not pred:
            hit = memo.put(key, (pred, why_text(scene, pred, hits), plans_table(scene, pred, hits)))
        return hit[1], hit[2]

    def on_rest(self, st: State, pred: FramePrediction) -> None:
        import plotly.graph_objects as go

        policy = parse_policy(pred.policy or "mincost")
        alpha = policy.alpha if isinstance(policy, MinCostCC) else 0.0
        n = pred.num_plans
        split = look.cost_split(pred, alpha)  # (N, 2): -p, -alpha * t
        names = [f"{k}" for k in range(n)]
        rgb = [look.hex_rgb(c) for c in look.expert_rgb(n)]
        fig = go.Figure()
        fig.add_bar(
            y=names, x=-split[:, 0], orientation="h", name="p (probability)",
            marker={"color": rgb},
        )  # fmt: skip
        if isinstance(policy, MinCostCC):
            fig.add_bar(
                y=names, x=-split[:, 1], orientation="h", name="α·t̄ (time to collision)",
                marker={"color": rgb, "opacity": 0.45, "pattern": {"shape": "/"}},
            )  # fmt: skip
        fig.update_layout(
            barmode="stack",
            title={"text": f"why plan {pred.selected}: score = −cost", "font": {"size": 12}},
            margin={"l": 30, "r": 10, "t": 30, "b": 25},
            height=260,
            paper_bgcolor="rgba(0,0,0,0)",
            plot_bgcolor="rgba(0,0,0,0)",
            font={"color": "#ddd", "size": 10},
            legend={"orientation": "h", "y": -0.15},
            yaxis={"autorange": "reversed", "title": "expert"},
        )
        if self.cost_plot is None:
            with self.container:
                self.cost_plot = self.gui.add_plotly(fig, aspect=1.2, config=PLOTLY_CONFIG)
        else:
            self.cost_plot.figure = fig


def why_text(scene: Scene, pred: FramePrediction, hits: dict) -> str:
    """One paragraph: the chosen plan, its probability rank and collision (what, when,
    where on the SDV), its winning margin in cost, and what MinCostCC's α would have to
    be for another choice."""
    policy = parse_policy(pred.policy or "mincost")
    k, t = pred.selected, pred.plans_xy.shape[1]
    rank = int((pred.plan_probs > pred.plan_probs[k]).sum()) + 1
    step = int(pred.first_collision_step[k])
    if k in hits:
        hit = f"first collision with {look.collision_text(scene, hits[k], scene.dt)}"
    elif step < t:
        hit = f"first collision at {(step + 1) * scene.dt:.1f} s"
    else:
        hit = "no predicted collision"
    text = (
        f"**chosen: plan {k}** (`{policy}`): p={pred.plan_probs[k]:.3f}, rank {rank} of "
        f"{pred.num_plans} by probability; {hit}{look.hold_text(scene, pred, k)}"
    )
    if pred.costs is not None and pred.num_plans > 1:
        order = np.argsort(pred.costs, kind="stable")
        other = int(order[1] if order[0] == k else order[0])
        text += (
            f"; it wins by {pred.costs[other] - pred.costs[k]:.3f} in cost over plan "
            f"**{other}**, the next cheapest"
        )
    if isinstance(policy, MinCostCC):
        lo, hi, below, above = look.alpha_window(pred, policy.alpha)
        hi_s = "∞" if not np.isfinite(hi) else f"{hi:.3f}"
        text += f". MinCostCC keeps it for α in [{lo:.3f}, {hi_s}]"
        if below >= 0:
            text += f"; below, plan **{below}**"
        if above >= 0:
            text += f"; above, plan **{above}**"
    elif isinstance(policy, MinCost):
        text += ": MinCost takes the most probable plan"
    return text


def plans_table(scene: Scene, pred: FramePrediction, hits: dict) -> str:
    """The plans table (HTML): per expert, most probable first, its swatch, p, cost, first
    collision (named from `hits`, {plan: look.Collision}) and the light it meets (the time
    it would run a red one, or where it comes to rest before a stop line; in a scene with
    stop lines), the chosen one marked."""
    n, t = pred.plans_xy.shape[:2]
    rgb = look.expert_rgb(n)
    steps = pred.first_collision_step
    lit = look.has_stop_lines(scene)  # a scene without lights has no light column
    rows = []
    for k in np.argsort(-pred.plan_probs):
        hit = steps[k] < t
        tb = (
            look.collision_text(scene, hits[k], scene.dt)
            if k in hits
            else (f"step {int(steps[k]) + 1}" if hit else "—")
        )
        red, hold = look.red_crossing_s(scene, pred, k), look.hold(scene, pred, k)
        light = (
            f"<span style='color:#ff5050'>runs red at {red:.1f} s</span>"
            if red is not None
            else (f"holds {hold[0]:.1f} m" if hold is not None else "—")
        )
        sel = k == pred.selected
        style = "font-weight:700;background:#333" if sel else ""
        rows.append(
            f"<tr style='{style}'><td><span style='color:{look.hex_rgb(rgb[k])};"
            f"font-size:16px'>■</span> {k}</td><td>{pred.plan_probs[k]:.3f}</td>"
            f"<td>{pred.costs[k]:+.3f}</td><td style='color:{'#ff5050' if hit else '#aaa'}'>"
            f"{tb}</td>{f'<td style=color:#aaa>{light}</td>' if lit else ''}"
            f"<td>{'◀ chosen' if sel else ''}</td></tr>"
        )
    return (
        "<table style='width:100%;font-size:12px;border-collapse:collapse'>"
        "<tr style='color:#aaa'><th align=left>expert</th><th align=left>p</th>"
        "<th align=left>cost</th><th align=left>first collision</th>"
        + ("<th align=left>light</th>" if lit else "")
        + "<th></th></tr>"
        + "".join(rows)
        + "</table>"
    )
