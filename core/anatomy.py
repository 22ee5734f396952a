"""How a closed-loop contact came about, measured from the run that had it.

An estimated contact (`core.metrics.estimated_contacts`) says where the SDV touched a road
user, not why. `contact_anatomy` reads the run's own decisions back from the contact: from
which frame on every plan was predicted to collide (the selector had no way out), whether
the plan it took before that was a clear one, how hard the plans braked then, and whether
braking along the path the SDV took, from that frame, would have kept it clear by the same
metric (log-replayed road users do not yield, so some contacts no braking avoids). Pure
functions of a `core.sim.Run`; `benchmarks/contact_anatomy.py` prints them for an
evaluation's contacts.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core import metrics
from core.sim import Run

BRAKES_MS2 = (4.0, 6.0)
"""Decelerations (m/s^2) of the counterfactual brakes: the discomfort-brake threshold
(`core.metrics.DISCOMFORT_DECEL`) and a hard brake (the DAgger hold labels' most)."""
LOOK_S = 2.0
"""How far ahead (s) a plan's braking is read: its lowest speed within this."""
NO_WARNING_S = 0.5
"""A contact whose every-plan-collides onset came later than this before it was not
foreseen: the plan taken just before was predicted clear of it."""


@dataclass(frozen=True)
class ContactAnatomy:
    """A run's first estimated contact, read back from the run's decisions.

    frame:        scene frame of the contact (the event's first).
    agent:        id of the road user touched; -1 for a static obstacle.
    kind, where:  the road user's kind and where it was (`core.metrics.event_context`).
    speed:        m/s, the SDV's speed at the contact.
    behind_log:   m, how far the SDV was behind its logged position along the logged path
                  at the contact (negative: ahead of it).
    foreseen:     scene frame from which the plan taken was predicted to collide, at every
                  frame up to the contact; None when the plan taken at the contact's frame
                  was predicted clear (nothing warned of it).
    lead_s:       s from `foreseen` to the contact (0 without it).
    no_way_out:   scene frame from which every plan was predicted to collide, at every
                  frame up to the contact; None when some plan was clear at its frame.
    clear_taken:  at the last frame before `no_way_out` (or the contact) with a
                  collision-free plan, whether the plan taken was one; None without one.
    brake_speed:  m/s, the SDV's speed at `foreseen` (at the contact without it), where the
                  counterfactual brakes start.
    slowest:      m/s, then, the lowest speed any plan reaches within LOOK_S.
    slowest_p:    that plan's probability.
    avoided:      per deceleration of BRAKES_MS2, whether braking from `foreseen` along
                  the path the SDV took would have had no contact by the same metric.
    """

    frame: int
    agent: int
    kind: str
    where: str
    speed: float
    behind_log: float
    foreseen: int | None
    lead_s: float
    no_way_out: int | None
    clear_taken: bool | None
    brake_speed: float
    slowest: float
    slowest_p: float
    avoided: tuple[bool, ...]

    @property
    def cause(self) -> str:
        """One word for the table: `unforeseen` (nothing warned of it, or under
        NO_WARNING_S before), `chose` (foreseen, and a collision-free plan was there after
        the warning, not taken), `unbraked` (every plan collided from the warning, and a
        hard brake from it keeps clear), `cornered` (every plan collided from the warning,
        and no brake from it keeps clear)."""
        if self.foreseen is None or self.lead_s < NO_WARNING_S:
            return "unforeseen"
        if self.no_way_out is None or self.no_way_out > self.foreseen:
            return "chose"
        return "unbraked" if self.avoided[-1] else "cornered"


def _since(mask: np.ndarray, i: int) -> int | None:
    """The first index of the stretch of `mask` (F,) that holds through index i; None
    when it does not hold at i."""
    if not mask[i]:
        return None
    j = i
    while j - 1 >= 0 and mask[j - 1]:
        j -= 1
    return j


def braked_along(sdv: np.ndarray, i0: int, decel: float, dt: float) -> np.ndarray:
    """(F, 5) the SDV's states `sdv` (F, 5: x, y, yaw, v, a) with a brake at `decel` m/s^2
    from index i0 on, along the path it drove (the positions from i0 on, held straight past
    their end): distance s(t) = v0 t - decel t^2 / 2 until it stands."""
    out = sdv.copy()
    path = sdv[i0:, :2]
    seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    yaw = np.unwrap(sdv[i0:, 2])
    v0 = float(sdv[i0, 3])
    t = np.arange(len(path)) * dt
    t_stop = v0 / decel if decel > 0 else np.inf
    tt = np.minimum(t, t_stop)
    s = v0 * tt - 0.5 * decel * tt**2
    head = np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
    beyond = np.maximum(s - arc[-1], 0.0)
    s_in = np.minimum(s, arc[-1])
    out[i0:, 0] = np.interp(s_in, arc, path[:, 0]) + beyond * head[0]
    out[i0:, 1] = np.interp(s_in, arc, path[:, 1]) + beyond * head[1]
    out[i0:, 2] = np.interp(s_in, arc, yaw)
    out[i0:, 3] = np.maximum(v0 - decel * t, 0.0)
    out[i0:, 4] = np.where(t < t_stop, -decel, 0.0)
    return out


def _frame(run: Run, j: int | None) -> int | None:
    return None if j is None else int(run.frames[j])


def _behind_log(run: Run, i: int) -> float:
    s_sim, s_log = metrics._progress_vs_log(run)
    return float(s_log[i] - s_sim[i])


def contact_anatomy(run: Run) -> ContactAnatomy | None:
    """The anatomy of `run`'s first estimated contact (None without one). The run's
    predictions must carry their decisions (a planner's run, not log replay)."""
    events = metrics.estimated_contacts(run).events
    if not events or not run.predictions or run.predictions[0].decision is None:
        return None
    e = events[0]
    i = int(np.flatnonzero(run.frames == e.start)[0])
    t = run.predictions[0].plans_xy.shape[1]
    steps = np.stack([p.first_collision_step for p in run.predictions])  # (F, N)
    taken = steps[np.arange(len(steps)), run.selected] < t
    foreseen = _since(taken, i)
    no_way_out = _since((steps < t).all(1), i)
    k = (no_way_out if no_way_out is not None else i) - 1
    while k >= 0 and not (steps[k] >= t).any():
        k -= 1
    at = foreseen if foreseen is not None else i
    pred = run.predictions[at]
    look = min(t, max(1, int(round(LOOK_S / run.scene.dt))))
    low = pred.plans_speed[:, :look].min(1)
    slow = int(np.argmin(low))
    avoided = tuple(
        not metrics.estimated_contacts(
            replace(run, sdv=braked_along(run.sdv, at, d, run.scene.dt))
        ).events
        for d in BRAKES_MS2
    )
    ctx = metrics.event_context(run, e)
    return ContactAnatomy(
        frame=int(e.start),
        agent=int(e.agent),
        kind=ctx["agent_kind"],
        where=ctx["where"],
        speed=float(run.sdv[i, 3]),
        behind_log=_behind_log(run, i),
        foreseen=_frame(run, foreseen),
        lead_s=0.0 if foreseen is None else float((i - foreseen) * run.scene.dt),
        no_way_out=_frame(run, no_way_out),
        clear_taken=None if k < 0 else bool(steps[k, run.selected[k]] >= t),
        brake_speed=float(run.sdv[at, 3]),
        slowest=float(low[slow]),
        slowest_p=float(pred.plan_probs[slow]),
        avoided=avoided,
    )
