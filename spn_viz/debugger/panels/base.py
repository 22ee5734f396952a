"""The base of every panel: a group of one session's controls."""

from __future__ import annotations

from typing import TYPE_CHECKING

from core.sim import Run

if TYPE_CHECKING:
    from spn_viz.debugger.session import Session


class Panel:
    """A group of controls of one session; `container` is where it adds elements later
    (its tab), as GUI calls from other threads have no container of their own."""

    def __init__(self, session: Session, container=None):
        self.s = session
        self.gui = session.client.gui
        self.container = container

    def on_run(self, run: Run, seconds: float) -> None:
        pass
