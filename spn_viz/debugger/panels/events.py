"""The Events tab: the run's metric events, and the run's files (Export)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import viser

from core.fileio import output_file
from core.sim import Run
from spn_viz import look
from spn_viz.debugger.panels.base import Panel

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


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


class ExportPanel(Panel):
    """The run as a rerun recording or an MP4 video (`spn_viz.video`) and the scene as an
    MCAP scene log: written under the server's output folder and sent to the browser as a
    download."""

    def __init__(self, session: Session, container=None):
        super().__init__(session, container)
        g = self.gui
        self.rrd_btn = g.add_button("Run as rerun recording (.rrd)", icon=viser.Icon.DOWNLOAD)
        self.video_btn = g.add_button("Run as video (.mp4)", icon=viser.Icon.DOWNLOAD)
        self.mcap_btn = g.add_button("Scene as MCAP scene log", icon=viser.Icon.DOWNLOAD)
        self.md = g.add_markdown("")
        self.rrd_btn.on_click(lambda _: session.spawn(self.export_recording))
        self.video_btn.on_click(lambda _: session.spawn(self.export_video))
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

    def export_video(self) -> Path:
        from spn_viz.recording import entity_name
        from spn_viz.video import write_video

        run = self.s.state.run
        name = f"{run.scene.id}-{run.mode}-{entity_name(run.policy)}"
        self.md.content = f"rendering {len(run.frames)} frames..."
        return self._send(write_video(run, output_file(self.s.shared.out_dir, name, ".mp4")))

    def export_scene(self) -> Path:
        from core.scene_log import write_scene

        scene = self.s.state.scene
        return self._send(write_scene(scene, output_file(self.s.shared.out_dir, scene.id, ".mcap")))
