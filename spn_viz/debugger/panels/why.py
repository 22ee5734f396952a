"""The Why tab: what the network saw, what the decision depends on (removal attribution, and
attention beside it), how far the scene is from another choice, edits of the scene, and
re-simulating from the frame shown (`core.explain`, `core.edits`)."""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import viser

from core import explain
from core.edits import (
    AddStoppedVehicle,
    RemoveAgent,
    SetLight,
    SetSdvSpeed,
    describe,
)
from core.metrics import evaluate_run
from core.planning import ATTENTION
from core.prediction import FramePrediction
from core.scene import LightState, PolylineKind
from core.sim import resimulate
from spn_viz import look
from spn_viz.debugger.geometry import ground_point
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State, WhyView

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session

ROWS = 8  # elements listed, what the decision depends on most first
RESIM_MODES = {"log replay": "closed_loop", "reactive": "closed_loop_reactive"}
LIGHT_STATES = ("red", "yellow", "green", "unknown")


class WhyPanel(Panel):
    """Why this plan, at the level of the scene's agents and map, and what if."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        n = session.shared.num_plans
        self.input_md = g.add_markdown("")
        self.show_input = g.add_checkbox("Show the input (radii, cuts)", True)
        self.colour_cb = g.add_checkbox("Colour agents by influence", True)
        self.plan_dd = g.add_dropdown(
            "Attribute plan", ("chosen", *(str(k) for k in range(n))), initial_value="chosen"
        )
        self.att_md = g.add_markdown("")
        self.rows = [g.add_button(f"row {k}", visible=False) for k in range(ROWS)]
        self.attn_md = g.add_markdown("")
        with g.add_folder("Decision margin", expand_by_default=True):
            self.margin_btn = g.add_button("Margin of the selected agent")
            self.margin_md = g.add_markdown("select an agent (click it in the scene)")
        with g.add_folder("Edit the scene", expand_by_default=True):
            self.remove_btn = g.add_button("Remove the selected agent")
            self.add_btn = g.add_button("Add a stopped vehicle (then click where)")
            self.light_dd = g.add_dropdown("Light", ("none",), initial_value="none")
            self.light_bg = g.add_button_group("Set the light", LIGHT_STATES)
            self.speed = g.add_slider("SDV speed (m/s)", 0.0, 30.0, 0.5, 0.0)
            self.edits_md = g.add_markdown("no edits")
            self.reset_btn = g.add_button("Reset edits", icon=viser.Icon.REFRESH)
        with g.add_folder("Re-simulate from here", expand_by_default=True):
            self.resim_dd = g.add_dropdown("Agents", tuple(RESIM_MODES), initial_value="log replay")
            self.resim_s = g.add_slider("Seconds", 1.0, 20.0, 1.0, 5.0)
            self.resim_btn = g.add_button("Re-simulate", icon=viser.Icon.PLAYER_PLAY)
            self.resim_md = g.add_markdown("")
            self.resim_export = g.add_button(
                "Re-simulation as rerun recording (.rrd)", icon=viser.Icon.DOWNLOAD, visible=False
            )
        self.att: explain.Attribution | None = None
        self.view: explain.InputView | None = None
        self._for: tuple = ()  # (prediction, plan) the attribution and view are of
        self._planner_name = ""
        self._ranked: list[int] = []
        self._picked: int | None = None  # the element picked in the list
        self._add_cb = None
        self._syncing = False
        self._speed_for: tuple = ()  # (run, frame) the speed slider was last set for
        self._resync = False
        self._busy = threading.Lock()
        self.resim = None  # the last re-simulation (a Run)
        self.margins: list[explain.Margin] = []  # the last margin search's
        for h in (self.show_input, self.colour_cb):
            h.on_update(lambda _: session.redraw())
        self.plan_dd.on_update(lambda _: session.spawn(self.refresh))
        for k, b in enumerate(self.rows):
            b.on_click(lambda _, k=k: self.pick(k))
        self.margin_btn.on_click(lambda _: session.spawn(self.margin))
        self.remove_btn.on_click(lambda _: session.spawn(self.remove_selected))
        self.add_btn.on_click(lambda _: self.start_adding())
        self.light_bg.on_click(lambda e: session.spawn(self.set_light, e.target.value))
        self.speed.on_update(self._speed_moved)
        self.reset_btn.on_click(lambda _: session.spawn(session.edit, ()))
        self.resim_btn.on_click(lambda _: session.spawn(self.resimulate))
        self.resim_export.on_click(lambda _: session.spawn(self.export_resim))

    # -- the run, the frame --

    def on_run(self, run, seconds: float) -> None:
        self.att, self.view, self._for, self._picked = None, None, (), None
        lights = run.scene.lights
        opts = ["none"] + [
            f"light {r} (lane {int(lane)})" for r, lane in enumerate(lights.lane_ids)
        ]
        self.light_dd.options = tuple(opts)
        self.light_dd.value = opts[1] if len(opts) > 1 else "none"
        self.resim_md.content = ""
        self.resim_export.visible = False

    def on_frame(self, st: State, pred: FramePrediction) -> None:
        """The SDV speed slider to the SDV's speed, when the frame or run changes or the
        edits are reset (never while the user's own edits are being made: a redraw of an
        earlier slider step would pull the slider back under their keys)."""
        key = (id(st.run), st.frame)
        if key == self._speed_for and not self._resync:
            return
        self._speed_for, self._resync = key, False
        sdv = st.shown_sdv()
        if sdv is not None and abs(float(self.speed.value) - float(sdv[3])) > 0.25:
            self._syncing = True
            try:
                self.speed.value = float(np.clip(round(float(sdv[3]) * 2) / 2, 0.0, 30.0))
            finally:
                self._syncing = False

    def on_rest(self, st: State, pred: FramePrediction) -> None:
        if self.s.tab == "Why" and pred is not None:
            self.refresh()

    def plan(self, pred: FramePrediction) -> int:
        v = self.plan_dd.value
        return pred.selected if v == "chosen" else int(v)

    def refresh(self) -> None:
        """The input view and the attribution of the frame shown (once per prediction)."""
        with self.s.lock:  # the prediction and the input it is of, read at one instant
            st = self.s.state
            pred = st.prediction()
            run = st.run
            shown = bool(self._for) and self._for[0] is pred
            fresh = pred is not None and run is not None and not shown
            inp = self.s.frame_input() if fresh else None  # only for a new attribution
        if pred is None or run is None:
            return
        if shown:
            self._show(st, pred)
            return
        with self._busy:
            planner = self.s.shared.planner_for(run.policy or "mincost")
            t0 = time.perf_counter()
            att = explain.attribute(planner, inp)
            ms = (time.perf_counter() - t0) * 1e3
            view = explain.input_view(planner, inp, pred)
            rho = (
                explain.attention_agreement(planner, inp, att, self.plan(pred))
                if ATTENTION in planner.capabilities
                else None  # the planner has none (not SafePathNet)
            )
        with self.s.lock:
            if self.s.state.prediction() is not pred:
                return  # the user moved on meanwhile
            self.att, self.view, self._for, self._picked = att, view, (pred, ms, rho), None
            self._planner_name = planner.name
        self._show(st, pred)
        self.s.redraw()

    def _show(self, st: State, pred: FramePrediction) -> None:
        att, view = self.att, self.view
        _, ms, rho = self._for
        warn = ""
        if len(view.cut_in_path):
            ids = ", ".join(str(int(a)) for a in view.cut_in_path)
            warn = (
                f"\n\n**⚠ cut from the input, in the chosen plan's way (logged future):** "
                f"agent {ids}"
            )
        text = (
            f"**What the network saw** (frame {st.frame}): {view.summary()}{warn}\n\n"
            f"{history_text(view, st.run.scene.dt)}\n\n"
            "drawn: the input's two radii around the SDV, the agents it cut in grey, the map "
            "pieces its cap cut dashed"
            if view.network
            else f"**What was attributed** (frame {st.frame}): {view.summary()}\n\n"
            "drawn: the two radii around the SDV"
        )
        if self.input_md.content != text:
            self.input_md.content = text
        k = self.plan(pred)
        flips = int(att.flips.sum())
        head = (
            f"**What plan {k} depends on** (removal of {len(att.elements)} elements, "
            f"{ms:.0f} ms): p {att.base_probs[k]:.2f}, "
            + _step_text(int(att.base_steps[k]), len(pred.plans_xy[k]), st.run.scene.dt)
            + (f"; {flips} removal{'s' if flips != 1 else ''} change the choice" if flips else "")
        )
        self.att_md.content = head
        self._ranked = att.ranked(k).tolist()[:ROWS]
        for r, b in enumerate(self.rows):
            if r < len(self._ranked):
                b.label = row_text(att, self._ranked[r], k, len(pred.plans_xy[k]))
                b.visible = True
            else:
                b.visible = False
        if rho is None:
            self.attn_md.content = f"attention: {self._planner_name} has none to read"
            return
        self.attn_md.content = (
            "attention (last decoder layer, heads averaged) agrees with removal here: "
            + ("too few elements" if not np.isfinite(rho) else f"Spearman ρ = {rho:+.2f}")
            + " (over 40 unseen frames its mean is +0.35 for v24, `benchmarks/bench_explain.py`: a weak"
            " guide; removal is the measure)"
        )

    def why_view(self, st: State, pred: FramePrediction | None) -> WhyView | None:
        """What the scene draws for this tab (its attribution shown only for its frame)."""
        if self.s.tab != "Why" or pred is None or not self._for or self._for[0] is not pred:
            return None
        att, view = self.att, self.view
        scene = st.shown_scene()
        sdv = st.shown_sdv()
        influence = att.agent_influence(self.plan(pred)) if self.colour_cb.value else None
        show = bool(self.show_input.value)
        capped = view.capped_xy if show and len(view.capped_xy) else None
        hl, name = None, ""
        if self._picked is not None:
            e = att.elements[self._picked]
            hl, name = element_points(scene, e), e.label
        cfg = view.config
        return WhyView(
            influence=influence,
            cut=tuple(int(a) for a in (*view.cut_cap, *view.cut_far)) if show else (),
            centre=sdv[:2].copy() if show else None,
            radii=(cfg.agent_radius, cfg.map_radius),
            capped=capped,
            highlight=hl,
            highlight_name=name,
            in_path=tuple(int(a) for a in view.cut_in_path),
        )

    # -- the list --

    def pick(self, row: int) -> None:
        """A row of the list clicked: its agent selected, or its map element highlighted."""
        if self.att is None or row >= len(self._ranked):
            return
        k = self._ranked[row]
        e = self.att.elements[k]
        if e.kind == "agent":
            self._picked = None
            self.s.select_agent(e.ref)
        else:
            self._picked = k
            self.s.redraw()

    # -- margin --

    def margin(self) -> None:
        with self.s.lock:
            st = self.s.state
            pred, run, aid = st.prediction(), st.run, st.selected_agent
        if pred is None or aid < 0:
            self.margin_md.content = "select an agent first (click it in the scene)"
            return
        inp = self.s.frame_input()
        if aid not in inp.observed.agents.ids[inp.observed.agents.valid[:, inp.frame]]:
            self.margin_md.content = f"agent {aid} is not observed at frame {st.frame}"
            return
        self.margin_md.content = f"searching the margin of agent {aid} ..."
        planner = self.s.shared.planner_for(run.policy or "mincost")
        t0 = time.perf_counter()
        found = explain.decision_margin(planner, inp, aid, pred.selected)
        s = time.perf_counter() - t0
        lines = [m.text() for m in found] or ["a fixed expert's choice depends on no agent"]
        self.margin_md.content = (
            f"**Decision margin of agent {aid}** (plan {pred.selected} chosen; {s:.1f} s):\n\n"
            + "\n".join(f"- {look.md_text(t)}" for t in lines)
        )
        self.margins = found

    # -- edits --

    def remove_selected(self) -> None:
        aid = self.s.state.selected_agent
        if aid < 0:
            self.s.notify("select an agent first (click it in the scene)", color="blue")
            return
        self.s.add_edit(RemoveAgent(int(aid)))

    def start_adding(self) -> None:
        """The next click in the scene places a stopped vehicle there, along the nearest
        lane's direction (the SDV's heading where no lane is near)."""
        if self._add_cb is not None:
            self.s.client.scene.remove_click_callback(self._add_cb)
        self._add_cb = self.s.client.scene.on_click()(self._add_click)
        self.edits_md.content = "adding a stopped vehicle: click where in the scene"

    def _add_click(self, event) -> None:
        p = ground_point(event.ray_origin, event.ray_direction)
        if p is None or self._add_cb is None:
            return
        self.s.client.scene.remove_click_callback(self._add_cb)
        self._add_cb = None
        xy = self.s.renderer.to_world(p[:2])
        scene, sdv = self.s.state.shown_scene(), self.s.state.shown_sdv()
        yaw = lane_heading(scene, xy, float(sdv[2]))
        self.s.spawn(self.s.add_edit, AddStoppedVehicle(float(xy[0]), float(xy[1]), yaw))

    def set_light(self, state: str) -> None:
        v = self.light_dd.value
        if v == "none":
            self.s.notify("this scene has no traffic light", color="blue")
            return
        row = int(v.split()[1])
        self.s.add_edit(SetLight(row, LightState[state.upper()]))

    def _speed_moved(self, event) -> None:
        if self._syncing or event.client is None:
            return
        self.s.spawn(self.s.add_edit, SetSdvSpeed(float(self.speed.value)))

    def show_edits(self, edits: tuple) -> None:
        if not edits:
            self._resync = True  # Reset: the slider back to the run's speed
        self.edits_md.content = (
            "edits at this frame: " + "; ".join(look.md_text(describe(e)) for e in edits)
            if edits
            else "no edits"
        )

    # -- re-simulation --

    def resimulate(self) -> None:
        with self.s.lock:
            st = self.s.state
            run, gen = st.run, st.generation
        if run is None:
            return
        inp = self.s.frame_input()
        mode = RESIM_MODES[self.resim_dd.value]
        seconds = float(self.resim_s.value)
        planner = self.s.shared.planner_for(run.policy or "mincost")
        self.resim_md.content = f"re-simulating {seconds:.0f} s from frame {inp.frame} ..."
        t0 = time.perf_counter()
        try:
            ghost = resimulate(planner, inp, seconds, mode)
        except ValueError as e:
            self.resim_md.content = look.md_text(str(e))
            return
        ghost = dataclasses.replace(ghost, events=evaluate_run(ghost).events)
        s = time.perf_counter() - t0
        with self.s.lock:
            if gen != self.s.state.generation:
                return
            self.s.state.compare = ghost
        self.resim = ghost
        edits = self.s.state.edits if self.s.state.editing else ()
        what = "; ".join(describe(e) for e in edits) or "no edits"
        ev = ", ".join(
            f"{e.kind.replace('_', ' ')}{f' agent {e.agent}' if e.agent >= 0 else ''} @ {e.start}"
            for e in sorted(ghost.events, key=lambda e: e.start)
        )
        i0 = int(np.searchsorted(run.frames, ghost.frames[0]))  # the ghost's first in the run
        i1 = min(len(run.frames), i0 + len(ghost.frames))
        gap = np.linalg.norm(ghost.sdv[: i1 - i0, :2] - run.sdv[i0:i1, :2], axis=-1)
        self.resim_md.content = (
            f"magenta ghost: re-simulated frames {int(ghost.frames[0])}-{int(ghost.frames[-1])} "
            f"({self.resim_dd.value}, {look.md_text(what)}) in {s:.1f} s; "
            f"{len(ghost.events)} event{'s' if len(ghost.events) != 1 else ''}"
            + (f": {look.md_text(ev)}" if ev else "")
            + (f"; at most {gap.max():.1f} m from the run" if len(gap) else "")
        )
        self.resim_export.visible = True
        # the ghost runs from the frame on: play it from there (edits stay for Reset)
        self.s.edit(())
        self.s.redraw()

    def export_resim(self) -> None:
        from core.fileio import output_file
        from spn_viz.recording import entity_name, record

        g = self.resim
        if g is None:
            return
        name = f"{g.scene.id}-resim-{int(g.frames[0])}-{entity_name(g.policy)}"
        path = record(g, output_file(self.s.shared.out_dir, name, ".rrd"))
        self.s.export._send(path)
        self.resim_md.content += f"\n\nwrote {look.md_code(path.name)}"


def history_text(view: explain.InputView, dt: float) -> str:
    """The history each input agent carried: `history: 10 steps (1.0 s) each` or, for
    those with less (just appeared, or occluded), `..., agent 7: 3 steps`."""
    full = view.config.agent_history
    if not len(view.agent_ids):
        return "history: no agent in the input"
    short = [
        f"agent {int(a)}: {int(h)} step{'' if h == 1 else 's'}"
        for a, h in zip(view.agent_ids, view.agent_history)
        if h < full
    ]
    head = f"history: {full} steps ({full * dt:.1f} s) each"
    return (
        head
        if not short
        else head
        + " but "
        + ", ".join(short[:6])
        + (f" and {len(short) - 6} more" if len(short) > 6 else "")
    )


def _step_text(step: int, t: int, dt: float) -> str:
    return "no predicted collision" if step >= t else f"collides at {(step + 1) * dt:.1f} s"


def row_text(att: explain.Attribution, k: int, plan: int, t: int) -> str:
    """One element of the list: what taking it out does to the choice and to plan `plan`,
    e.g. `agent 12 (vehicle) out: choice → plan 3, p 0.41→0.22, collision 1.8 s→clear,
    plan moves 1.2 m` (the move: the plan's mean displacement over its horizon). A changed
    choice comes first: a row's button shows one line, and a long one is cut at its end."""
    e = att.elements[k]
    p0, p1 = att.base_probs[plan], att.probs[k, plan]
    s0, s1 = int(att.base_steps[plan]), int(att.steps[k, plan])
    parts = [f"choice → plan {int(att.selected[k])}"] if att.flips[k] else []
    parts.append(f"p {p0:.2f}→{p1:.2f}")
    if s0 != s1:
        a = "clear" if s0 >= t else f"{(s0 + 1) / 10:.1f} s"
        b = "clear" if s1 >= t else f"{(s1 + 1) / 10:.1f} s"
        parts.append(f"collision {a}→{b}")
    if att.moved_m is not None and att.moved_m[k, plan] >= 0.05:
        parts.append(f"plan moves {att.moved_m[k, plan]:.1f} m")
    return f"{e.label} out: " + ", ".join(parts)


def element_points(scene, e: explain.Element) -> np.ndarray | None:
    """(K, 2) world points of a map element to highlight (a light: its lane's)."""
    m = scene.map
    if e.kind == "route":
        return scene.route
    if e.kind == "obstacle":
        from core.collision import box_corners

        c = box_corners(m.obstacles[e.ref])
        return np.concatenate([c, c[:1]])
    if e.kind == "light":
        lane = int(scene.lights.lane_ids[e.ref])
        rows = np.flatnonzero(m.lane_id == lane)
        return m.polyline(int(rows[0])) if rows.size else None
    if e.kind == "agent":
        return None
    return m.polyline(e.ref)  # a lane's centreline (its boundaries are in the group too)


def lane_heading(scene, xy: np.ndarray, default: float, within: float = 3.0) -> float:
    """The direction of the lane centreline nearest `xy` (within `within` m), else `default`."""
    m = scene.map
    best, heading = within, default
    for e in np.flatnonzero(m.kind == PolylineKind.LANE_CENTER):
        pts = m.polyline(int(e))
        d = np.linalg.norm(pts - xy, axis=-1)
        j = int(np.argmin(d))
        if d[j] < best:
            a, b = pts[max(j - 1, 0)], pts[min(j + 1, len(pts) - 1)]
            best, heading = float(d[j]), float(np.arctan2(b[1] - a[1], b[0] - a[0]))
    return heading
