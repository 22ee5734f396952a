"""What every tab shares: the scene list, the planners and the bounded caches of scenes,
runs and per-frame drawables."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from core.metrics import evaluate_run
from core.planning import PLAN_STEPS
from core.results import Located
from core.scene import Scene
from core.sim import Run, simulate
from core.sources import load_scene
from spn_viz.cache import BoundedCache, nbytes
from spn_viz.debugger.common import (
    DRAWABLE_BYTES,
    MAX_DRAWABLES,
    MAX_RUNS,
    MAX_SCENES,
    RUN_BYTES,
    SCENE_BYTES,
)


def warm_line_colours(num_plans: int) -> None:
    """Every colour a plan or prediction line can take (its colour blended at each of the
    65 opacity steps) through the line colour transform, in one batch: found one frame at a
    time, a few new colours a frame, it took 20 ms a call and 5 s of a run's preparation."""
    import numpy as np

    from spn_viz import look
    from spn_viz.debugger.geometry import blend
    from spn_viz.display import line_rgb

    base = np.concatenate([look.expert_rgb(num_plans), [look.ROLE_RGB["prediction"]]])
    levels = np.arange(65) / 64.0
    line_rgb(blend(np.repeat(base, len(levels), 0).astype(np.uint8), np.tile(levels, len(base))))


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
        self.num_plans = int(base.num_plans)  # the planner's, never a literal
        self.horizon = PLAN_STEPS
        warm_line_colours(self.num_plans)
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
