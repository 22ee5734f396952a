"""The viser web debugger: why SafePathNet chose its plan, frame by frame.

Every browser tab is a `Session` with its own state (scene, run, frame, camera, toggles),
its own GUI and its own scene nodes; tabs share only the `Shared` cache of scenes, planners
and runs (a run is computed once, however many tabs ask for it). A session is made of
panels (`TopPanel`: scene, run, playback; `PlansPanel`, `InspectPanel`, `AgentsPanel`,
`EventsPanel`, `PlotsPanel`, `ExportPanel` in tabs) that share the session's state and its
redraw callback, and a `Renderer` that turns `spn_viz.look`'s drawables into batched viser
nodes. One numbering everywhere: the scene's frame.

Scrubbing runs no model (everything per frame comes precomputed from a `Run`); the what-if
gizmo re-predicts one frame. Slider moves are coalesced to the latest by a render thread;
plots, which resend their data, are refreshed only when scrubbing rests.
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlencode

import numpy as np
import viser

from core.fileio import output_file
from core.metrics import evaluate_run
from core.policy import (
    DEFAULT_MARGIN,
    MAX_MARGIN,
    MinCost,
    MinCostCC,
    apply_policy,
    check_margin,
    collision_name,
    parse_policy,
)
from core.prediction import FramePrediction
from core.results import Located, Report
from core.scene import AgentKind, Scene
from core.sim import Run, simulate
from core.sources import load_scene
from core.summary import summarize
from spn_viz import look
from spn_viz.cache import MB, BoundedCache, few_heaps, nbytes, release_memory
from spn_viz.debugger.agent_card import agent_card
from spn_viz.debugger.drawables import (
    LABEL_Z,
    frame_drawables,
    plan_layers,
    polyline_segments,
)
from spn_viz.debugger.moments import KINDS as MOMENTS
from spn_viz.debugger.moments import moments, step_to
from spn_viz.debugger.state import State, ViewOptions
from spn_viz.display import line_rgb

SPEEDS = {"0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0}
MODE_LABELS = {
    "closed loop": "closed_loop",
    "open loop": "open_loop",
    "reactive": "closed_loop_reactive",
}
PLAY_BUTTONS = ("start", "-1", "play/pause", "+1", "end")
FIND_BUTTONS = ("◀ previous", "next ▶")
REST_S = 0.4  # plots refresh once scrubbing rests this long
PLOTLY_CONFIG = {"displayModeBar": False}
MAX_LABELS = 12
OFF, SDV = -2, -1  # what-if targets besides an agent id
# what outlives a tab, each bounded (least recently used goes first): runs (a 24 s scene's
# run is about 20 MB), scenes, the per-frame drawables every tab showing a run shares
# (about 85 KB a frame: 3,000 frames), and planners (one per policy typed)
MAX_RUNS, RUN_BYTES = 32, 768 * MB
MAX_SCENES, SCENE_BYTES = 32, 256 * MB
MAX_DRAWABLES, DRAWABLE_BYTES = 4000, 256 * MB
MAX_PLANNERS = 32
KEYS_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnKeys) { window.__spnKeys = true;
  const click = (t) => { const b = [...document.querySelectorAll('button')]
      .find(b => b.textContent.trim() === t); if (b) b.click(); };
  document.addEventListener('keydown', (e) => {
    const el = document.activeElement;
    if (el && (el.tagName === 'INPUT' || el.tagName === 'TEXTAREA' || el.isContentEditable))
      return;
    // a focused slider keeps its own arrows and Home/End; space still plays and pauses
    if (el && el.getAttribute('role') === 'slider' && e.key !== ' ') return;
    const map = {' ': 'play/pause', 'ArrowLeft': '-1', 'ArrowRight': '+1', 'Home': 'start',
                 'End': 'end'};
    if (map[e.key]) { e.preventDefault(); click(map[e.key]); }
  });
}">"""
# The page's URL and the Link field carry the view (scene, mode, policy, frame, agent,
# plan): once the field exists, a URL query is typed into it (the server restores that
# view); after that the URL follows the field, which the server keeps current.
LINK_JS = """<img src="data:," style="display:none" onerror="
if (!window.__spnLink) { window.__spnLink = true;
  const want = location.search.slice(1);
  const scene = (q) => new URLSearchParams(q).get('scene');
  let tries = 0, typedAt = 0, shown = null;
  const field = () => { const l = [...document.querySelectorAll('label')]
      .find(l => l.textContent.trim() === 'Link');
    return l ? l.closest('div').parentElement.querySelector('input') : null; };
  setInterval(() => {
    const el = field();
    if (!el || !el.value) return;
    const pending = want && tries < 4 && scene(el.value) !== scene(want);
    if (pending) {
      if (Date.now() - typedAt > 2500) { tries += 1; typedAt = Date.now();
        Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set.call(el, want);
        el.dispatchEvent(new Event('input', {bubbles: true})); }
      return; }
    if (el.value !== shown && document.activeElement !== el) {
      shown = el.value; history.replaceState(null, '', '?' + el.value); }
  }, 300);
}">"""


def _plain(text: str, limit: int = 160) -> str:
    """Text from a user's link, safe to show anywhere: letters, digits and a few marks."""
    return re.sub(r"[^\w:.\-/ '=,]", "?", text)[:limit]


def unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) faces of a unit cube centred at the origin."""
    v = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float32
    )
    f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        np.uint32,
    )  # fmt: skip
    return v, f


# --- what every tab shares --------------------------------------------------------------------


@dataclass(frozen=True)
class Start:
    """Where a new tab opens: the first scene's run under `policy` at scene frame `frame`
    (None: the defaults, MinCostCC from the run's first frame)."""

    frame: int | None = None
    policy: str | None = None


class Shared:
    """The scene list, one planner per policy, and the caches of scenes, runs and per-frame
    drawables that every tab shares (each bounded: `MAX_RUNS`, `MAX_SCENES`,
    `MAX_DRAWABLES` and their byte budgets). A run is computed once per (scene URI,
    checkpoint, mode, policy); a tab asking for a run another tab is computing waits for it.
    Nothing here refers to a tab, so a closed tab's session is freed with it."""

    def __init__(
        self,
        scenes: dict[str, str],
        planner_for: Callable[..., object],
        checkpoint_name: str = "pretrained",
        out_dir: Path = Path("recordings"),
        start: Start = Start(),
        triage: list[Located] | None = None,
        ghosts: tuple[str, ...] = (),
    ):
        self.scenes = scenes
        self.start = start
        self.triage = triage  # an evaluation's events, most severe first (`triage_events`)
        # planner_for(policy) is the checkpoint's; planner_for(policy, label) another's,
        # one of `ghosts` (the labels of the checkpoints the Compare ghost can drive)
        self.planner_for = planner_for
        self.checkpoint_name = checkpoint_name
        self.ghosts = tuple(ghosts)
        self.out_dir = Path(out_dir)
        base = planner_for("mincost")
        self.num_plans = int(base.model.cfg.num_plans)  # the model's, never a literal
        self.horizon = int(base.model.cfg.sdv_horizon)
        self._lock = threading.Lock()
        self.scene_cache: BoundedCache[Scene] = BoundedCache(MAX_SCENES, SCENE_BYTES)
        self.runs: BoundedCache[Run] = BoundedCache(MAX_RUNS, RUN_BYTES)
        # (prediction, its drawables): the prediction is the run's, counted there
        self.drawables: BoundedCache[tuple] = BoundedCache(
            MAX_DRAWABLES, DRAWABLE_BYTES, size=lambda hit: nbytes(hit[1:])
        )
        self._busy: dict[tuple, threading.Event] = {}

    def scene(self, uri: str) -> Scene:
        hit = self.scene_cache.get(uri)
        if hit is None:
            hit = self.scene_cache.put(uri, load_scene(uri))
        return hit

    def cached_run(self, uri: str, mode: str, policy: str) -> Run | None:
        return self.runs.get((uri, self.checkpoint_name, mode, policy))

    def run(
        self, uri: str, mode: str, policy: str, progress=None, checkpoint: str | None = None
    ) -> Run:
        """The run of `uri` under `mode` and `policy` (cached), driven by this debugger's
        checkpoint or, given its label, one of the `ghosts`."""
        key = (uri, checkpoint or self.checkpoint_name, mode, policy)
        while True:
            with self._lock:
                hit = self.runs.get(key)
                if hit is not None:
                    return hit
                wait = self._busy.get(key)
                if wait is None:
                    self._busy[key] = threading.Event()
                    break
            wait.wait()
        try:
            scene = self.scene(uri)
            planner = (
                self.planner_for(policy)
                if checkpoint is None
                else self.planner_for(policy, checkpoint)
            )
            run = simulate(scene, planner, mode, progress=progress)
            run = dataclasses.replace(run, events=evaluate_run(run).events)
            return self.runs.put(key, run)
        finally:
            with self._lock:
                self._busy.pop(key).set()


# --- one tab ------------------------------------------------------------------------------------


class Session:
    """One browser tab: its state, its panels, its renderer, its render and play threads."""

    def __init__(self, client: viser.ClientHandle, shared: Shared):
        self.client, self.shared = client, shared
        self.state = State()
        self.lock = threading.RLock()
        self.last_update_ms = 0.0
        self.rendered: tuple[int, float] = (-1, 0.0)  # (frame, when) of the last render
        self.slid_at = 0.0  # when the frame slider's last change reached the server
        self._rested: tuple | None = None
        self.render_started = 0.0
        self.alive = True
        self._want: int | None = None
        self._wake = threading.Condition()
        self.playing = False
        gui = client.gui
        gui.configure_theme(control_width="large", dark_mode=True)
        gui.add_html(KEYS_JS)
        gui.add_html(LINK_JS)
        self.top = TopPanel(self)
        self._start_frame = shared.start.frame
        self._start_agent = -1
        self._start_uri: str | None = None  # the scene the start frame is for (None: the first)
        if shared.start.policy is not None:
            self.top.set_policy(shared.start.policy)
        tabs = gui.add_tab_group()
        built = {}
        panels = [
            ("Plans", PlansPanel),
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
        self.events, self.plots, self.export = built["Events"], built["Plots"], built["Export"]
        self.triage = built.get("Triage")
        self.panels = [self.top, self.plans, self.inspect, self.agents, self.events, self.plots]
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
            lo, hi = int(run.frames[0]), int(run.frames[-1])
            if (
                first and self._start_frame is not None and self._start_uri in (None, uri)
            ):  # opened at a given frame of this scene, once
                self.state.frame, self._start_frame = int(np.clip(self._start_frame, lo, hi)), None
                self.state.selected_agent, self._start_agent = self._start_agent, -1
            else:
                self.state.frame = lo if first else int(np.clip(self.state.frame, lo, hi))
            self.state.compare = None
        for p in self.panels:
            p.on_run(run, time.perf_counter() - t0)
        self.agents.update_compare()
        self.redraw()
        self.spawn(self.renderer.prepare, run, gen)

    def open_at(self, label: str, mode: str, policy: str, frame: int, agent: int = -1) -> None:
        """Load scene `label`'s run under `mode` and `policy` and show scene frame `frame`
        with `agent` selected (what a triage event opens)."""
        self.top.mode_dd.value = next(k for k, v in MODE_LABELS.items() if v == mode)
        self.top.set_policy(policy)
        self._start_frame, self._start_agent = int(frame), int(agent)
        self._start_uri = self.shared.scenes[label]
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
        return urlencode(q)

    def open_link(self, query: str) -> None:
        """Open the view a link names: one of this server's scenes (never another file),
        a mode, a policy, a frame, the selected agent and the inspected plan. A link that
        names anything else is refused with one line."""
        try:
            q = parse_qs(query, strict_parsing=True, max_num_fields=8)
            q = {k: v[-1] for k, v in q.items()}
            label = next((lb for lb, u in self.shared.scenes.items() if u == q.get("scene")), None)
            if label is None:
                raise ValueError(f"scene {q.get('scene')!r} is not one of this server's scenes")
            mode = q.get("mode", "closed_loop")
            if mode not in MODE_LABELS.values():
                raise ValueError(f"unknown mode {mode!r}")
            policy = str(parse_policy(q.get("policy", "mincostcc")))
            frame, agent = int(q.get("frame", 0)), int(q.get("agent", -1))
            plan = int(q.get("plan", 0))
            if not 0 <= plan < self.shared.num_plans:
                raise ValueError(f"plan {plan} is not one of 0..{self.shared.num_plans - 1}")
        except Exception as e:
            self.notify(f"link not opened: {_plain(str(e))}")
            return
        self.inspect.plan_dd.value = str(plan)
        self.open_at(label, mode, policy, frame, agent)

    # -- frames --

    def set_frame(self, frame: int) -> None:
        """Go to scene frame `frame` (clamped to the run) and redraw."""
        run = self.state.run
        if run is None:
            return
        frame = int(np.clip(frame, run.frames[0], run.frames[-1]))
        self.top.frame_slider.value = frame  # fires the slider's callback, which redraws

    def redraw(self, frame: int | None = None) -> None:
        with self._wake:
            self._want = self.state.frame if frame is None else frame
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
            self._safely(self.render, want)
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
            key = (id(pred), st.frame)
        if key == self._rested:
            return  # nothing the charts show has changed since they were last sent
        self._rested = key
        self.top.show_time(st)
        link = self.view_link(st)  # the Link field and the page's URL, once scrubbing rests
        if self.top.link.value != link:
            self.top.link.value = link
        self.plots.on_rest(st)
        self.plans.on_rest(st, pred)
        self.inspect.on_rest(st, pred)
        self.agents.on_rest(st)

    def render(self, frame: int) -> float:
        """Draw scene frame `frame`; returns the server-side time taken (ms)."""
        t0 = self.render_started = time.perf_counter()
        with self.lock:
            st = self.state
            if st.run is None or not self.alive:
                return 0.0
            st.frame = int(np.clip(frame, st.run.frames[0], st.run.frames[-1]))
            pred = st.prediction()
        if pred is not None:
            self.inspect.follow_collision(pred)
        drawn = self.renderer.render(
            st, pred, self.view_options(pred.num_plans), self.top.follow_cb.value
        )
        self.plans.on_frame(st, pred, {c.plan: c for c in drawn.every_collision})
        self.inspect.on_frame(st, pred)
        self.agents.on_frame(st, pred)
        self.last_update_ms = (time.perf_counter() - t0) * 1e3
        self.rendered = (st.frame, time.perf_counter())
        return self.last_update_ms

    def view_options(self, num_plans: int) -> ViewOptions:
        """What the panels ask the scene to show, read once per frame."""
        k, step = self.inspect.chosen()
        return ViewOptions(
            shown=tuple(bool(v) for v in self.plans.shown(num_plans)),
            inspect_plan=k,
            inspect_step=step,
            predictions=bool(self.agents.pred_cb.value),
            modes=str(self.agents.pred_dd.value),
            floor=float(self.agents.floor.value),
        )

    def _play_loop(self) -> None:
        while self.alive:
            time.sleep(0.1 / SPEEDS.get(self.top.speed_dd.value, 1.0))
            run = self.state.run
            if self.playing and run is not None:
                if self.state.frame >= int(run.frames[-1]):
                    self.playing = False
                else:
                    self.set_frame(self.state.frame + 1)


# --- panels -----------------------------------------------------------------------------------


class Panel:
    """A group of controls of one session; `container` is where it adds elements later
    (its tab), as GUI calls from other threads have no container of their own."""

    def __init__(self, session: Session, container=None):
        self.s = session
        self.gui = session.client.gui
        self.container = container

    def on_run(self, run: Run, seconds: float) -> None:
        pass


class TopPanel(Panel):
    """Always visible: the scene, the run (mode, policy), and playback."""

    def __init__(self, session: Session):
        super().__init__(session)
        g = self.gui
        labels = tuple(session.shared.scenes)
        with g.add_folder("Scene and run"):
            self.scene_dd = g.add_dropdown("Scene", labels)
            self.scene_md = g.add_markdown("")
            self.mode_dd = g.add_dropdown("Mode", tuple(MODE_LABELS), initial_value="closed loop")
            self.policy_dd = g.add_dropdown(
                "Policy",
                ("MinCostCC", "MinCostCC (agents only)", "MinCost", "fixed expert"),
                initial_value="MinCostCC",
            )
            self.alpha_num = g.add_number("MinCostCC α", 0.05, min=0.0, max=10.0, step=0.01)
            self.margin_num = g.add_number(
                "Check margin (m)",
                DEFAULT_MARGIN,
                min=0.0,
                max=MAX_MARGIN,
                step=0.05,
                hint="the SDV's box grows this much on every side in MinCostCC's collision "
                "check (0: the paper's exact check)",
            )
            self.expert_num = g.add_number(
                "Expert k", 0, min=0, max=session.shared.num_plans - 1, step=1, visible=False
            )
            self.run_btn = g.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
            self.progress = g.add_progress_bar(0.0, visible=False)
            self.run_md = g.add_markdown("")
            self.link = g.add_text(
                "Link",
                "",
                hint="this view as the page's URL query: open the page with it, or reload, to "
                "come back here",
            )
        self.playback = g.add_folder("Playback")
        self.frame_slider = self._slider(0, 1, 0, None)
        with self.playback:
            self.time_md = g.add_markdown("")  # the frame and its time, under the slider
            self.play_btns = g.add_button_group("Play", PLAY_BUTTONS)
            self.speed_dd = g.add_dropdown("Speed", tuple(SPEEDS), initial_value="1x")
            self.follow_cb = g.add_checkbox("Follow the SDV", True)
            self.fit_btn = g.add_button("Frame the collision", icon=viser.Icon.FOCUS_2)
            self.keys_md = g.add_markdown("keys: space play/pause, ←/→ step, Home/End")
            # the frames that matter: each label maps to its kind once
            self._find = {text: kind for kind, text in MOMENTS.items()}
            self.find_dd = g.add_dropdown(
                "Find", tuple(self._find), initial_value=MOMENTS["overrides"]
            )
            self.find_btns = g.add_button_group("Go to", FIND_BUTTONS)
            self.find_md = g.add_markdown("")
            self._moments: dict[str, np.ndarray] = {}
        s = session
        self.scene_dd.on_update(lambda _: s.spawn(s.load_scene, self.scene_dd.value))
        self.link.on_update(
            lambda e: e.client is not None and s.spawn(s.open_link, self.link.value)
        )
        self.run_btn.on_click(lambda _: s.spawn(s.run_selected))
        self.policy_dd.on_update(lambda _: self._policy_fields())
        self.play_btns.on_click(lambda e: self._playback(e.target.value))
        self.fit_btn.on_click(lambda _: s.renderer.frame_collision())
        self.find_dd.on_update(lambda _: self._show_moments())
        self.find_btns.on_click(lambda e: self._go(e.target.value == FIND_BUTTONS[1]))
        self.follow_cb.on_update(lambda _: s.redraw())

    def _slider(self, lo: int, hi: int, value: int, marks):
        """The frame slider (scene frames), with the run's events as marks on the timeline."""
        old = getattr(self, "frame_slider", None)
        order = old.order if old is not None else None
        if old is not None:
            old.remove()
        with self.playback:
            h = self.gui.add_slider(
                "Frame", min=lo, max=hi, step=1, initial_value=value, marks=marks, order=order
            )
        h.on_update(lambda _: self._slid())
        return h

    def _policy_fields(self) -> None:
        self.alpha_num.visible = self.policy_dd.value.startswith("MinCostCC")
        self.margin_num.visible = self.alpha_num.visible
        self.expert_num.visible = self.policy_dd.value == "fixed expert"

    def show_time(self, st: State) -> None:
        """The shown frame and its scene time, beside the run's span."""
        run = st.run
        dt = run.scene.dt
        lo, hi = int(run.frames[0]), int(run.frames[-1])
        text = (
            f"frame **{st.frame}** · **{st.frame * dt:.1f} s** (run: frames {lo}–{hi}, "
            f"{lo * dt:.1f}–{hi * dt:.1f} s)"
        )
        if self.time_md.content != text:
            self.time_md.content = text

    def _slid(self) -> None:
        self.s.slid_at = time.perf_counter()
        self.s.state.frame = int(self.frame_slider.value)
        self.s.redraw(int(self.frame_slider.value))

    def mode(self) -> str:
        return MODE_LABELS[self.mode_dd.value]

    def set_policy(self, policy: str) -> None:
        """Show `policy` (a policy name) in the policy controls."""
        from core.policy import FixedExpert, MinCost, MinCostCC

        p = parse_policy(policy)
        if isinstance(p, MinCost):
            self.policy_dd.value = "MinCost"
        elif isinstance(p, FixedExpert):
            self.policy_dd.value = "fixed expert"
            self.expert_num.value = p.k
        else:
            assert isinstance(p, MinCostCC)
            self.policy_dd.value = "MinCostCC" if p.obstacles else "MinCostCC (agents only)"
            self.alpha_num.value = p.alpha
            self.margin_num.value = p.margin
        self._policy_fields()

    def policy(self) -> str:
        p = self.policy_dd.value
        if p == "MinCost":
            return "mincost"
        if p == "fixed expert":
            return f"fixed:{int(self.expert_num.value)}"
        name = "mincostcc-agents" if p == "MinCostCC (agents only)" else "mincostcc"
        return self.mincostcc(name)

    def mincostcc(self, name: str = "mincostcc") -> str:
        """The MinCostCC policy name with the controls' α and check margin."""
        return str(
            MinCostCC(
                float(self.alpha_num.value),
                name == "mincostcc",
                float(np.clip(self.margin_num.value, 0.0, MAX_MARGIN)),
            )
        )

    def loading(self, label: str) -> None:
        self.scene_md.content = f"loading **{look.md_text(label)}** …"
        self.run_md.content = ""
        self.s.playing = False

    def scene_loaded(self, scene: Scene) -> None:
        info = summarize(scene)
        kinds = ", ".join(f"{k} {v}" for k, v in info["agent_kinds"].items() if v)
        empty = " **(no map in this scene)**" if scene.map.num_polylines == 0 else ""
        self.scene_md.content = (
            f"{look.md_code(scene.id)} ({look.md_text(scene.source)}): {info['duration_s']:.1f} s, "
            f"{info['num_agents']} agents ({kinds}){empty}"
        )

    def computing(self, mode: str, policy: str) -> None:
        self.run_md.content = f"running {look.md_text(mode)}, {look.md_code(policy)} …"

    def progress_tick(self, scene: Scene, gen: int):
        total, done = scene.num_frames, [0]
        self.progress.value, self.progress.visible = 0.0, True

        def tick(n):
            done[0] += n
            if done[0] % 10 == 0 and gen == self.s.state.generation:
                self.progress.value = min(100.0, 100.0 * done[0] / total)

        return tick

    def on_run(self, run: Run, seconds: float) -> None:
        self.progress.visible = False
        lo, hi = int(run.frames[0]), int(run.frames[-1])
        marks = tuple(sorted({(int(e.start), "▲") for e in run.events})) + (
            (lo, str(lo)),
            (hi, str(hi)),
        )
        self.frame_slider = self._slider(lo, hi, self.s.state.frame, marks)
        self.run_md.content = (
            f"{look.md_text(run.mode)}, {look.md_code(run.policy)}: frames {lo}–{hi}, "
            f"{len(run.events)} events "
            f"({seconds:.1f} s)"
        )
        self._moments = moments(run)
        self._show_moments()

    def _show_moments(self) -> None:
        kind = self._find[self.find_dd.value]
        at = self._moments.get(kind, np.zeros(0, np.int64))
        self.find_md.content = f"**{len(at)}** frames where {MOMENTS[kind]}" + (
            f" (first {int(at[0])}, last {int(at[-1])})" if len(at) else ""
        )

    def _go(self, forward: bool) -> None:
        """To the next (or previous) frame of the kind the Find dropdown names."""
        s = self.s
        at = self._moments.get(self._find[self.find_dd.value], np.zeros(0, np.int64))
        to = step_to(at, s.state.frame, forward)
        if to is None:
            s.notify(f"no {'later' if forward else 'earlier'} frame where {self.find_dd.value}",
                     color="blue")  # fmt: skip
            return
        s.playing = False
        s.set_frame(to)

    def _playback(self, what: str) -> None:
        s = self.s
        if s.state.run is None:
            return
        if what == "play/pause":
            s.playing = not s.playing
        elif what in ("-1", "+1"):
            s.playing = False
            s.set_frame(s.state.frame + (1 if what == "+1" else -1))
        elif what == "start":
            s.set_frame(int(s.state.run.frames[0]))
        elif what == "end":
            s.set_frame(int(s.state.run.frames[-1]))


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
        hits = hits or {}
        scene = st.whatif_scene if st.whatif is not None else st.run.scene
        why = self.why(st, pred, hits)
        if why != self.why_md.content:
            self.why_md.content = why
        n, t = pred.plans_xy.shape[:2]
        rgb = look.expert_rgb(n)
        steps = pred.first_collision_step
        rows = []
        for k in np.argsort(-pred.plan_probs):
            hit = steps[k] < t
            tb = (
                look.collision_text(scene, hits[k], st.scene.dt)
                if k in hits
                else (f"step {int(steps[k]) + 1}" if hit else "—")
            )
            sel = k == pred.selected
            style = "font-weight:700;background:#333" if sel else ""
            rows.append(
                f"<tr style='{style}'><td><span style='color:{look.hex_rgb(rgb[k])};"
                f"font-size:16px'>■</span> {k}</td><td>{pred.plan_probs[k]:.3f}</td>"
                f"<td>{pred.costs[k]:+.3f}</td><td style='color:{'#ff5050' if hit else '#aaa'}'>"
                f"{tb}</td><td>{'◀ chosen' if sel else ''}</td></tr>"
            )
        html = (
            "<table style='width:100%;font-size:12px;border-collapse:collapse'>"
            "<tr style='color:#aaa'><th align=left>expert</th><th align=left>p</th>"
            "<th align=left>cost</th><th align=left>first collision</th><th></th></tr>"
            + "".join(rows)
            + "</table>"
        )
        if html != self._html:  # the table is resent only when it changes
            self.table.content = self._html = html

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

    def why(self, st: State, pred: FramePrediction, hits: dict | None = None) -> str:
        """One paragraph: the chosen plan, its probability rank and collision (what, when,
        where on the SDV), its winning margin in cost, and what MinCostCC's α would have to
        be for another choice."""
        hits = hits or {}
        scene = st.whatif_scene if st.whatif is not None else st.run.scene
        policy = parse_policy(pred.policy or "mincost")
        k, t = pred.selected, pred.plans_xy.shape[1]
        rank = int((pred.plan_probs > pred.plan_probs[k]).sum()) + 1
        step = int(pred.first_collision_step[k])
        if k in hits:
            hit = f"first collision with {look.collision_text(scene, hits[k], st.scene.dt)}"
        elif step < t:
            hit = f"first collision at {(step + 1) * st.scene.dt:.1f} s"
        else:
            hit = "no predicted collision"
        text = (
            f"**chosen: plan {k}** (`{policy}`): p={pred.plan_probs[k]:.3f}, rank {rank} of "
            f"{pred.num_plans} by probability; {hit}"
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

        sdv = st.whatif_sdv if st.whatif is not None else st.run.sdv[st.index()]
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

    def drag(self, target: int, xy: np.ndarray, yaw: float) -> FramePrediction:
        """Move `target` (`SDV` or an agent id) to `xy` (world metres) and `yaw` at the
        current frame and re-predict."""
        s = self.s
        t0 = time.perf_counter()
        with s.lock:
            st = s.state
            run, i = st.run, st.index()
        f = int(run.frames[i])
        planner = s.shared.planner_for(run.policy or "mincost")
        scene = run.scene
        sdv = run.sdv[i].copy()
        if target == SDV:
            sdv[:2], sdv[2] = xy, yaw
        else:
            a = int(np.flatnonzero(scene.agents.ids == target)[0])
            ag = scene.agents
            d_xy, d_yaw = xy - ag.xy[a, f], yaw - ag.yaw[a, f]
            new_xy, new_yaw = ag.xy.copy(), ag.yaw.copy()
            lo = max(0, f - 10)  # its history moves with it, so it keeps its motion
            new_xy[a, lo : f + 1] += d_xy
            new_yaw[a, lo : f + 1] += d_yaw
            scene = scene.replace(agents=dataclasses.replace(ag, xy=new_xy, yaw=new_yaw))
            s.state.selected_agent = target
        back = np.arange(1, planner.features.sdv_history + 1)  # the run's own past speeds
        logged = run.scene.sdv.speed[0, np.clip(f - back, 0, None)]
        speeds = np.where(i - back >= 0, run.sdv[np.clip(i - back, 0, None), 3], logged)
        pred = planner.predict(scene, [f], sdv_states=[sdv], sdv_speeds=[speeds])[0]
        pred = apply_policy(planner.policy, scene, pred)
        with s.lock:
            s.state.whatif, s.state.whatif_scene, s.state.whatif_sdv = pred, scene, sdv
        s.redraw()
        ms = (time.perf_counter() - t0) * 1e3
        self.whatif_md.content = (
            f"re-predicted frame {f} in {ms:.0f} ms: plan **{pred.selected}** chosen"
        )
        return pred

    def reset(self) -> None:
        s = self.s
        with s.lock:
            s.state.whatif = s.state.whatif_scene = s.state.whatif_sdv = None
        self.whatif_md.content = ""
        if self.target() != OFF:
            s.renderer.place_gizmo(self.target())
        s.redraw()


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


class EventsPanel(Panel):
    """The run's metric events; a click jumps to the event's first frame and selects its agent."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        self.md = self.gui.add_markdown("")
        self.folder = self.gui.add_folder("Jump to", expand_by_default=True)
        self.buttons: list = []

    def on_run(self, run: Run, seconds: float) -> None:
        for b in self.buttons:
            b.remove()
        self.buttons = []
        if not run.events:
            self.md.content = "no events in this run"
            return
        self.md.content = f"{len(run.events)} events (scene frames); click one to jump to it"
        with self.folder:
            for e in sorted(run.events, key=lambda e: e.start):
                who = f" agent {e.agent}" if e.agent >= 0 else ""
                b = self.gui.add_button(f"{e.kind.replace('_', ' ')}{who} @ {e.start}")
                b.on_click(lambda _, e=e: self.jump(e))
                self.buttons.append(b)

    def jump(self, e) -> None:
        self.s.state.selected_agent = e.agent
        self.s.set_frame(int(e.start))
        self.s.redraw(int(e.start))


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
        fs = go.Figure()
        fs.add_scatter(
            x=x, y=run.sdv[:, 3], mode="lines", name="SDV", line={"color": "#ffffff", "width": 2}
        )
        fs.add_scatter(
            x=x, y=run.scene.sdv.speed[0, run.frames], mode="lines", name="logged",
            line={"color": "#999999", "width": 1, "dash": "dot"},
        )  # fmt: skip
        fs.update_layout(title={"text": "SDV speed (m/s)", "font": {"size": 12}}, **layout)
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


class ExportPanel(Panel):
    """The run as a rerun recording and the scene as an MCAP scene log: written under the
    server's output folder and sent to the browser as a download."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        self.rrd_btn = g.add_button("Run as rerun recording (.rrd)", icon=viser.Icon.DOWNLOAD)
        self.mcap_btn = g.add_button("Scene as MCAP scene log", icon=viser.Icon.DOWNLOAD)
        self.md = g.add_markdown("")
        self.rrd_btn.on_click(lambda _: session.spawn(self.export_recording))
        self.mcap_btn.on_click(lambda _: session.spawn(self.export_scene))

    def _send(self, path: Path) -> Path:
        self.md.content = f"wrote {look.md_code(path)} on the server; your browser downloads it"
        self.s.client.send_file_download(path.name, path.read_bytes(), save_immediately=True)
        return path

    def export_recording(self) -> Path:
        from spn_viz.recording import entity_name, record

        run = self.s.state.run
        name = f"{run.scene.id}-{run.mode}-{entity_name(run.policy)}"
        return self._send(record(run, output_file(self.s.shared.out_dir, name, ".rrd")))

    def export_scene(self) -> Path:
        from core.scene_log import write_scene

        scene = self.s.state.scene
        return self._send(write_scene(scene, output_file(self.s.shared.out_dir, scene.id, ".mcap")))


# --- drawing ------------------------------------------------------------------------------------


class Renderer:
    """A session's scene nodes, all batched, drawn relative to the scene's first SDV position
    (`origin`): world -> scene is `xy - origin`, and every placement (the gizmo included)
    goes through `to_scene` / `to_world`."""

    def __init__(self, session: Session):
        self.s = session
        sc = session.client.scene
        sc.set_up_direction("+z")
        self.origin = np.zeros(2)
        e3, e2 = np.zeros((0, 2, 3), np.float32), np.zeros((0, 3), np.float32)

        def lines(name, thickness):
            # Every line node is created with a per-vertex colour array (empty here), never
            # with one colour: viser's client (Line.tsx) builds a line's LineMaterial once,
            # and one created with a single colour compiles its shader without vertex
            # colours; per-vertex colours given later flip `material.vertexColors` without
            # `needsUpdate`, so three.js keeps the old program and the line draws in its
            # base colour, white (tests/test_ui.py reads the pixels).
            return sc.add_line_segments(
                name, e3, np.zeros((0, 2, 3), np.uint8), thickness=thickness,
                thickness_units="screen",
            )  # fmt: skip

        self.map_node = lines("/map", 1.5)
        self.lights = lines("/lights", 7.0)
        self.predictions = lines("/predictions", 1.5)
        self.plans = lines("/plans", 3.0)
        self.selected_under = lines("/plan_selected_under", 10.0)
        self.selected = lines("/plan_selected", 5.0)
        # collision rings, the inspector's outlines and the heading cues: one node
        self.overlays = lines("/overlays", 2.5)
        # first collisions: a red dot where the two boxes meet
        self.hit_points = sc.add_point_cloud(
            "/collision_points", e2, e2.astype(np.uint8), point_size=0.3, point_shape="circle"
        )
        self.dots = sc.add_point_cloud(
            "/plan_dots", e2, e2.astype(np.uint8), point_size=0.45, point_shape="circle"
        )
        v, f = unit_box()
        self.boxes = sc.add_batched_meshes_simple(
            "/boxes", v, f,
            batched_wxyzs=np.zeros((0, 4), np.float32),
            batched_positions=e2, batched_scales=e2,
            batched_colors=np.zeros((0, 3), np.uint8),
            batched_opacities=np.zeros(0, np.float32),
            lod="off", cast_shadow=False, receive_shadow=False,
        )  # fmt: skip
        self.boxes.on_click(self._clicked)
        self.labels = [
            sc.add_label(f"/labels/{i}", "", visible=False, font_screen_scale=0.8)
            for i in range(MAX_LABELS)
        ]
        self.gizmo = None
        self._sent: dict[tuple, np.ndarray] = {}
        self._label_state: dict[int, tuple] = {}
        self._lights = (np.zeros((0, 2, 2)), np.zeros(0, np.int64))
        self._agent_boxes = np.zeros((0, 5))
        self._agent_ids = np.zeros(0, np.int64)

    def forget(self) -> None:
        """Drop the copies of what was last sent (the tab is closed)."""
        self._sent.clear()
        self._label_state.clear()
        self._agent_boxes, self._agent_ids = np.zeros((0, 5)), np.zeros(0, np.int64)

    def to_scene(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, np.float64) - self.origin

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, np.float64) + self.origin

    def draw_map(self, scene: Scene) -> None:
        self.origin = scene.sdv.xy[0, 0].copy()
        self._lights = look.light_geometry(scene)
        polys, cols = look.map_polylines(scene)
        seg, owner = polyline_segments([self.to_scene(p) for p in polys], 0.0)
        with self.s.client.atomic():  # colours first: the points then take them
            self.map_node.points = seg
            self.map_node.colors = (
                line_rgb(cols)[owner][:, None].repeat(2, 1)
                if len(seg)
                else np.zeros((0, 2, 3), np.uint8)
            )

    # -- per frame --

    def render(self, st: State, pred: FramePrediction, view: ViewOptions, follow: bool):
        """Draw what `frame_drawables` says the frame shows; only what changed is sent."""
        d = frame_drawables(
            st, pred, view, self.origin, self._lights, line_rgb, self.s.shared.drawables
        )
        self._agent_boxes, self._agent_ids = d.agent_boxes, d.agent_ids
        layers = (
            (self.plans, d.plans),
            (self.selected_under, d.selected_under),
            (self.selected, d.selected),
            (self.predictions, d.predictions),
            (self.lights, d.lights),
            (self.overlays, d.overlays),
        )
        with self.s.client.atomic():
            put = self._put  # colours before points: each node takes both at once
            put(self.boxes, "batched_positions", d.box_positions, np.float32)
            put(self.boxes, "batched_scales", d.box_scales, np.float32)
            put(self.boxes, "batched_wxyzs", d.box_wxyzs, np.float32)
            put(self.boxes, "batched_colors", d.box_rgb, np.uint8)
            put(self.boxes, "batched_opacities", d.box_opacity, np.float32)
            for node, layer in layers:
                put(node, "colors", layer.colors, np.uint8)
            put(self.dots, "colors", d.dot_rgb, np.uint8)
            put(self.hit_points, "colors", d.hit_rgb, np.uint8)
            for node, layer in layers:
                put(node, "points", layer.points, np.float32)
            put(self.dots, "points", d.dots, np.float32)
            put(self.hit_points, "points", d.hits, np.float32)
            self._labels(d.labels)
            if follow:
                self._camera(*d.follow)
        return d

    def prepare(self, run: Run, gen: int) -> None:
        """Compute every frame's plan drawables ahead (0.5 ms a frame), as the run itself
        holds every frame's prediction: scrubbing then only assembles and sends."""
        for i, pred in enumerate(run.predictions):
            if gen != self.s.state.generation or not self.s.alive:
                return
            plan_layers(run.scene, pred, run.sdv[i], self.origin, line_rgb, self.s.shared.drawables)

    def _put(self, handle, attr: str, value: np.ndarray, dtype) -> None:
        """Set a node property only when it changed since the last frame (unchanged layers,
        such as the lights between phases, cost nothing)."""
        value = np.ascontiguousarray(value, dtype)
        key = (id(handle), attr)
        last = self._sent.get(key)
        if last is not None and last.shape == value.shape and np.array_equal(last, value):
            return
        self._sent[key] = value
        setattr(handle, attr, value)

    def _labels(self, labels) -> None:
        """The frame's labels on the pool of label nodes (only changes are sent)."""
        for i, lab in enumerate(self.labels):
            if i < len(labels):
                xy = self.to_scene(labels[i].world_xy)
                text, pos = labels[i].text, (float(xy[0]), float(xy[1]), LABEL_Z)
                if self._label_state.get(i) != (text, pos):
                    lab.text, lab.position = text, pos
                    self._label_state[i] = (text, pos)
                if not lab.visible:
                    lab.visible = True
            elif lab.visible:
                lab.visible = False

    # -- camera --

    def _camera(self, centre_xy: np.ndarray, heading: float, height_m: float) -> None:
        """Look straight down at `centre_xy` from the height that shows `height_m` metres top
        to bottom, `heading` pointing up the screen.

        The pose goes to the browser as viser's three camera messages; the server-side
        camera state follows from the browser's echo. (`CameraHandle`'s setters recompute
        the orientation on the server for each of the three, over 1 ms a frame while
        following; the messages are what those setters send.)"""
        cam = self.s.client.camera
        c = self.to_scene(centre_xy)
        h = height_m / (2 * np.tan(float(cam.fov or 1.0) / 2))
        d = np.array([np.cos(heading), np.sin(heading)])
        up = (float(d[0]), float(d[1]), 0.0)
        pos = (float(c[0] - 0.01 * d[0]), float(c[1] - 0.01 * d[1]), float(h))
        at = (float(c[0]), float(c[1]), 0.0)
        conn = getattr(self.s.client, "_websock_connection", None)
        if conn is None:  # pragma: no cover - another viser: the public setters
            cam.up_direction, cam.position, cam.look_at = up, pos, at
            return
        from viser import _messages as m

        conn.queue_message(m.SetCameraUpDirectionMessage(up))
        conn.queue_message(m.SetCameraPositionMessage(pos))
        conn.queue_message(m.SetCameraLookAtMessage(at))

    def frame_collision(self) -> None:
        """Fit the SDV and the agent of the plan the Inspect tab names (else the chosen
        plan's, else the first colliding plan's first collision). Following the SDV stops,
        or the next frame would move the camera away, and the notification says so."""
        st = self.s.state
        pred = st.prediction()
        if pred is None:
            return
        scene = st.whatif_scene if st.whatif is not None else st.run.scene
        hits = look.collisions(scene, pred)
        if not hits:
            self.s.notify("no predicted collision at this frame")
            return
        inspected = self.s.inspect.chosen()[0]
        c = next(
            (h for want in (inspected, pred.selected) for h in hits if h.plan == want), hits[0]
        )
        sdv = st.whatif_sdv if st.whatif is not None else st.run.sdv[st.index()]
        pts = np.array([sdv[:2], c.sdv_box[:2], c.agent_box[:2]])
        span = float(np.ptp(pts, axis=0).max())
        if self.s.top.follow_cb.value:
            self.s.top.follow_cb.value = False
            self.s.notify(
                f"framing plan {c.plan}'s collision with agent {c.agent_id}: following the SDV "
                "is off (tick Follow the SDV to resume)",
                color="blue",
            )
        self._camera(pts.mean(0), float(sdv[2]), max(2.2 * span, 25.0))

    # -- picking and what-if --

    def _clicked(self, event) -> None:
        o, d = np.array(event.ray_origin), np.array(event.ray_direction)
        if abs(d[2]) < 1e-6 or not len(self._agent_boxes):
            return
        hit = o + d * ((1.0 - o[2]) / d[2])  # the ray at 1 m above the ground
        xy = self.to_world(hit[:2])
        dist = np.linalg.norm(self._agent_boxes[:, :2] - xy, axis=-1)
        i = int(np.argmin(dist))
        if dist[i] < max(3.0, float(self._agent_boxes[i, 3])):
            aid = int(self._agent_ids[i])
            self.s.state.selected_agent = aid
            self.s.agents.whatif_md.content = f"selected agent {aid}"
            self.s.redraw()

    def place_gizmo(self, target: int) -> None:
        """The what-if gizmo on `target` (`OFF`, `SDV` or an agent id) at the current frame;
        the camera stops following so the gizmo stays under the cursor while dragging. An
        agent is selected (highlighted, labelled) and framed with the SDV."""
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        st = self.s.state
        if target == OFF or st.run is None:
            self.s.agents.reset() if target == OFF and st.whatif is not None else None
            return
        i = st.index()
        sdv = st.run.sdv[i]
        if target == SDV:
            xy, yaw = sdv[:2], float(sdv[2])
        else:
            a = int(np.flatnonzero(st.run.scene.agents.ids == target)[0])
            xy, yaw = st.run.agents_xy[a, i], float(st.run.agents_yaw[a, i])
            st.selected_agent = target
        p = self.to_scene(xy)
        self.s.top.follow_cb.value = False
        if target != SDV:  # into view: the SDV and the agent, SDV-up
            span = float(np.linalg.norm(xy - sdv[:2]))
            self._camera((xy + sdv[:2]) / 2, float(sdv[2]), max(1.6 * span, 30.0))
        self.gizmo = self.s.client.scene.add_transform_controls(
            "/whatif_gizmo",
            scale=4.0,
            active_axes=(True, True, False),
            disable_sliders=True,
            depth_test=False,
            position=(float(p[0]), float(p[1]), 2.0),
            wxyz=tuple(look.quat_wxyz(yaw).tolist()),
        )

        def moved(e):
            g = e.target
            w = self.to_world(np.array(g.position[:2]))
            self.s.spawn(self.s.agents.drag, target, w, float(2 * np.arctan2(g.wxyz[3], g.wxyz[0])))

        self.gizmo.on_update(moved)
        self.s.redraw()


# --- the app ----------------------------------------------------------------------------------------


class DebuggerApp:
    """The server and its sessions, one per connected tab (`sessions[client_id]`). A tab
    that closes takes its session with it: the session is dropped here, its threads end, and
    once tabs stop closing for `RELEASE_S` the memory they freed is handed back."""

    RELEASE_S = 1.0

    def __init__(self, server: viser.ViserServer, shared: Shared):
        self.server, self.shared = server, shared
        self.sessions: dict[int, Session] = {}
        self.connected = threading.Condition()
        self._release: threading.Timer | None = None
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def _connect(self, client: viser.ClientHandle) -> None:
        s = Session(client, self.shared)
        with self.connected:
            self.sessions[client.client_id] = s
            self.connected.notify_all()
        s.load_scene(next(iter(self.shared.scenes)))

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self.connected:
            s = self.sessions.pop(client.client_id, None)
        if s is None:
            return
        s.close()
        with self.connected:  # one release after a burst of closing tabs
            if self._release is not None:
                self._release.cancel()
            self._release = threading.Timer(self.RELEASE_S, release_memory)
            self._release.daemon = True
            self._release.start()

    def wait_for_sessions(self, n: int, timeout: float = 30.0) -> list[Session]:
        t0 = time.time()
        with self.connected:
            while len(self.sessions) < n and time.time() - t0 < timeout:
                self.connected.wait(timeout=0.2)
        return list(self.sessions.values())


def default_scenes() -> dict[str, str]:
    from core.synth import FAMILIES

    return {f"synth:{i} ({name})": f"synth:{i}" for i, name in enumerate(FAMILIES)}


def scene_label(uri: str) -> str:
    """What the Scene dropdown shows for `uri`: a synthetic scene with its family
    ("synth:27 (cut_in)"), a file by its name and where it is from ("x.pkl (scenarionet)",
    "a.mcap"), never a long path cut off."""
    from core.synth import family_of

    scheme, sep, rest = uri.partition(":")
    if sep and scheme == "synth":
        seed, _, query = rest.partition("?")
        family = query.partition("family=")[2] if "family=" in query else None
        try:
            return f"synth:{int(seed)} ({family or family_of(int(seed))})"
        except ValueError:
            return uri
    if sep and len(scheme) > 1 and "/" not in scheme:  # scenarionet:/path, av2:/path, ...
        return f"{Path(rest).name or rest} ({scheme})"
    return Path(uri).name or uri


def scenes_from(uris: list[str], scenes_dir: Path | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for u in uris:
        label = scene_label(u)
        out[label if label not in out else u] = u  # two files of one name keep their URIs
    if scenes_dir is not None:
        for p in sorted(Path(scenes_dir).glob("*.mcap")):
            out[p.name if p.name not in out else str(p)] = str(p)
    return out or default_scenes()


def serve(
    scenes: dict[str, str],
    checkpoint: str | None,
    host: str = "127.0.0.1",
    port: int = 8080,
    block: bool = True,
    out_dir: Path = Path("recordings"),
    start: Start = Start(),
    triage: list[Located] | None = None,
    ghosts: dict[str, str | None] | None = None,
) -> DebuggerApp:
    """Start the debugger on host:port (viser moves to the next free port); each tab that
    connects gets its own session on the first scene (at `start`'s frame and policy); with
    `triage` (`triage_events` of an evaluation) a Triage tab walks through its events;
    `ghosts` ({label: checkpoint path, None the shipped one}) are other checkpoints the
    Compare ghost can drive."""
    from core.planner import Planner

    few_heaps()  # before the server's threads allocate (spn_viz.cache)

    def load(ck: str | None) -> Planner:
        return Planner.from_checkpoint(ck, "mincost") if ck else Planner.from_pretrained("mincost")

    bases = {None: load(checkpoint)}
    for label, ck in (ghosts or {}).items():
        bases[label] = load(ck)
    # a planner per policy typed shares its checkpoint's network: small, but bounded too
    planners: BoundedCache[Planner] = BoundedCache(MAX_PLANNERS, 1, size=lambda _: 0)

    def planner_for(policy: str, label: str | None = None) -> Planner:
        hit = planners.get((label, policy))
        if hit is None:
            hit = planners.put((label, policy), bases[label].with_policy(policy))
        return hit

    if triage is not None:  # every scene an event names can be opened
        scenes = dict(scenes)
        for e in triage:
            if e.uri not in scenes.values():
                label = scene_label(e.uri)
                scenes[label if label not in scenes else e.uri] = e.uri
    shared = Shared(
        scenes, planner_for, checkpoint or "pretrained", out_dir, start, triage, tuple(ghosts or {})
    )
    server = viser.ViserServer(host=host, port=port, label="spn-viz", verbose=False)
    app = DebuggerApp(server, shared)
    print(f"spn-viz debugger: http://{host}:{server.get_port()}", flush=True)
    if block:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            server.stop()
    return app
