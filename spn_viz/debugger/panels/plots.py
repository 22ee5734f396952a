"""The Plots tab: speed, costs and expert use over the run, with time beside frames."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from core.sim import Run
from spn_viz import look
from spn_viz.debugger.common import PLOTLY_CONFIG
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


def frame_axis(run: Run, ticks: int = 6) -> dict:
    """A plotly x axis over scene frames whose ticks give each frame's time too."""
    lo, hi, dt = int(run.frames[0]), int(run.frames[-1]), run.scene.dt
    step = max(1, int(np.ceil((hi - lo) / ticks / 10.0)) * 10)
    vals = list(range((lo + step - 1) // step * step, hi + 1, step))
    return {
        "title": "scene frame (time)",
        "tickvals": vals,
        "ticktext": [f"{v}<br>{v * dt:.1f} s" for v in vals],
    }


class PlotsPanel(Panel):
    """Plan probability per expert and SDV speed against the log, over the run, and how the
    run used the experts (plotly)."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        self.prob = self.speed = self.usage = None
        self._figs = self._usage = None

    def on_run(self, run: Run, seconds: float) -> None:
        import plotly.graph_objects as go

        x = run.frames.astype(float)
        probs = np.stack([p.plan_probs for p in run.predictions]).T
        rgb = [look.hex_rgb(c) for c in look.expert_rgb(probs.shape[0])]
        layout = dict(
            margin={"l": 40, "r": 10, "t": 30, "b": 35},
            height=280,
            paper_bgcolor="rgba(0,0,0,0)",
            plot_bgcolor="rgba(0,0,0,0)",
            font={"color": "#ddd", "size": 10},
            xaxis=frame_axis(run),
            legend={"orientation": "h", "y": -0.25},
        )
        fp = go.Figure()
        for k, y in enumerate(probs):
            fp.add_scatter(
                x=x, y=y, mode="lines", name=f"{k}", line={"color": rgb[k], "width": 1.5}
            )
        fp.update_layout(
            title={"text": "plan probability per expert", "font": {"size": 12}}, **layout
        )
        # over frames: a click on either seeks there (the page's script, `page.LINK_JS`)
        fp.update_layout(meta="spn-seek")
        fs = go.Figure()
        fs.add_scatter(
            x=x, y=run.sdv[:, 3], mode="lines", name="SDV", line={"color": "#ffffff", "width": 2}
        )
        fs.add_scatter(
            x=x, y=run.scene.sdv.speed[0, run.frames], mode="lines", name="logged",
            line={"color": "#999999", "width": 1, "dash": "dot"},
        )  # fmt: skip
        fs.update_layout(title={"text": "SDV speed (m/s)", "font": {"size": 12}}, **layout)
        fs.update_layout(meta="spn-seek")
        self._figs = (fp, fs)
        self._usage = self.usage_figure(run, layout)
        self._show(int(run.frames[0]))

    @staticmethod
    def usage_figure(run: Run, layout: dict):
        """How this run used the experts: frames each was chosen and most probable, and (open
        loop, where the SDV is the log's) closest to the log's next 4.5 s; an expert never
        chosen is named in the title."""
        import plotly.graph_objects as go

        from core.openloop import STEPS_4_5S

        n = run.predictions[0].num_plans
        rgb = [look.hex_rgb(c) for c in look.expert_rgb(n)]
        names = [str(k) for k in range(n)]
        chosen = np.bincount(run.selected[run.selected >= 0], minlength=n)
        top = np.bincount([int(np.argmax(p.plan_probs)) for p in run.predictions], minlength=n)
        fig = go.Figure()
        fig.add_bar(x=names, y=chosen, name="chosen", marker_color=rgb)
        fig.add_bar(x=names, y=top, name="most probable", opacity=0.55,
                    marker={"color": rgb, "pattern": {"shape": "."}})  # fmt: skip
        if run.mode == "open_loop":
            log = run.scene.sdv.xy[0]
            near = [
                int(np.argmin(np.linalg.norm(p.plans_xy - log[p.frame + 1 : p.frame + 1 + STEPS_4_5S], axis=-1).mean(-1)))
                for p in run.predictions
                if p.frame + STEPS_4_5S < run.scene.num_frames
            ]  # fmt: skip
            fig.add_bar(x=names, y=np.bincount(near, minlength=n), name="closest to the log",
                        marker={"color": rgb, "pattern": {"shape": "/"}})  # fmt: skip
        never = [k for k in range(n) if chosen[k] == 0]
        title = "frames per expert" + (
            f" (never chosen: {', '.join(map(str, never))})" if never else ""
        )
        lay = {k: v for k, v in layout.items() if k != "xaxis"}
        fig.update_layout(title={"text": title, "font": {"size": 12}}, barmode="group",
                          xaxis={"title": "expert"}, **lay)  # fmt: skip
        return fig

    def _show(self, frame: int) -> None:
        for fig in self._figs:
            fig.update_layout(
                shapes=[
                    {"type": "line", "x0": frame, "x1": frame, "y0": 0, "y1": 1, "yref": "paper",
                     "line": {"color": "#ffe600", "width": 1.5}}
                ]
            )  # fmt: skip
        if self.prob is None:
            with self.container:
                self.prob = self.gui.add_plotly(self._figs[0], aspect=1.3, config=PLOTLY_CONFIG)
                self.speed = self.gui.add_plotly(self._figs[1], aspect=1.3, config=PLOTLY_CONFIG)
                self.usage = self.gui.add_plotly(self._usage, aspect=1.3, config=PLOTLY_CONFIG)
        else:
            self.prob.figure, self.speed.figure = self._figs
            if self.usage.figure is not self._usage:
                self.usage.figure = self._usage

    def on_rest(self, st: State) -> None:
        if self._figs is not None:
            self._show(st.frame)
