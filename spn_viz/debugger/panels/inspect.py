"""The Inspect tab: one plan's collision check step by step."""

from __future__ import annotations

from typing import TYPE_CHECKING

from core.policy import (
    check_margin,
    collision_name,
)
from core.prediction import FramePrediction
from spn_viz import look
from spn_viz.debugger.common import PLOTLY_CONFIG
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


class InspectPanel(Panel):
    """A plan's first collision: the step, the agent, the boxes the check used; the ST graph."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        n = session.shared.num_plans
        self.plan_dd = g.add_dropdown("Plan", tuple(str(k) for k in range(n)), initial_value="0")
        self.step = g.add_slider(
            "Plan step", min=1, max=session.shared.horizon, step=1, initial_value=1
        )
        self.md = g.add_markdown("")
        self.st_plot = None
        # the step shows the plan's first collision, frame after frame, until the user moves
        # it (then it holds); choosing a plan follows its collision again
        self.follow = True
        self._syncing = False
        self.plan_dd.on_update(lambda _: self._default_step())
        self.step.on_update(self._step_moved)

    def _step_moved(self, event) -> None:
        if self._syncing:
            return  # set by follow_collision, drawn by the render that set it
        if event.client is not None:
            self.follow = False
        self.s.redraw()

    def _default_step(self) -> None:
        self.follow = True
        pred = self.s.state.prediction()
        if pred is not None:
            self.follow_collision(pred)
        self.s.redraw()

    def follow_collision(self, pred: FramePrediction) -> None:
        """While following, put the step at the chosen plan's first collision (its last step
        where it has none)."""
        if not self.follow:
            return
        k = int(self.plan_dd.value)
        want = int(min(pred.first_collision_step[k], pred.plans_xy.shape[1] - 1)) + 1
        if int(self.step.value) != want:
            self._syncing = True
            try:
                self.step.value = want
            finally:
                self._syncing = False

    def chosen(self) -> tuple[int, int]:
        """(plan, step index 0..44) to inspect."""
        return int(self.plan_dd.value), int(self.step.value) - 1

    def on_frame(self, st: State, pred: FramePrediction) -> None:
        k, s = self.chosen()
        t = pred.plans_xy.shape[1]
        steps = pred.first_collision_step
        if steps[k] < t:
            text = (
                f"plan {k}: first collision at step {int(steps[k]) + 1} "
                f"({(int(steps[k]) + 1) * st.scene.dt:.1f} s) with "
                f"{collision_name(int(pred.colliding_agent[k]))}; showing step {s + 1} (cyan: the "
                f"SDV on the plan, grown by the check's {check_margin(pred):g} m margin; red "
                "outline: the box as the check saw it)"
            )
        else:
            text = f"plan {k}: no predicted collision; showing step {s + 1}"
        text += (
            "; the step follows the first collision frame after frame (move it to hold it)"
            if self.follow
            else "; the step holds (choose the plan again to follow its collision)"
        )
        if text != self.md.content:
            self.md.content = text

    def on_rest(self, st: State, pred: FramePrediction) -> None:
        import plotly.graph_objects as go

        sdv = st.shown_sdv()
        c = look.st_curves(pred, sdv[:2], st.scene.dt)
        rgb = [look.hex_rgb(x) for x in look.expert_rgb(pred.num_plans)]
        fig = go.Figure()
        t = pred.plans_xy.shape[1]
        for k in range(pred.num_plans):
            sel = k == pred.selected
            fig.add_scatter(
                x=c["t"], y=c["s"][k], mode="lines", name=f"plan {k}",
                line={"color": rgb[k], "width": 4 if sel else 1.5},
            )  # fmt: skip
            if pred.first_collision_step[k] < t:
                j = int(pred.first_collision_step[k]) + 1
                fig.add_scatter(
                    x=[c["t"][j]], y=[c["s"][k][j]], mode="markers", showlegend=False,
                    marker={"color": "#ff2020", "symbol": "x", "size": 10},
                    name=f"plan {k} collides",
                )  # fmt: skip
        for row, aid in zip(c["agents"], c["agent_ids"]):
            fig.add_scatter(
                x=c["t"], y=row, mode="markers", name=f"agent {aid}",
                marker={"color": "#bbbbbb", "size": 4},
            )  # fmt: skip
        fig.update_layout(
            title={"text": "ST graph: distance along each plan over time", "font": {"size": 12}},
            xaxis={"title": "t (s)"},
            yaxis={"title": "s (m)"},
            margin={"l": 40, "r": 10, "t": 30, "b": 35},
            height=300,
            paper_bgcolor="rgba(0,0,0,0)",
            plot_bgcolor="rgba(0,0,0,0)",
            font={"color": "#ddd", "size": 10},
            showlegend=False,
        )
        if self.st_plot is None:
            with self.container:
                self.st_plot = self.gui.add_plotly(fig, aspect=1.1, config=PLOTLY_CONFIG)
        else:
            self.st_plot.figure = fig
