"""One tab's state and the view options the renderer draws with (read from the panels once
per frame by the session, so the drawing reads no panel)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.prediction import FramePrediction
from core.scene import Scene
from core.sim import FrameInput, Run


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
    # the what-if: the frame's input edited (`core.edits`: the gizmo's drags and the Why
    # tab's edits, in order), its prediction, the scene and SDV it shows; at its frame only
    edits: tuple = ()
    edited: FrameInput | None = None
    whatif: FramePrediction | None = None
    whatif_scene: Scene | None = None
    whatif_sdv: np.ndarray | None = None
    generation: int = 0  # bumped by every scene / run request; stale results are dropped

    def index(self) -> int:
        """The run index of `frame`."""
        f0 = int(self.run.frames[0])
        return int(np.clip(self.frame - f0, 0, len(self.run.frames) - 1))

    @property
    def editing(self) -> bool:
        """Whether the frame shown is the what-if's (edits are made at one frame)."""
        return self.whatif is not None and self.whatif.frame == self.frame

    def prediction(self) -> FramePrediction | None:
        if self.run is None:
            return None
        if self.editing:
            return self.whatif
        return self.run.predictions[self.index()]

    def shown_scene(self) -> Scene | None:
        """The scene the frame shows: the what-if's, else the run's."""
        return self.whatif_scene if self.editing else (self.run.scene if self.run else None)

    def shown_sdv(self) -> np.ndarray | None:
        """(5,) the SDV the frame shows: the what-if's, else the run's."""
        return (
            self.whatif_sdv if self.editing else (self.run.sdv[self.index()] if self.run else None)
        )


@dataclass(frozen=True)
class ViewOptions:
    """What the panels ask the scene to show.

    shown:        per expert, whether its plan is drawn (hidden: nothing of it is drawn).
    inspecting:   whether the Inspect tab is open: only then are its boxes outlined.
    inspect_plan: the plan the Inspect tab names; inspect_step its step index 0..T-1.
    predictions:  whether agent predictions are drawn; modes "all" or "most probable";
                  floor the probability below which a mode is not drawn.
    why:          what the Why tab draws over the scene (`WhyView`), or None.
    """

    shown: tuple[bool, ...]
    inspecting: bool = True
    inspect_plan: int = 0
    inspect_step: int = 0
    predictions: bool = True
    modes: str = "all"
    floor: float = 0.05
    why: WhyView | None = None

    @staticmethod
    def everything(num_plans: int) -> ViewOptions:
        return ViewOptions(shown=(True,) * num_plans)


@dataclass(frozen=True, eq=False)
class WhyView:
    """What the Why tab draws over one frame (world frame).

    influence:  {agent id: removal influence}: those agents coloured by it (None: kind colours).
    cut:        ids of the agents observed but cut from the input: greyed.
    centre:     (2,) the SDV's position the radii are around; radii (agents', map's) in m.
    capped:     (C, P, 2) the map pieces within the radius that the cap cut: dashed.
    highlight:  (K, 2) a map element's points picked in the list, and its name.
    in_path:    ids of cut agents the chosen plan meets on their logged futures: labelled.
    """

    influence: dict[int, float] | None = None
    cut: tuple[int, ...] = ()
    centre: np.ndarray | None = None
    radii: tuple[float, float] = (0.0, 0.0)
    capped: np.ndarray | None = None
    highlight: np.ndarray | None = None
    highlight_name: str = ""
    in_path: tuple[int, ...] = ()
