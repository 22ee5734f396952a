"""The frames of a run worth a look, so that nobody steps through 200 frames to find them:
where MinCostCC overrides the most probable plan, where any plan is predicted to collide,
where the chosen plan changes from the frame before, where it would run a red light, and
where it holds before a green one."""

from __future__ import annotations

import numpy as np

from core.scene import LightState
from core.sim import Run
from spn_viz import look

KINDS = {
    "overrides": "MinCostCC overrides the most probable plan",
    "collides": "a plan is predicted to collide",
    "changes": "the chosen plan changes",
    "runs_red": "the chosen plan would run a red light",
    "holds_green": "the chosen plan holds before a green light",
}


def moments(run: Run) -> dict[str, np.ndarray]:
    """{kind: (F,) the scene frames of `run` where it happens}, for each of `KINDS`. A run
    with no decisions (no policy applied) has none of the first and last kinds."""
    frames = np.asarray(run.frames, np.int64)
    preds = run.predictions
    if not preds:
        return {k: np.zeros(0, np.int64) for k in KINDS}
    sel = np.array([p.selected for p in preds])
    top = np.array([int(np.argmax(p.plan_probs)) for p in preds])
    t = preds[0].plans_xy.shape[1]
    hit = np.array(
        [
            p.first_collision_step is not None and bool((p.first_collision_step < t).any())
            for p in preds
        ]
    )
    decided = sel >= 0
    change = np.r_[False, (sel[1:] != sel[:-1]) & decided[1:] & decided[:-1]]
    scene = run.scene
    red = np.array(
        [k >= 0 and look.red_crossing_s(scene, p, k) is not None for p, k in zip(preds, sel)]
    )
    green = np.array(
        [
            (h := look.hold(scene, p, k)) is not None and h[1] == LightState.GREEN
            for p, k in zip(preds, sel)
        ]
    )
    return {
        "overrides": frames[decided & (sel != top)],
        "collides": frames[hit],
        "changes": frames[change],
        "runs_red": frames[red],
        "holds_green": frames[green],
    }


def step_to(frames: np.ndarray, at: int, forward: bool) -> int | None:
    """The first of `frames` after `at` (or the last before it), None where there is none."""
    frames = np.asarray(frames)
    pick = frames[frames > at] if forward else frames[frames < at]
    if not pick.size:
        return None
    return int(pick[0] if forward else pick[-1])
