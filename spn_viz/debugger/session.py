"""One browser tab: its state, its panels, its renderer, its render and play threads."""

from __future__ import annotations

import threading
import time
from urllib.parse import parse_qs, urlencode

import numpy as np
import viser

from core.edits import EditError, PlaceAgent, PlaceSdv, SetLight, SetSdvSpeed, apply_edits
from core.policy import (
    parse_policy,
)
from core.prediction import FramePrediction
from core.sim import FrameInput, Run, run_input
from spn_viz.debugger.common import MODE_LABELS, REST_S, SPEEDS, _plain
from spn_viz.debugger.geometry import ground_point
from spn_viz.debugger.page import KEYS_JS, LINK_JS, link_read_html
from spn_viz.debugger.panels.agents import AgentsPanel
from spn_viz.debugger.panels.events import EventsPanel, ExportPanel
from spn_viz.debugger.panels.inspect import InspectPanel
from spn_viz.debugger.panels.plans import PlansPanel
from spn_viz.debugger.panels.plots import PlotsPanel
from spn_viz.debugger.panels.top import TopPanel
from spn_viz.debugger.panels.triage import TriagePanel
from spn_viz.debugger.panels.why import WhyPanel
from spn_viz.debugger.renderer import Renderer
from spn_viz.debugger.shared import Shared
from spn_viz.debugger.state import State, ViewOptions


def _view_of(query: str) -> tuple:
    """A link's view without its tab and frame (what a tab switch or a seek leaves as is)."""
    q = parse_qs(query)
    return tuple(sorted((k, v[-1]) for k, v in q.items() if k not in ("tab", "frame")))


