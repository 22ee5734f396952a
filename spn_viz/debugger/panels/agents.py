"""The Agents tab: predictions shown, the agent card, what-if and the Compare ghost."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser

from core.edits import PlaceAgent, PlaceSdv
from core.planning import AGENT_PREDICTIONS
from core.prediction import FramePrediction
from core.scene import AgentKind
from core.sim import Run
from spn_viz import look
from spn_viz.debugger.agent_card import agent_card
from spn_viz.debugger.common import OFF, SDV
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


class AgentsPanel(Panel):
    """Agent predictions, the compare ghost, and what-if."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        self.pred_cb = g.add_checkbox("Show predictions", True)
        self.pred_dd = g.add_dropdown("Modes", ("most probable", "all"), initial_value="all")
        self.floor = g.add_slider(
            "Probability floor", min=0.0, max=1.0, step=0.05, initial_value=0.05
        )
        base = session.shared.planner_for("mincost")
        if AGENT_PREDICTIONS not in base.capabilities:  # a plug-in that predicts no agents
            for h in (self.pred_cb, self.pred_dd, self.floor):
                h.disabled = True
            g.add_markdown(f"{look.md_text(base.name)} predicts no agents: nothing to show")
        ghosts = [f"{c}: {p}" for c in session.shared.ghosts for p in ("MinCost", "MinCostCC")]
        self.compare_dd = g.add_dropdown(
            "Ghost", ("none", "MinCost", "MinCostCC", *ghosts), initial_value="none"
        )
        self.compare_md = g.add_markdown("")
        self.ghost_now_md = g.add_markdown("")
        self.diverge_btn = g.add_button("Jump to divergence", visible=False)
        self.whatif_dd = g.add_dropdown("What-if: drag", ("off", "SDV"), initial_value="off")
        # each label of the dropdown maps to its target once: OFF, SDV or an agent id
        self._targets: dict[str, int] = {"off": OFF, "SDV": SDV}
        self._targets_at: int | None = None  # the frame the labels' distances are from
        self._syncing = False
        self.whatif_reset = g.add_button("Reset what-if", icon=viser.Icon.REFRESH)
        self.whatif_md = g.add_markdown("click an agent in the scene to select it")
        self.card_md = g.add_markdown("")  # the selected agent's card
        self._diverge = None
        for h in (self.pred_cb, self.pred_dd, self.floor):
            h.on_update(lambda _: session.redraw())
        self.compare_dd.on_update(lambda _: session.spawn(self.update_compare))
        self.diverge_btn.on_click(
            lambda _: self._diverge is not None and session.set_frame(self._diverge)
        )
        self.whatif_dd.on_update(lambda _: self._target_chosen())
        self.whatif_reset.on_click(lambda _: self.reset())

    def on_frame(self, st: State, pred: FramePrediction) -> None:
        """The selected agent's card; where the ghost is at this frame, seen from the SDV,
        and the plan it took."""
        i = st.index()
        aid = st.selected_agent
        a = np.flatnonzero(st.run.scene.agents.ids == aid) if aid >= 0 else []
        card = (
            agent_card(st.run, i, aid, pred).markdown()
            if len(a) and st.run.agents_valid[a[0], i]
            else ""
        )
        if self.card_md.content != card:
            self.card_md.content = card
        ghost = st.compare
        if ghost is None or st.whatif is not None:
            text = ""
        else:
            i = min(st.index(), len(ghost.frames) - 1)
            ahead, left, dv = look.ghost_offset(st.run.sdv[st.index()], ghost.sdv[i])
            gp = ghost.predictions[i]
            text = (
                f"frame {st.frame}: ghost {abs(ahead):.1f} m {'ahead' if ahead >= 0 else 'behind'}, "
                f"{abs(left):.1f} m {'left' if left >= 0 else 'right'}, {dv:+.1f} m/s; "
                f"it takes plan {gp.selected} (p={gp.plan_probs[gp.selected]:.2f}), "
                f"this run's plan {pred.selected} (p={pred.plan_probs[pred.selected]:.2f})"
            )
        if self.ghost_now_md.content != text:
            self.ghost_now_md.content = text

    def on_run(self, run: Run, seconds: float) -> None:
        self._targets_at = None
        self.refresh_targets(self.s.state, keep=False)

    def on_rest(self, st: State) -> None:
        if st.frame != self._targets_at and st.whatif is None:
            self.refresh_targets(st)

    def target(self) -> int:
        """The what-if target: `OFF`, `SDV` or an agent id."""
        return self._targets.get(self.whatif_dd.value, OFF)

    def _target_chosen(self) -> None:
        if not self._syncing:
            self.s.renderer.place_gizmo(self.target())

    def refresh_targets(self, st: State, keep: bool = True) -> None:
        """The dropdown's agents at frame `st.frame`, nearest first, each as "ID · kind ·
        distance and side" from the SDV; the current target stays chosen (`keep`)."""
        run = st.run
        if run is None:
            return
        i = st.index()
        ok = np.flatnonzero(run.agents_valid[:, i])
        sdv = run.sdv[i]
        rel = run.agents_xy[ok, i] - sdv[:2]
        c, sn = np.cos(sdv[2]), np.sin(sdv[2])
        lon, lat = rel @ np.array([c, sn]), rel @ np.array([-sn, c])
        dist = np.hypot(lon, lat)
        targets = {"off": OFF, "SDV": SDV}
        for j in np.argsort(dist):
            a = ok[j]
            side = (
                ("ahead" if lon[j] >= 0 else "behind")
                if abs(lon[j]) >= abs(lat[j])
                else ("left" if lat[j] > 0 else "right")
            )
            kind = AgentKind(int(run.scene.agents.kind[a])).name.lower()
            aid = int(run.scene.agents.ids[a])
            targets[f"{aid} · {kind} · {dist[j]:.0f} m {side}"] = aid
        current = self.target() if keep else OFF
        value = next((lb for lb, t in targets.items() if t == current), "off")
        self._syncing = True
        try:
            self._targets = targets
            self.whatif_dd.options = tuple(targets)
            self.whatif_dd.value = value
        finally:
            self._syncing = False
        self._targets_at = st.frame

    def update_compare(self) -> None:
        s = self.s
        with s.lock:
            run, uri, gen = s.state.run, s.state.uri, s.state.generation
        choice = self.compare_dd.value
        if run is None or choice == "none":
            s.state.compare = None
            self.compare_md.content = ""
            self.diverge_btn.visible = False
            s.redraw()
            return
        checkpoint, _, name = choice.rpartition(": ")  # "LABEL: MinCost": another checkpoint's
        policy = "mincost" if name == "MinCost" else s.top.mincostcc()
        mode = run.mode if run.mode != "open_loop" else "closed_loop"
        self.compare_md.content = f"running {look.md_code(choice)} ..."
        other = s.shared.run(uri, mode, policy, checkpoint=checkpoint or None)
        if checkpoint:
            policy = f"{checkpoint}/{policy}"
        with s.lock:
            if gen != s.state.generation:
                return
            s.state.compare = other
        n = min(len(other.frames), len(run.frames))
        d = np.linalg.norm(other.sdv[:n, :2] - run.sdv[:n, :2], axis=-1)
        apart = np.flatnonzero(d > 0.5)
        if apart.size:
            self._diverge = int(run.frames[apart[0]])
            self.compare_md.content = (
                f"magenta ghost: {look.md_code(policy)}; diverges at frame {self._diverge}"
            )
            self.diverge_btn.label = f"Jump to frame {self._diverge}"
            self.diverge_btn.visible = True
        else:
            self._diverge = None
            self.compare_md.content = (
                f"magenta ghost: {look.md_code(policy)}; never more than 0.5 m apart"
            )
            self.diverge_btn.visible = False
        s.redraw()

    def drag(self, target: int, xy: np.ndarray, yaw: float) -> FramePrediction | None:
        """Move `target` (`SDV` or an agent id) to `xy` (world metres) and `yaw` at the
        current frame and re-predict (an edit of the frame, `core.edits`)."""
        if target == SDV:
            return self.s.add_edit(PlaceSdv(float(xy[0]), float(xy[1]), float(yaw)))
        self.s.state.selected_agent = target
        return self.s.add_edit(PlaceAgent(int(target), float(xy[0]), float(xy[1]), float(yaw)))

    def reset(self) -> None:
        """Every edit of the frame undone (the gizmo's drags and the Why tab's)."""
        s = self.s
        s.edit(())
        self.whatif_md.content = ""
        if self.target() != OFF:
            s.renderer.place_gizmo(self.target())
