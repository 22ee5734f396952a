"""The panel always in view: the scene, the run (mode, policy) and playback."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import viser

from core.policy import (
    DEFAULT_MARGIN,
    MAX_MARGIN,
    MinCostCC,
    parse_policy,
)
from core.scene import Scene
from core.sim import Run
from core.summary import summarize
from spn_viz import look
from spn_viz.debugger.common import FIND_BUTTONS, MODE_LABELS, PLAY_BUTTONS, SPEEDS
from spn_viz.debugger.moments import KINDS as MOMENTS
from spn_viz.debugger.moments import moments, step_to
from spn_viz.debugger.panels.base import Panel
from spn_viz.debugger.state import State

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session

CC_KINDS = {
    "MinCostCC": "mincostcc",
    "MinCostCC (agents only)": "mincostcc-agents",
    "MinCostCC + red lights": "mincostcc-lights",
}
"""The policy dropdown's MinCostCC choices and their policy names (`core.policy`)."""
POLICY_CHOICES = (*CC_KINDS, "MinCost", "fixed expert")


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
                POLICY_CHOICES,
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
        # the slider is rebuilt (on the loader's thread) for each run: a frame set meanwhile
        # from another thread waits for the new one rather than writing to the removed one
        self._slider_lock = threading.RLock()
        self._slider(0, 1, 0, None)
        with self.playback:
            self.time_md = g.add_markdown("")  # the frame and its time, under the slider
            self.play_btns = g.add_button_group("Play", PLAY_BUTTONS)
            self.speed_dd = g.add_dropdown("Speed", tuple(SPEEDS), initial_value="1x")
            self.follow_cb = g.add_checkbox("Follow the SDV", True)
            self.fit_btn = g.add_button("Frame the collision", icon=viser.Icon.FOCUS_2)
            self.measure_btn = g.add_button("Measure", icon=viser.Icon.RULER_MEASURE)
            self.measure_md = g.add_markdown("")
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
        self.link.on_update(lambda e: e.client is not None and s.spawn(s.link_typed))
        self.run_btn.on_click(lambda _: s.spawn(s.run_selected))
        self.policy_dd.on_update(lambda _: self._policy_fields())
        self.play_btns.on_click(lambda e: self._playback(e.target.value))
        self.fit_btn.on_click(lambda _: s.renderer.frame_collision())
        self.measure_btn.on_click(lambda _: s.measure())
        self.find_dd.on_update(lambda _: self._show_moments())
        self.find_btns.on_click(lambda e: self._go(e.target.value == FIND_BUTTONS[1]))
        self.follow_cb.on_update(lambda _: s.redraw())

    def _slider(self, lo: int, hi: int, value: int, marks) -> None:
        """(Re)build the frame slider (scene frames), with the run's events as marks on the
        timeline, in the old one's place."""
        with self._slider_lock:
            old = getattr(self, "frame_slider", None)
            order = old.order if old is not None else None
            if old is not None:
                old.remove()
            with self.playback:
                h = self.gui.add_slider(
                    "Frame", min=lo, max=hi, step=1, initial_value=value, marks=marks, order=order
                )
            h.on_update(lambda _: self._slid())
            self.frame_slider = h

    def set_frame(self, frame: int) -> None:
        """Move the slider to `frame`, which fires its callback (the redraw)."""
        with self._slider_lock:
            self.frame_slider.value = frame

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
            self.policy_dd.value = next(k for k, v in CC_KINDS.items() if v == str(p).split(":")[0])
            self.alpha_num.value = p.alpha
            self.margin_num.value = p.margin
        self._policy_fields()

    def policy(self) -> str:
        p = self.policy_dd.value
        if p == "MinCost":
            return "mincost"
        if p == "fixed expert":
            return f"fixed:{int(self.expert_num.value)}"
        return self.mincostcc(CC_KINDS[p])

    def mincostcc(self, name: str = "mincostcc") -> str:
        """The MinCostCC policy name (`name`: one of CC_KINDS' values) with the controls' α
        and check margin."""
        return str(
            MinCostCC(
                float(self.alpha_num.value),
                name != "mincostcc-agents",
                float(np.clip(self.margin_num.value, 0.0, MAX_MARGIN)),
                name == "mincostcc-lights",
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
        self._slider(lo, hi, self.s.state.frame, marks)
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
