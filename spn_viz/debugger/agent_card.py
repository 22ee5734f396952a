"""What the debugger tells about one agent at one frame of a run: who it is, how it moves,
what the network predicted for it, and how close it is to the SDV."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.prediction import FramePrediction
from core.scene import AgentKind
from core.sim import Run


@dataclass(frozen=True)
class AgentCard:
    """Agent `agent_id` at run index `index`.

    kind, length_m, width_m:  what it is.
    speed_mps, accel_mps2:    along its track in the run (finite differences over the run's
                              own positions; None where the track is too short).
    mode_probs:               its predicted modes' probabilities, most probable first (empty:
                              the network was not given it at this frame).
    gap_m:                    the distance between its box and the SDV's (0: touching).
    closing_mps:              how fast that gap closes (negative: opening).
    ttc_s:                    gap / closing speed while closing, else None.
    """

    agent_id: int
    frame: int
    kind: str
    length_m: float
    width_m: float
    speed_mps: float | None
    accel_mps2: float | None
    mode_probs: tuple[float, ...]
    gap_m: float
    closing_mps: float | None
    ttc_s: float | None

    def markdown(self) -> str:
        def num(v, fmt, unit):
            return "—" if v is None else f"{v:{fmt}} {unit}"

        modes = (
            ", ".join(f"{p:.2f}" for p in self.mode_probs)
            if self.mode_probs
            else "not in the network's input at this frame"
        )
        ttc = "not closing" if self.ttc_s is None else f"{self.ttc_s:.1f} s"
        return (
            f"**agent {self.agent_id}** · {self.kind} · {self.length_m:.1f} × "
            f"{self.width_m:.1f} m (frame {self.frame})  \n"
            f"speed {num(self.speed_mps, '.1f', 'm/s')}, acceleration "
            f"{num(self.accel_mps2, '+.1f', 'm/s²')}  \n"
            f"predicted modes p: {modes}  \n"
            f"gap to the SDV {self.gap_m:.1f} m, closing "
            f"{num(self.closing_mps, '+.1f', 'm/s')}, time to collision {ttc}"
        )


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """The distance between two boxes (x, y, yaw, length, width), 0 where they overlap."""
    from shapely import Polygon

    from spn_viz.look import box_corners

    pa, pb = (Polygon(box_corners(np.asarray(x, np.float64).reshape(1, 5))[0]) for x in (a, b))
    return float(pa.distance(pb))


def agent_card(run: Run, index: int, agent_id: int, pred: FramePrediction | None) -> AgentCard:
    """The card of agent `agent_id` at run index `index` (it must be valid there)."""
    ag = run.scene.agents
    a = int(np.flatnonzero(ag.ids == agent_id)[0])
    dt = run.scene.dt
    ok = run.agents_valid[a]
    xy = run.agents_xy[a]

    def speed(i):
        if i < 1 or not (ok[i] and ok[i - 1]):
            return None
        return float(np.linalg.norm(xy[i] - xy[i - 1]) / dt)

    v, v0 = speed(index), speed(index - 1)
    accel = None if v is None or v0 is None else (v - v0) / dt
    box = np.r_[xy[index], run.agents_yaw[a, index], ag.size[a]]
    size = run.scene.sdv.size[0]

    def sdv_box(i):
        return np.r_[run.sdv[i, :3], size]

    gap = _gap(box, sdv_box(index))
    closing = None
    if index >= 1 and ok[index - 1]:
        before = _gap(
            np.r_[xy[index - 1], run.agents_yaw[a, index - 1], ag.size[a]], sdv_box(index - 1)
        )
        closing = (before - gap) / dt
    ttc = gap / closing if closing is not None and closing > 1e-6 else None
    probs: tuple[float, ...] = ()
    if pred is not None:
        j = np.flatnonzero(pred.agent_ids == agent_id)
        if j.size:
            probs = tuple(float(p) for p in np.sort(pred.agent_probs[j[0]])[::-1])
    return AgentCard(
        agent_id=int(agent_id),
        frame=int(run.frames[index]),
        kind=AgentKind(int(ag.kind[a])).name.lower(),
        length_m=float(ag.size[a, 0]),
        width_m=float(ag.size[a, 1]),
        speed_mps=v,
        accel_mps2=accel,
        mode_probs=probs,
        gap_m=gap,
        closing_mps=closing,
        ttc_s=ttc,
    )
