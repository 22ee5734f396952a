"""One tab's state and the view options the renderer draws with (read from the panels once
per frame by the session, so the drawing reads no panel)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.prediction import FramePrediction
from core.scene import Scene
from core.sim import Run


@dataclass
class State:
    """One tab's view: what it shows and where it is. `frame` is a scene frame."""

    label: str | None = None
    uri: str | None = None
    scene: Scene | None = None
    run: Run | None = None
    compare: Run | None = None
    frame: int = 0
    selected_agent: int = -1
    whatif: FramePrediction | None = None
    whatif_scene: Scene | None = None
    whatif_sdv: np.ndarray | None = None
    generation: int = 0  # bumped by every scene / run request; stale results are dropped

    def index(self) -> int:
        """The run index of `frame`."""
        f0 = int(self.run.frames[0])
        return int(np.clip(self.frame - f0, 0, len(self.run.frames) - 1))

    def prediction(self) -> FramePrediction | None:
        if self.run is None:
            return None
        if self.whatif is not None:
            return self.whatif
        return self.run.predictions[self.index()]


@dataclass(frozen=True)
class ViewOptions:
    """What the panels ask the scene to show.

    shown:        per expert, whether its plan is drawn (hidden: nothing of it is drawn).
    inspecting:   whether the Inspect tab is open: only then are its boxes outlined.
    inspect_plan: the plan the Inspect tab names; inspect_step its step index 0..T-1.
    predictions:  whether agent predictions are drawn; modes "all" or "most probable";
                  floor the probability below which a mode is not drawn.
    """

    shown: tuple[bool, ...]
    inspecting: bool = True
    inspect_plan: int = 0
    inspect_step: int = 0
    predictions: bool = True
    modes: str = "all"
    floor: float = 0.05

    @staticmethod
    def everything(num_plans: int) -> ViewOptions:
        return ViewOptions(shown=(True,) * num_plans)