class Session:
    """One browser tab: its state, its panels, its renderer, its render and play threads."""

    def __init__(self, client: viser.ClientHandle, shared: Shared):
        self.client, self.shared = client, shared
        self.state = State()
        self.lock = threading.RLock()
        self.last_update_ms = 0.0
        self.prepared = (-1, 0.0)  # (run generation, seconds) of the last run prepared ahead
        self.rendered: tuple[int, float] = (-1, 0.0)  # (frame, when) of the last render
        self.slid_at = 0.0  # when the frame slider's last change reached the server
        self._rested: tuple | None = None
        self._link_sent = ""  # the Link field's value as the server last set it
        self._link_read = ""  # the value the page typed in it that the server last read
        self._measure_cb = None  # the scene click callback while measuring
        self.measure_points: list[np.ndarray] = []  # world xy of the points clicked
        self.render_started = 0.0
        self.alive = True
        self._want: tuple | None = None  # (state, run, frame) of the drawing asked for
        self._wake = threading.Condition()
        self.playing = False
        gui = client.gui
        gui.configure_theme(control_width="large", dark_mode=True)
        gui.add_html(KEYS_JS)
        gui.add_html(LINK_JS)
        self._link_read_html = gui.add_html(link_read_html(""))
        self.top = TopPanel(self)
        # (scene label, frame, agent) that the next load of that scene opens at (None: the
        # first scene, the command line's frame); the load takes it with its generation
        self._opening: tuple[str | None, int, int] | None = (
            None if shared.start.frame is None else (None, shared.start.frame, -1)
        )
        self._start: tuple[int, int, int] | None = None  # (generation, frame, agent)
        if shared.start.policy is not None:
            self.top.set_policy(shared.start.policy)
        tabs = gui.add_tab_group()
        built = {}
        panels = [
            ("Plans", PlansPanel),
            ("Why", WhyPanel),
            ("Inspect", InspectPanel),
            ("Agents", AgentsPanel),
            ("Events", EventsPanel),
            ("Plots", PlotsPanel),
        ]
        if shared.triage is not None:
            panels.insert(0, ("Triage", TriagePanel))
        for name, cls in panels:
            tab = tabs.add_tab(name)
            with tab:
                built[name] = cls(self, tab)
            if name == "Events":  # the run's files, under its events: one row of tabs
                with tab, gui.add_folder("Export", expand_by_default=True) as folder:
                    built["Export"] = ExportPanel(self, folder)
        self.plans, self.inspect, self.agents = built["Plans"], built["Inspect"], built["Agents"]
        self.why = built["Why"]
        self.events, self.plots, self.export = built["Events"], built["Plots"], built["Export"]
        self.triage = built.get("Triage")
        self.tab_names = tuple(name for name, _ in panels)
        self.tab = self.tab_names[0]  # the tab open in the page (the page says which)
        self.panels = [
            self.top, self.plans, self.why, self.inspect, self.agents, self.events, self.plots
        ]  # fmt: skip
        self.renderer = Renderer(self)
        threading.Thread(target=self._render_loop, daemon=True).start()
        threading.Thread(target=self._play_loop, daemon=True).start()

    # -- threads and errors --

    def spawn(self, fn, *args) -> None:
        def run():
            try:
                fn(*args)
            except Exception as e:  # shown to the user, never a dead thread in silence
                self.notify(f"{type(e).__name__}: {e}")

        threading.Thread(target=run, daemon=True).start()

    def notify(self, text: str, color: str = "red") -> None:
        try:
            self.client.add_notification("spn-viz", text, color=color, auto_close_seconds=8.0)
        except Exception:  # the tab is gone
            pass

    def close(self) -> None:
        """The tab is gone: stop its threads and drop what it shows (a thread still busy for
        it, such as a run in progress, then holds no frame data of it)."""
        self.alive = False
        self.playing = False
        with self.lock:
            self.state = State(generation=self.state.generation + 1)
        self.renderer.forget()
        with self._wake:
            self._wake.notify()

    # -- loading and running --

    def load_scene(self, label: str) -> None:
        """Show the scene `label` and its run for the current mode and policy."""
        with self.lock:
            self.state.generation += 1
            gen = self.state.generation
            self.state = State(label=label, uri=self.shared.scenes[label], generation=gen)
            opening, self._opening = self._opening, None
            if opening is not None and opening[0] in (None, label):
                self._start = (gen, opening[1], opening[2])
        self.top.loading(label)
        scene = self.shared.scene(self.shared.scenes[label])
        with self.lock:
            if gen != self.state.generation:
                return  # another scene was picked meanwhile
            self.state.scene = scene
        self.renderer.draw_map(scene)
        self.top.scene_loaded(scene)
        self.run_selected(gen)

    def run_selected(self, gen: int | None = None) -> None:
        with self.lock:
            if gen is None:
                self.state.generation += 1
                gen = self.state.generation
            uri, scene = self.state.uri, self.state.scene
        if scene is None:
            return
        mode, policy = self.top.mode(), self.top.policy()
        t0 = time.perf_counter()
        self.top.computing(mode, policy)
        run = self.shared.run(uri, mode, policy, progress=self.top.progress_tick(scene, gen))
        with self.lock:
            if gen != self.state.generation or self.state.uri != uri:
                return  # the user asked for something else meanwhile: drop this result
            first = self.state.run is None
            self.state.run = run
            self.state.whatif = self.state.whatif_scene = self.state.whatif_sdv = None
            self.state.edits, self.state.edited = (), None
            lo, hi = int(run.frames[0]), int(run.frames[-1])
            if first and self._start is not None and self._start[0] == gen:
                # this load was asked to open at a frame (a link, an event, the command line)
                _, frame, agent = self._start
                self.state.frame, self.state.selected_agent = int(np.clip(frame, lo, hi)), agent
                self._start = None
            else:
                self.state.frame = lo if first else int(np.clip(self.state.frame, lo, hi))
            self.state.compare = None
        for p in self.panels:
            p.on_run(run, time.perf_counter() - t0)
        self.agents.update_compare()
        self.show_link(self.state)  # the field names the new view at once, not at rest
        self.redraw()
        self.spawn(self.prepare, run, gen)

    def prepare(self, run: Run, gen: int) -> None:
        """Every frame's plan drawables and plan texts ahead, in the background (the run
        holds every frame's prediction): scrubbing then only assembles and sends. Stops when
        another run is loaded or the tab closes."""
        t0 = time.perf_counter()
        for i, pred in enumerate(run.predictions):
            if gen != self.state.generation or not self.alive:
                return
            pl = self.renderer.prepare(run, i)
            self.plans.texts(run.scene, pred, {c.plan: c for c in pl.collisions})
        self.prepared = (gen, time.perf_counter() - t0)

    def open_at(self, label: str, mode: str, policy: str, frame: int, agent: int = -1) -> None:
        """Load scene `label`'s run under `mode` and `policy` and show scene frame `frame`
        with `agent` selected (what a triage event opens)."""
        self.top.mode_dd.value = next(k for k, v in MODE_LABELS.items() if v == mode)
        self.top.set_policy(policy)
        with self.lock:  # the load started next takes it, never a run already under way
            self._opening = (label, int(frame), int(agent))
        if self.top.scene_dd.value != label:
            self.top.scene_dd.value = label  # its callback loads the scene (and the run)
        else:
            self.spawn(self.load_scene, label)

    def view_link(self, st: State) -> str:
        """The view `st` as a URL query (what the Link field and the page's URL carry)."""
        q = {"scene": st.uri, "mode": st.run.mode, "policy": st.run.policy, "frame": st.frame}
        if st.selected_agent >= 0:
            q["agent"] = st.selected_agent
        q["plan"] = self.inspect.chosen()[0]
        q["tab"] = self.tab
        return urlencode(q)

    def show_link(self, st: State) -> None:
        """The Link field (which the page's URL follows) to the view shown; never over a
        value the page typed there that the server has not read yet (viser sets the field
        before its callback runs on a pool thread: writing over it would make the callback
        read the server's own link, and what the page asked for, lost). Reading it opens it,
        and that shows the link again."""
        link = self.view_link(st)
        with self.lock:
            if self.top.link.value not in (self._link_sent, self._link_read):
                return
            self._link_sent = link
            if self.top.link.value != link:
                self.top.link.value = link

    def link_typed(self) -> None:
        """The page (or the user) typed in the Link field: open what it holds now."""
        with self.lock:
            query = self.top.link.value
            shown = query == self._link_sent  # the view shown: nothing to open
            if not shown:
                self._link_read = query
        self._link_read_html.content = link_read_html(query)  # the page stops retyping it
        if not shown:
            self.open_link(query)

    def open_link(self, query: str) -> None:
        """Open what the Link field was given.

        A query of only `tab` and `frame` is the page's notice (which tab the user opened,
        which frame a plot was clicked at): the tab is taken and the frame sought in the view
        shown, whatever it is by the time the notice arrives. Any other query is a link: one
        of this server's scenes (never another file), a mode, a policy, a frame, the selected
        agent, the inspected plan and the tab open; a link that names anything else is
        refused with one line. A link to the view shown, differing in its tab and frame,
        seeks and switches the tab without loading anything."""
        try:
            q = parse_qs(query, strict_parsing=True, max_num_fields=9)
            q = {k: v[-1] for k, v in q.items()}
            tab = q.get("tab", self.tab)
            if tab not in self.tab_names:
                raise ValueError(f"tab {tab!r} is not one of {', '.join(self.tab_names)}")
            frame = int(q["frame"]) if "frame" in q else None
            notice = set(q) <= {"tab", "frame"}
            if not notice:
                label = next(
                    (lb for lb, u in self.shared.scenes.items() if u == q.get("scene")), None
                )
                if label is None:
                    raise ValueError(f"scene {q.get('scene')!r} is not one of this server's scenes")
                mode = q.get("mode", "closed_loop")
                if mode not in MODE_LABELS.values():
                    raise ValueError(f"unknown mode {mode!r}")
                policy = str(parse_policy(q.get("policy", "mincostcc")))
                agent, plan = int(q.get("agent", -1)), int(q.get("plan", 0))
                if not 0 <= plan < self.shared.num_plans:
                    raise ValueError(f"plan {plan} is not one of 0..{self.shared.num_plans - 1}")
        except Exception as e:
            self.notify(f"link not opened: {_plain(str(e))}")
            return
        self.tab = tab
        if notice or (self._link_sent and _view_of(query) == _view_of(self._link_sent)):
            with self.lock:
                st = self.state
            if st.run is None:
                return  # the run being loaded shows this tab, and its link says so
            if frame is not None and frame != st.frame:
                self.set_frame(frame)  # the slider's callback redraws
            else:
                self.redraw()
            self.show_link(st)
            return
        frame = 0 if frame is None else frame
        self.inspect.plan_dd.value = str(plan)
        self.open_at(label, mode, policy, frame, agent)

    # -- frames --

    def set_frame(self, frame: int) -> None:
        """Go to scene frame `frame` (clamped to the run) and redraw."""
        run = self.state.run
        if run is None:
            return
        frame = int(np.clip(frame, run.frames[0], run.frames[-1]))
        self.top.set_frame(frame)  # fires the slider's callback, which redraws

    def redraw(self, frame: int | None = None) -> None:
        """Draw scene frame `frame` (None: the frame shown when the drawing starts) of the
        run shown now, on the render thread. The request names that run: one that the
        render thread reaches after another run is shown is dropped, so a request made while
        a run was loading never moves the new run's frame (the new run draws itself)."""
        with self._wake:
            st = self.state
            self._want = (st, st.run, frame)
            self._wake.notify()

    def _render_loop(self) -> None:
        rested = True
        while self.alive:
            with self._wake:
                if self._want is None and not rested:
                    self._wake.wait(timeout=REST_S)
                    if self._want is None:
                        rested = True
                        self._safely(self._at_rest)
                        continue
                while self._want is None and self.alive:
                    self._wake.wait()
                want, self._want = self._want, None
            if want is None:
                continue
            self._safely(self.render, want[2], want[:2])
            rested = False

    def _safely(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # keep drawing later frames
            self.notify(f"{fn.__name__}: {type(e).__name__}: {e}")

    def _at_rest(self) -> None:
        with self.lock:
            st = self.state
            if st.run is None:
                return
            pred = st.prediction()
            key = (id(pred), st.frame, self.tab)  # (the Why tab explains once it is open)
        self.show_link(st)  # the Link field and the page's URL, once scrubbing rests
        if key == self._rested:
            return  # nothing the charts show has changed since they were last sent
        self._rested = key
        self.top.show_time(st)
        self.plots.on_rest(st)
        self.plans.on_rest(st, pred)
        self.why.on_rest(st, pred)
        self.inspect.on_rest(st, pred)
        self.agents.on_rest(st)

    def render(self, frame: int | None = None, shown: tuple | None = None) -> float:
        """Draw scene frame `frame` (None: the frame shown) and make it the frame shown;
        nothing when `shown`, the (state, run) the drawing was asked for, is no longer
        what is shown. Returns the server-side time taken (ms)."""
        t0 = self.render_started = time.perf_counter()
        with self.lock:
            st = self.state
            if st.run is None or not self.alive:
                return 0.0
            if shown is not None and (shown[0] is not st or shown[1] is not st.run):
                return 0.0  # asked for before another scene or run was loaded
            frame = st.frame if frame is None else frame
            st.frame = int(np.clip(frame, st.run.frames[0], st.run.frames[-1]))
            pred = st.prediction()
        if pred is not None:
            self.inspect.follow_collision(pred)
        drawn = self.renderer.render(
            st, pred, self.view_options(pred.num_plans), self.top.follow_cb.value
        )
        self.plans.on_frame(st, pred, {c.plan: c for c in drawn.every_collision})
        self.why.on_frame(st, pred)
        self.inspect.on_frame(st, pred)
        self.agents.on_frame(st, pred)
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        self.rendered = (st.frame, time.perf_counter())
        return self.last_update_ms

    def view_options(self, num_plans: int) -> ViewOptions:
        """What the panels ask the scene to show, read once per frame."""
        k, step = self.inspect.chosen()
        st = self.state
        return ViewOptions(
            shown=tuple(bool(v) for v in self.plans.shown(num_plans)),
            inspecting=self.tab == "Inspect",
            inspect_plan=k,
            inspect_step=step,
            predictions=bool(self.agents.pred_cb.value),
            modes=str(self.agents.pred_dd.value),
            floor=float(self.agents.floor.value),
            why=self.why.why_view(st, st.prediction()) if st.run is not None else None,
        )

    # -- what the scene's controls ask of the panels (the renderer knows no panel) --

    def stop_following(self, why: str | None = None) -> None:
        """Untick "Follow the SDV" (a camera move of the user's or the debugger's), saying
        `why` if it was ticked."""
        if self.top.follow_cb.value:
            self.top.follow_cb.value = False
            if why:
                self.notify(why, color="blue")

    def select_agent(self, agent: int) -> None:
        """An agent clicked in the scene: selected, highlighted and labelled."""
        if self._measure_cb is not None:
            return  # a click of a measurement, not a selection
        self.state.selected_agent = agent
        self.agents.whatif_md.content = f"selected agent {agent}"
        self.redraw()

    def measure(self) -> None:
        """Measure: the next two clicks in the scene are measured (a cross at each, the line
        between, its length); pressed again, or once measured, it starts anew (a measurement
        shown is cleared)."""
        if self._measure_cb is not None:
            self.client.scene.remove_click_callback(self._measure_cb)
        self.measure_points = []
        self.renderer.show_measure(np.zeros((0, 2)))
        self._measure_cb = self.client.scene.on_click()(self._measure_click)
        self.top.measure_md.content = "measuring: click two points in the scene"

    def _measure_click(self, event) -> None:
        p = ground_point(event.ray_origin, event.ray_direction)
        if p is None or self._measure_cb is None:
            return
        self.measure_points.append(self.renderer.to_world(p[:2]))
        pts = np.array(self.measure_points)
        if len(pts) < 2:
            self.renderer.show_measure(pts)
            return
        self.client.scene.remove_click_callback(self._measure_cb)
        self._measure_cb = None
        d = float(np.linalg.norm(pts[1] - pts[0]))
        self.renderer.show_measure(pts, f"{d:.1f} m")
        self.top.measure_md.content = f"distance **{d:.2f} m** (Measure again to measure anew)"

    def reset_whatif(self) -> None:
        self.agents.reset()

    # -- edits: the what-if --

    def frame_input(self) -> FrameInput:
        """The planner's input at the frame shown: the what-if's (edited), else the run's."""
        with self.lock:
            st = self.state
            if st.editing:
                return st.edited
            run, i = st.run, st.index()
        ks = self.shared.planner_for(run.policy or "mincost").sdv_history
        return run_input(run, i, ks)

    def add_edit(self, edit) -> FramePrediction | None:
        """One more edit at the frame shown (a new placement of the SDV or an agent, a new
        speed or a light's new state replaces the last of its kind)."""
        with self.lock:
            prior = self.state.edits if self.state.editing else ()

        def same(e) -> bool:
            if isinstance(edit, PlaceAgent):
                return isinstance(e, PlaceAgent) and e.agent_id == edit.agent_id
            if isinstance(edit, SetLight):
                return isinstance(e, SetLight) and e.row == edit.row
            return isinstance(edit, (PlaceSdv, SetSdvSpeed)) and type(e) is type(edit)

        return self.edit(tuple(e for e in prior if not same(e)) + (edit,))

    def edit(self, edits: tuple) -> FramePrediction | None:
        """Re-predict the frame shown with `edits` (`core.edits`, all of this frame's, in
        order) and show it; none: the run's own frame again (Reset)."""
        t0 = time.perf_counter()
        with self.lock:
            st = self.state
            run, gen = st.run, st.generation
            if run is None:
                return None
            i = st.index()
        if not edits:
            with self.lock:
                st.edits, st.edited = (), None
                st.whatif = st.whatif_scene = st.whatif_sdv = None
            self.why.show_edits(())
            self.redraw()
            return None
        planner = self.shared.planner_for(run.policy or "mincost")
        try:
            inp = apply_edits(run_input(run, i, planner.sdv_history), edits)
        except EditError as e:
            self.notify(f"edit not made: {e}")
            return None
        pred = planner.decide(inp.observed, inp.predict(planner))
        with self.lock:
            if gen != self.state.generation or self.state.index() != i:
                return None  # another run or frame meanwhile
            st.edits, st.edited = tuple(edits), inp
            st.whatif, st.whatif_scene, st.whatif_sdv = pred, inp.observed, inp.sdv.copy()
        ms = (time.perf_counter() - t0) * 1e3
        self.agents.whatif_md.content = (
            f"re-predicted frame {inp.frame} in {ms:.0f} ms: plan **{pred.selected}** chosen"
        )
        self.why.show_edits(tuple(edits))
        self.redraw()
        return pred

    def drag(self, target: int, xy, yaw: float) -> None:
        """The what-if gizmo moved `target` (the SDV or an agent id) to `xy`, `yaw` (world)."""
        self.agents.drag(target, xy, yaw)

    def _play_loop(self) -> None:
        while self.alive:
            time.sleep(0.1 / SPEEDS.get(self.top.speed_dd.value, 1.0))
            run = self.state.run
            if self.playing and run is not None:
                if self.state.frame >= int(run.frames[-1]):
                    self.playing = False
                else:
                    self.set_frame(self.state.frame + 1)
