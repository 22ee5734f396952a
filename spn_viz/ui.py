"""The viser web debugger: scrub scenes, toggle experts, switch policies, inspect collision
steps, compare policies, and drag agents to ask "what if".

Everything per frame comes precomputed from a `Run`, so scrubbing runs no model; only the
what-if gizmo re-predicts (one frame). Scene nodes are batched: one line-segment node per
stream and one batched mesh for every box, updated through handle properties inside
`server.atomic()`. Slider updates are coalesced to the latest value by a render thread.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

from core.fileio import output_file
from core.metrics import evaluate_run
from core.policy import apply_policy
from core.prediction import FramePrediction
from core.scene import AgentKind, PolylineKind, Scene
from core.sim import Run, simulate
from core.sources import load_scene
from core.summary import summarize
from spn_viz.ui_geometry import (
    HEIGHT,
    KIND_RGB,
    MAP_RGB,
    expert_rgb,
    polyline_segments,
    shade,
    trajectories_segments,
    unit_box,
    wxyz_from_yaw,
)

OUTPUT_DIR = Path("recordings")  # exports land here, under names made safe from the scene id
NOW_SERIES = {"label": "now", "stroke": "white", "width": 0, "points": {"show": True, "size": 8}}
SPEEDS = {"0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0}
MODE_LABELS = {
    "closed loop": "closed_loop",
    "open loop": "open_loop",
    "reactive": "closed_loop_reactive",
}


@dataclass
class View:
    """What the user asked to see (GUI state that is not a handle value)."""

    frame: int = 0
    selected_agent: int = -1  # agent id highlighted (from an event or the what-if picker)
    whatif: FramePrediction | None = None  # re-predicted current frame, while dragging
    whatif_scene: Scene | None = None
    whatif_sdv: np.ndarray | None = None


class Debugger:
    """One viser server's app state and GUI. Thread-safe: callbacks take `self.lock`."""

    def __init__(
        self,
        server: viser.ViserServer,
        scenes: dict[str, str],
        planner_for: Callable[[str], object],
        checkpoint_name: str = "pretrained",
    ):
        self.server = server
        self.scenes = scenes
        self.planner_for = planner_for
        self.checkpoint_name = checkpoint_name
        self.lock = threading.RLock()
        self.runs: dict[tuple, Run] = {}
        self.scene: Scene | None = None
        self.run: Run | None = None
        self.compare: Run | None = None
        self.view = View()
        self._want: int | None = None
        self._wake = threading.Condition()
        self._playing = False
        self.last_update_ms = 0.0
        self._box_v, self._box_f = unit_box()
        self._build_gui()
        self._build_scene_nodes()
        threading.Thread(target=self._render_loop, daemon=True).start()
        threading.Thread(target=self._play_loop, daemon=True).start()

    # --- GUI ------------------------------------------------------------------------

    def _build_gui(self) -> None:
        g = self.server.gui
        g.configure_theme(control_width="large", dark_mode=True)
        with g.add_folder("Scene"):
            self.scene_dd = g.add_dropdown("Scene", tuple(self.scenes))
            self.scene_md = g.add_markdown("")
        with g.add_folder("Run"):
            self.mode_dd = g.add_dropdown("Mode", tuple(MODE_LABELS), initial_value="closed loop")
            self.policy_dd = g.add_dropdown(
                "Policy", ("MinCostCC", "MinCost", "fixed expert"), initial_value="MinCostCC"
            )
            self.alpha_num = g.add_number("MinCostCC alpha", 0.05, min=0.0, max=10.0, step=0.01)
            self.expert_num = g.add_number("Fixed expert k", 0, min=0, max=9, step=1)
            self.run_btn = g.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
            self.progress = g.add_progress_bar(0.0, visible=False)
            self.run_md = g.add_markdown("")
        with g.add_folder("Playback"):
            self.frame_slider = g.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self.play_btns = g.add_button_group(
                "Play", ("play", "pause", "-1", "+1", "start", "end")
            )
            self.speed_dd = g.add_dropdown("Speed", tuple(SPEEDS), initial_value="1x")
            self.follow_cb = g.add_checkbox("Camera follows the SDV", True)
        with g.add_folder("Experts"):
            self.expert_btns = g.add_button_group("Show", ("all", "none", "top 3"))
            self.expert_cb, self.expert_md = [], []
            for k in range(10):
                self.expert_cb.append(g.add_checkbox(f"expert {k}", True))
                self.expert_md.append(g.add_markdown(""))
        with g.add_folder("Collision inspector"):
            self.insp_plan = g.add_dropdown(
                "Plan", tuple(str(k) for k in range(10)), initial_value="0"
            )
            self.insp_step = g.add_slider("Plan step", min=0, max=44, step=1, initial_value=0)
            self.insp_md = g.add_markdown("")
        with g.add_folder("Agent predictions"):
            self.pred_cb = g.add_checkbox("Show predictions", True)
            self.pred_dd = g.add_dropdown("Modes", ("most probable", "all"), initial_value="all")
            self.pred_floor = g.add_slider(
                "Probability floor", min=0.0, max=1.0, step=0.05, initial_value=0.05
            )
        with g.add_folder("Events"):
            self.events_md = g.add_markdown("")
            self.event_btns: list = []
            self.events_folder = g.add_folder("Jump to", expand_by_default=True)
        with g.add_folder("Compare"):
            self.compare_dd = g.add_dropdown(
                "Ghost policy", ("none", "MinCost", "MinCostCC"), initial_value="none"
            )
            self.compare_md = g.add_markdown("")
        with g.add_folder("What-if"):
            self.whatif_dd = g.add_dropdown("Drag", ("off", "SDV"), initial_value="off")
            self.whatif_reset = g.add_button("Reset", icon=viser.Icon.REFRESH)
            self.whatif_md = g.add_markdown("")
        with g.add_folder("Plots"):
            self.prob_plot = None
            self.speed_plot = None
            self._plots_folder = g.add_folder("Over the run", expand_by_default=True)
        with g.add_folder("Export"):
            self.export_rrd = g.add_button("Run as rerun recording")
            self.export_mcap = g.add_button("Scene as MCAP")
            self.export_md = g.add_markdown("")

        self.scene_dd.on_update(lambda _: self._spawn(self.load_selected_scene))
        self.run_btn.on_click(lambda _: self._spawn(self.run_selected))
        self.frame_slider.on_update(lambda _: self.request_frame(int(self.frame_slider.value)))
        self.play_btns.on_click(lambda e: self._playback(e.target.value))
        self.expert_btns.on_click(lambda e: self._experts_preset(e.target.value))
        for cb in self.expert_cb:
            cb.on_update(lambda _: self.request_frame(self.view.frame))
        for h in (self.insp_plan, self.insp_step, self.pred_cb, self.pred_dd, self.pred_floor):
            h.on_update(lambda _: self.request_frame(self.view.frame))
        self.insp_plan.on_update(lambda _: self._inspect_default_step())
        self.compare_dd.on_update(lambda _: self._spawn(self.update_compare))
        self.whatif_dd.on_update(lambda _: self._whatif_target())
        self.whatif_reset.on_click(lambda _: self.reset_whatif())
        self.export_rrd.on_click(lambda _: self._spawn(self.export_recording))
        self.export_mcap.on_click(lambda _: self._spawn(self.export_scene))

    def _build_scene_nodes(self) -> None:
        s = self.server.scene
        s.set_up_direction("+z")
        empty = np.zeros((0, 2, 3), np.float32)
        self.map_node = s.add_line_segments(
            "/map", empty, (0, 0, 0), thickness=1.5, thickness_units="screen"
        )
        self.plans_node = s.add_line_segments(
            "/plans", empty, (0, 0, 0), thickness=3.0, thickness_units="screen"
        )
        self.selected_node = s.add_line_segments(
            "/plans_selected", empty, (255, 255, 255), thickness=7.0, thickness_units="screen"
        )
        self.pred_node = s.add_line_segments(
            "/predictions", empty, (0, 0, 0), thickness=1.5, thickness_units="screen"
        )
        self.boxes = s.add_batched_meshes_simple(
            "/boxes",
            self._box_v,
            self._box_f,
            batched_wxyzs=np.zeros((0, 4), np.float32),
            batched_positions=np.zeros((0, 3), np.float32),
            batched_scales=np.zeros((0, 3), np.float32),
            batched_colors=np.zeros((0, 3), np.uint8),
            batched_opacities=np.zeros(0, np.float32),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        self.gizmo = None

    # --- loading and running --------------------------------------------------------------

    def _spawn(self, fn) -> None:
        threading.Thread(target=self._guard(fn), daemon=True).start()

    def _guard(self, fn):
        def run():
            try:
                fn()
            except Exception as e:  # shown to the user, never a dead thread in silence
                self.server.add_notification("spn-viz", f"{type(e).__name__}: {e}", color="red")

        return run

    def policy_name(self) -> str:
        p = self.policy_dd.value
        if p == "MinCost":
            return "mincost"
        if p == "fixed expert":
            return f"fixed:{int(self.expert_num.value)}"
        return f"mincostcc:{float(self.alpha_num.value):g}"

    def load_selected_scene(self) -> None:
        uri = self.scenes[self.scene_dd.value]
        scene = load_scene(uri)
        with self.lock:
            self.scene = scene
            self.run = None
            self.compare = None
            self.view = View()
            self._draw_map()
            info = summarize(scene)
            kinds = ", ".join(f"{k} {v}" for k, v in info["agent_kinds"].items() if v)
            empty_map = " **(this scene has no map)**" if scene.map.num_polylines == 0 else ""
            self.scene_md.content = (
                f"`{scene.id}` ({scene.source}): {info['duration_s']:.1f} s, "
                f"{info['num_agents']} agents ({kinds}){empty_map}"
            )
        self.run_selected()

    def get_run(self, scene: Scene, uri: str, mode: str, policy: str) -> Run:
        """A cached run per (scene, checkpoint, mode, policy)."""
        key = (uri, self.checkpoint_name, mode, policy)
        hit = self.runs.get(key)
        if hit is not None:
            return hit
        planner = self.planner_for(policy)
        total = scene.num_frames
        self.progress.visible = True
        self.progress.value = 0.0
        done = [0]

        def tick(n):
            done[0] += n
            if done[0] % 10 == 0:
                self.progress.value = min(100.0, 100.0 * done[0] / total)

        run = simulate(scene, planner, mode, progress=tick)
        run = dataclasses.replace(run, events=evaluate_run(run).events)
        self.progress.value = 100.0
        self.progress.visible = False
        self.runs[key] = run
        return run

    def run_selected(self) -> None:
        scene = self.scene
        if scene is None:
            return
        uri = self.scenes[self.scene_dd.value]
        mode = MODE_LABELS[self.mode_dd.value]
        t0 = time.perf_counter()
        run = self.get_run(scene, uri, mode, self.policy_name())
        with self.lock:
            self.run = run
            self.view = dataclasses.replace(
                self.view, whatif=None, whatif_scene=None, whatif_sdv=None
            )
            n = len(run.frames)
            self.frame_slider.max = n - 1
            self.frame_slider.value = min(int(self.frame_slider.value), n - 1)
            self.run_md.content = (
                f"{mode}, `{run.policy}`: {n} frames, {len(run.events)} events "
                f"({time.perf_counter() - t0:.1f} s)"
            )
            self._draw_events()
            self._draw_plots()
            self._whatif_choices()
        self.update_compare()
        self.request_frame(int(self.frame_slider.value))

    def update_compare(self) -> None:
        choice = self.compare_dd.value
        if self.run is None or choice == "none":
            self.compare = None
            self.compare_md.content = ""
        else:
            policy = (
                "mincost" if choice == "MinCost" else f"mincostcc:{float(self.alpha_num.value):g}"
            )
            mode = self.run.mode if self.run.mode != "open_loop" else "closed_loop"
            other = self.get_run(self.scene, self.scenes[self.scene_dd.value], mode, policy)
            with self.lock:
                self.compare = other
                d = np.linalg.norm(other.sdv[:, :2] - self.run.sdv[:, :2], axis=-1)
                apart = np.flatnonzero(d > 0.5)
                self.compare_md.content = (
                    f"ghost: `{policy}`; diverges at frame {int(self.run.frames[apart[0]])}"
                    if apart.size
                    else f"ghost: `{policy}`; never more than 0.5 m apart"
                )
        self.request_frame(self.view.frame)

    # --- playback ------------------------------------------------------------------------

    def _playback(self, what: str) -> None:
        if self.run is None:
            return
        last = len(self.run.frames) - 1
        f = int(self.frame_slider.value)
        if what == "play":
            self._playing = True
        elif what == "pause":
            self._playing = False
        elif what in ("-1", "+1"):
            self.frame_slider.value = int(np.clip(f + (1 if what == "+1" else -1), 0, last))
        elif what == "start":
            self.frame_slider.value = 0
        elif what == "end":
            self.frame_slider.value = last

    def _play_loop(self) -> None:
        while True:
            speed = SPEEDS.get(self.speed_dd.value, 1.0)
            time.sleep(0.1 / speed)
            if self._playing and self.run is not None:
                last = len(self.run.frames) - 1
                f = int(self.frame_slider.value)
                if f >= last:
                    self._playing = False
                else:
                    self.frame_slider.value = f + 1

    def _experts_preset(self, what: str) -> None:
        pred = self.current_prediction()
        order = np.argsort(-pred.plan_probs) if pred is not None else np.arange(10)
        top = set(order[:3].tolist())
        with self.server.atomic():
            for k, cb in enumerate(self.expert_cb):
                cb.value = what == "all" or (what == "top 3" and k in top)

    def _inspect_default_step(self) -> None:
        pred = self.current_prediction()
        if pred is not None and pred.first_collision_step is not None:
            k = int(self.insp_plan.value)
            self.insp_step.value = int(min(pred.first_collision_step[k], 44))

    # --- events, plots -------------------------------------------------------------------

    def _draw_events(self) -> None:
        for b in self.event_btns:
            b.remove()
        self.event_btns = []
        run = self.run
        if not run.events:
            self.events_md.content = "no events in this run"
            return
        self.events_md.content = f"{len(run.events)} events; click one to jump to it"
        with self.events_folder:
            for e in sorted(run.events, key=lambda e: e.start):
                who = f" agent {e.agent}" if e.agent >= 0 else ""
                b = self.server.gui.add_button(f"{e.kind.replace('_', ' ')}{who} @ {e.start}")
                b.on_click(lambda _, e=e: self.jump_to_event(e))
                self.event_btns.append(b)

    def jump_to_event(self, e) -> None:
        with self.lock:
            self.view.selected_agent = e.agent
            idx = int(np.clip(e.start - self.run.frames[0], 0, len(self.run.frames) - 1))
        self.frame_slider.value = idx
        self.request_frame(idx)

    def _draw_plots(self) -> None:
        run = self.run
        x = run.frames.astype(np.float64)
        probs = np.stack([p.plan_probs for p in run.predictions]).T
        cols = expert_rgb(probs.shape[0])
        for p in (self.prob_plot, self.speed_plot):
            if p is not None:
                p.remove()
        marker = np.full_like(x, np.nan)
        with self._plots_folder:
            self.prob_plot = self.server.gui.add_uplot(
                data=(x, marker, *probs),
                series=(
                    {"label": "frame"},
                    NOW_SERIES,
                    *(
                        {"label": f"{k}", "stroke": f"rgb({c[0]},{c[1]},{c[2]})", "width": 1.5}
                        for k, c in enumerate(cols)
                    ),
                ),
                title="plan probability per expert",
                aspect=1.6,
            )
            self.speed_plot = self.server.gui.add_uplot(
                data=(x, marker.copy(), run.sdv[:, 3], run.scene.sdv.speed[0, run.frames]),
                series=(
                    {"label": "frame"},
                    NOW_SERIES,
                    {"label": "SDV speed (m/s)", "stroke": "rgb(255,255,255)", "width": 2},
                    {"label": "logged", "stroke": "rgb(150,150,150)", "width": 1},
                ),
                title="SDV speed",
                aspect=1.6,
            )

    def _mark_plots(self, idx: int) -> None:
        for plot, col in ((self.prob_plot, None), (self.speed_plot, 2)):
            if plot is None:
                continue
            data = list(plot.data)
            marker = np.full_like(data[0], np.nan)
            y = data[col][idx] if col is not None else float(np.max([d[idx] for d in data[2:]]))
            marker[idx] = y
            data[1] = marker
            plot.data = tuple(data)

    # --- what-if ---------------------------------------------------------------------------

    def _whatif_choices(self) -> None:
        run = self.run
        ids = run.scene.agents.ids[run.agents_valid.any(1)]
        self.whatif_dd.options = ("off", "SDV", *(f"agent {int(i)}" for i in ids))

    def _whatif_target(self) -> None:
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        target = self.whatif_dd.value
        if target == "off" or self.run is None:
            self.reset_whatif()
            return
        xy, yaw = self._object_pose(target)
        self.gizmo = self.server.scene.add_transform_controls(
            "/whatif_gizmo",
            scale=4.0,
            active_axes=(True, True, False),
            disable_sliders=True,
            position=(float(xy[0]), float(xy[1]), 0.5),
            wxyz=tuple(wxyz_from_yaw(yaw).tolist()),
        )
        self.gizmo.on_update(
            lambda e: self.drag(
                target,
                np.array(e.target.position[:2]),
                2 * np.arctan2(e.target.wxyz[3], e.target.wxyz[0]),
            )
        )

    def _object_pose(self, target: str) -> tuple[np.ndarray, float]:
        i = self.view.frame
        if target == "SDV":
            return self.run.sdv[i, :2], float(self.run.sdv[i, 2])
        a = int(np.flatnonzero(self.run.scene.agents.ids == int(target.split()[1]))[0])
        return self.run.agents_xy[a, i], float(self.run.agents_yaw[a, i])

    def drag(self, target: str, xy: np.ndarray, yaw: float) -> FramePrediction:
        """Move `target` ("SDV" or "agent ID") at the current frame and re-predict it."""
        t0 = time.perf_counter()
        run = self.run
        i = self.view.frame
        f = int(run.frames[i])
        planner = self.planner_for(run.policy if run.policy else "mincost")
        scene = run.scene
        sdv = run.sdv[i].copy()
        if target == "SDV":
            sdv[:2], sdv[2] = xy, yaw
        else:
            a = int(np.flatnonzero(scene.agents.ids == int(target.split()[1]))[0])
            ag = scene.agents
            d_xy = xy - ag.xy[a, f]
            d_yaw = yaw - ag.yaw[a, f]
            new_xy, new_yaw = ag.xy.copy(), ag.yaw.copy()
            lo = max(0, f - 10)  # move its history with it, so it keeps its motion
            new_xy[a, lo : f + 1] += d_xy
            new_yaw[a, lo : f + 1] += d_yaw
            scene = scene.replace(agents=dataclasses.replace(ag, xy=new_xy, yaw=new_yaw))
        moving = (
            run.scene.sdv.speed[
                0, np.clip(f - 1 - np.arange(planner.features.sdv_history), 0, None)
            ]
            > 0.5
        )
        pred = planner.predict(scene, [f], sdv_states=[sdv], sdv_moving=[moving])[0]
        pred = apply_policy(planner.policy, scene, pred)
        with self.lock:
            self.view.whatif, self.view.whatif_scene, self.view.whatif_sdv = pred, scene, sdv
        self.request_frame(i)
        ms = (time.perf_counter() - t0) * 1e3
        self.whatif_md.content = (
            f"re-predicted frame {f} in {ms:.0f} ms; selected plan {pred.selected}"
        )
        return pred

    def reset_whatif(self) -> None:
        with self.lock:
            self.view.whatif = self.view.whatif_scene = self.view.whatif_sdv = None
        self.whatif_md.content = ""
        if self.gizmo is not None and self.whatif_dd.value == "off":
            self.gizmo.remove()
            self.gizmo = None
        self.request_frame(self.view.frame)

    # --- export -------------------------------------------------------------------------------

    def export_recording(self) -> Path:
        from spn_viz.recording import entity_name, record

        run = self.run
        name = f"{run.scene.id}-{run.mode}-{entity_name(run.policy)}"
        path = record(run, output_file(OUTPUT_DIR, name, ".rrd"))
        self.export_md.content = f"wrote `{path}`"
        return path

    def export_scene(self) -> Path:
        from core.scene_log import write_scene

        path = write_scene(self.scene, output_file(OUTPUT_DIR, self.scene.id, ".mcap"))
        self.export_md.content = f"wrote `{path}`"
        return path

    # --- rendering ------------------------------------------------------------------------------

    def request_frame(self, idx: int) -> None:
        """Ask for frame `idx` to be drawn; only the latest request is drawn."""
        with self._wake:
            self._want = idx
            self._wake.notify()

    def _render_loop(self) -> None:
        marked = True
        while True:
            with self._wake:
                if self._want is None and not marked:
                    # the plots' "now" marker resends the plots' data: only once scrubbing rests
                    self._wake.wait(timeout=0.4)
                    if self._want is None:
                        marked = True
                        try:
                            self._mark_plots(self.view.frame)
                        except Exception as e:
                            self.server.add_notification("spn-viz", f"plots: {e}", color="red")
                        continue
                while self._want is None:
                    self._wake.wait()
                idx, self._want = self._want, None
            try:
                self.render(idx)
                marked = False
            except Exception as e:  # keep drawing later frames
                self.server.add_notification("spn-viz", f"render: {e}", color="red")

    def current_prediction(self) -> FramePrediction | None:
        if self.run is None:
            return None
        if self.view.whatif is not None:
            return self.view.whatif
        return self.run.predictions[min(self.view.frame, len(self.run.predictions) - 1)]

    def _draw_map(self) -> None:
        m = self.scene.map
        lines, cols = [], []
        for e in range(m.num_polylines):
            pts = m.polyline(e)
            lines.append(pts)
            cols.append(np.broadcast_to(MAP_RGB[PolylineKind(int(m.kind[e]))], (len(pts) - 1, 3)))
        seg = polyline_segments(lines, 0.0)
        self.origin = self.scene.sdv.xy[0, 0].copy()
        if len(seg):
            seg[..., :2] -= self.origin
            col = np.concatenate(cols)[:, None].repeat(2, 1).astype(np.uint8)
        else:
            col = np.zeros((0, 2, 3), np.uint8)
        self.map_node.points = seg
        self.map_node.colors = col

    def frame_arrays(self, idx: int) -> dict[str, np.ndarray]:
        """Everything drawn at run frame index `idx`, as arrays (no viser calls)."""
        with self.lock:
            run, view, o = self.run, self.view, self.origin
            idx = int(np.clip(idx, 0, len(run.frames) - 1))
            view.frame = idx
            pred = self.current_prediction()
            scene = view.whatif_scene if view.whatif is not None else run.scene
            sdv = view.whatif_sdv if view.whatif is not None else run.sdv[idx]
            f = int(run.frames[idx])
            ag = scene.agents
            if view.whatif is not None:
                a_xy, a_yaw, a_ok = ag.xy[:, f], ag.yaw[:, f], ag.valid[:, f]
            else:
                a_xy, a_yaw, a_ok = (
                    run.agents_xy[:, idx],
                    run.agents_yaw[:, idx],
                    run.agents_valid[:, idx],
                )
            # boxes: agents, SDV, logged SDV, ghost, inspector SDV and agent, collision markers
            kinds = ag.kind[a_ok]
            h = np.array([HEIGHT[AgentKind(int(k))] for k in kinds], np.float32)
            pos = [np.c_[a_xy[a_ok] - o, h / 2]]
            scl = [np.c_[ag.size[a_ok], h]]
            rot = [wxyz_from_yaw(a_yaw[a_ok])]
            col = [np.array([KIND_RGB[AgentKind(int(k))] for k in kinds], np.uint8).reshape(-1, 3)]
            hl = ag.ids[a_ok] == view.selected_agent
            col[0][hl] = (255, 230, 0)
            opa = [np.ones(len(kinds), np.float32)]
            size = run.scene.sdv.size[0]

            def box(xy, yaw, ln, wd, ht, rgb, alpha):
                pos.append(np.array([[xy[0] - o[0], xy[1] - o[1], ht / 2]]))
                scl.append(np.array([[ln, wd, ht]]))
                rot.append(wxyz_from_yaw(np.array([yaw])))
                col.append(np.array([rgb], np.uint8))
                opa.append(np.array([alpha], np.float32))

            box(sdv[:2], sdv[2], size[0], size[1], 1.6, (255, 255, 255), 1.0)
            box(
                run.scene.sdv.xy[0, f],
                run.scene.sdv.yaw[0, f],
                size[0],
                size[1],
                1.5,
                (200, 200, 200),
                0.25,
            )
            if self.compare is not None and view.whatif is None:
                c = self.compare.sdv[min(idx, len(self.compare.frames) - 1)]
                box(c[:2], c[2], size[0], size[1], 1.55, (255, 120, 255), 0.45)
            n = pred.num_plans
            shown = np.array([self.expert_cb[k].value for k in range(n)])
            steps = pred.first_collision_step
            k = int(self.insp_plan.value)
            s = int(self.insp_step.value)
            box(
                pred.plans_xy[k, s],
                pred.plans_yaw[k, s],
                size[0],
                size[1],
                1.2,
                (255, 255, 255),
                0.5,
            )
            hit = steps < pred.plans_xy.shape[1]
            if hit[k] and pred.colliding_agent[k] >= 0:
                j = int(np.flatnonzero(pred.agent_ids == pred.colliding_agent[k])[0])
                a = int(np.flatnonzero(ag.ids == pred.colliding_agent[k])[0])
                m = int(np.argmax(pred.agent_probs[j]))
                ts = min(s, pred.agent_xy.shape[2] - 1)
                box(
                    pred.agent_xy[j, m, ts],
                    pred.agent_yaw[j, m, ts],
                    *ag.size[a],
                    1.2,
                    (255, 40, 40),
                    0.6,
                )
            for kk in np.flatnonzero(hit & shown):
                p = pred.plans_xy[kk, steps[kk]]
                box(p, 0.0, 0.8, 0.8, 2.5, (255, 30, 30), 1.0)
            # plans: a colour per expert, dimmer when less probable; colliding ones tinted red
            rgb = expert_rgb(n)
            rel = pred.plan_probs / max(pred.plan_probs.max(), 1e-9)
            pc = shade(rgb, rel)
            pc[hit] = (0.5 * pc[hit] + 0.5 * np.array([255, 0, 0])).astype(np.uint8)
            vis = np.flatnonzero(shown)
            start = np.broadcast_to(sdv[:2], (n, 2))
            plan_seg = trajectories_segments(pred.plans_xy[vis] - o, 0.15, start[vis] - o)
            t = pred.plans_xy.shape[1]
            plan_col = np.repeat(pc[vis], t, 0)[:, None].repeat(2, 1)
            sel = pred.selected
            sel_seg = trajectories_segments(pred.plans_xy[sel : sel + 1] - o, 0.2, start[:1] - o)
            # predictions
            if self.pred_cb.value and len(pred.agent_ids):
                probs = pred.agent_probs
                keep = probs >= float(self.pred_floor.value)
                if self.pred_dd.value == "most probable":
                    keep &= probs == probs.max(1, keepdims=True)
                ai, mi = np.nonzero(keep)
                tr = pred.agent_xy[ai, mi] - o
                pr_seg = trajectories_segments(tr, 0.1)
                w = probs[ai, mi]
                pr_col = np.repeat(
                    shade(np.tile([[250, 120, 220]], (len(w), 1)), w), tr.shape[1] - 1, 0
                )
                pr_col = pr_col[:, None].repeat(2, 1)
            else:
                pr_seg, pr_col = np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
            rows = []
            for kk in range(n):
                c = pred.costs[kk] if pred.costs is not None else float("nan")
                tb = (
                    f"t̄={steps[kk]} ({steps[kk] * run.scene.dt:.1f} s)"
                    if hit[kk]
                    else "no collision"
                )
                mark = " **selected**" if kk == sel else ""
                rows.append(f"p={pred.plan_probs[kk]:.2f} cost={c:.2f} {tb}{mark}")
            if hit[k]:
                insp = (
                    f"plan {k}: first collision at step {steps[k]} ({steps[k] * run.scene.dt:.1f} s) "
                    f"with agent {int(pred.colliding_agent[k])}; showing step {s}"
                )
            else:
                insp = f"plan {k}: no predicted collision; showing step {s}"
            return {
                "pos": np.concatenate(pos).astype(np.float32),
                "scale": np.concatenate(scl).astype(np.float32),
                "rot": np.concatenate(rot).astype(np.float32),
                "col": np.concatenate(col).astype(np.uint8),
                "opa": np.concatenate(opa).astype(np.float32),
                "plan_seg": plan_seg,
                "plan_col": plan_col.astype(np.uint8),
                "sel_seg": sel_seg,
                "pred_seg": pr_seg,
                "pred_col": pr_col.astype(np.uint8),
                "rows": rows,
                "insp": insp,
                "sdv": sdv,
                "frame": f,
                "idx": idx,
            }

    def render(self, idx: int) -> float:
        """Draw run frame `idx`; returns the server-side time taken (ms)."""
        if self.run is None:
            return 0.0
        t0 = time.perf_counter()
        d = self.frame_arrays(idx)
        with self.server.atomic():
            self.boxes.batched_positions = d["pos"]
            self.boxes.batched_scales = d["scale"]
            self.boxes.batched_wxyzs = d["rot"]
            self.boxes.batched_colors = d["col"]
            self.boxes.batched_opacities = d["opa"]
            self.plans_node.points = d["plan_seg"]
            self.plans_node.colors = d["plan_col"]
            self.selected_node.points = d["sel_seg"]
            self.pred_node.points = d["pred_seg"]
            self.pred_node.colors = d["pred_col"]
            for md, row in zip(self.expert_md, d["rows"]):
                if md.content != row:
                    md.content = row
            self.insp_md.content = d["insp"]
            if self.follow_cb.value:
                x, y, yaw = d["sdv"][:3]
                x, y = x - self.origin[0], y - self.origin[1]
                for client in self.server.get_clients().values():
                    client.camera.up_direction = (float(np.cos(yaw)), float(np.sin(yaw)), 0.0)
                    client.camera.position = (x - 0.01 * np.cos(yaw), y - 0.01 * np.sin(yaw), 70.0)
                    client.camera.look_at = (x, y, 0.0)
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        return self.last_update_ms


def default_scenes() -> dict[str, str]:
    from core.synth import FAMILIES

    return {f"synth:{i} ({name})": f"synth:{i}" for i, name in enumerate(FAMILIES)}


def scenes_from(uris: list[str], scenes_dir: Path | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for u in uris:
        out[u] = u
    if scenes_dir is not None:
        for p in sorted(Path(scenes_dir).glob("*.mcap")):
            out[p.name] = str(p)
    return out or default_scenes()


def serve(
    scenes: dict[str, str],
    checkpoint: str | None,
    host: str = "127.0.0.1",
    port: int = 8080,
    block: bool = True,
) -> Debugger:
    """Start the debugger on host:port (viser moves to the next free port) and load the first scene."""
    from core.planner import Planner

    server = viser.ViserServer(host=host, port=port, label="spn-viz")
    base = (
        Planner.from_checkpoint(checkpoint, "mincost")
        if checkpoint
        else Planner.from_pretrained("mincost")
    )
    cache: dict[str, Planner] = {}

    def planner_for(policy: str) -> Planner:
        if policy not in cache:
            cache[policy] = base.with_policy(policy)
        return cache[policy]

    app = Debugger(server, scenes, planner_for, checkpoint or "pretrained")
    print(f"spn-viz debugger: http://{host}:{server.get_port()}", flush=True)
    app.load_selected_scene()
    if block:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            server.stop()
    return app
