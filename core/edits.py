"""Edits of a scene at one frame, for asking "what if": small frozen values and one pure
function that applies them to a run's input (`core.sim.FrameInput`).

- `RemoveAgent(id)`:             the agent is gone, at every frame.
- `ShiftAgent(id, ahead, left, speed)`: the agent moved along or across its heading, or
  faster or slower (what the decision margin searches).
- `AddStoppedVehicle(x, y, yaw)`: a stopped vehicle there, at every frame (a new id).
- `SetLight(row, state)`:        light `row` of `scene.lights` shows `state` from the frame on.
- `SetSdvSpeed(v)`:              the SDV's current speed is v m/s (its past speeds stay).
- `PlaceAgent(id, x, y, yaw)`, `PlaceSdv(x, y, yaw)`: moved there at the frame (the what-if
  drag); an agent's last second of history and its future move with it.
- `RemovePolylines(e, ...)`, `RemoveObstacle(o)`, `RemoveLight(row)`, `RemoveRoute()`: a map
  element taken out
  (what removal attribution takes out, `core.explain`; a removed light's lane shows no
  state, as an unknown light).
An edit applies to the scene as logged and as observed alike, and to the simulation state,
so a re-simulation from an edited input (`core.sim.resimulate`) runs in the edited world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from core import limits
from core.errors import SpnVizError
from core.scene import AgentKind, LightState, Scene, Tracks
from core.sim import FrameInput, SimState, log_progress

STOPPED_VEHICLE = (4.6, 1.9)  # m length, width of an added vehicle


class EditError(SpnVizError):
    """An edit that names nothing in the scene, or asks for the impossible."""


@dataclass(frozen=True)
class RemoveAgent:
    agent_id: int


@dataclass(frozen=True)
class AddStoppedVehicle:
    x: float  # m, world
    y: float
    yaw: float  # rad
    length: float = STOPPED_VEHICLE[0]
    width: float = STOPPED_VEHICLE[1]


@dataclass(frozen=True)
class ShiftAgent:
    """The agent's whole track moved `ahead` m along and `left` m across its heading at the
    frame edited, and `speed` m/s added along that heading at every frame (its positions
    moving with it, so the track keeps its shape: at the frame unchanged, t s earlier
    `speed * t` m further back)."""

    agent_id: int
    ahead: float = 0.0
    left: float = 0.0
    speed: float = 0.0


@dataclass(frozen=True)
class PlaceAgent:
    agent_id: int
    x: float  # m, world, at the frame edited
    y: float
    yaw: float  # rad


@dataclass(frozen=True)
class PlaceSdv:
    x: float
    y: float
    yaw: float


PLACE_HISTORY = 10  # frames of an agent's history that move with it when placed (1 s)


@dataclass(frozen=True)
class SetLight:
    row: int  # into scene.lights
    state: LightState


@dataclass(frozen=True)
class SetSdvSpeed:
    speed: float  # m/s


@dataclass(frozen=True)
class RemovePolylines:
    indices: tuple[int, ...]  # into scene.map's polylines (a lane and its boundaries)


@dataclass(frozen=True)
class RemoveObstacle:
    index: int  # into scene.map.obstacles


@dataclass(frozen=True)
class RemoveLight:
    row: int


@dataclass(frozen=True)
class RemoveRoute:
    """The route taken out: the network is shown no route."""


Edit = (
    RemoveAgent
    | ShiftAgent
    | PlaceAgent
    | PlaceSdv
    | AddStoppedVehicle
    | SetLight
    | SetSdvSpeed
    | RemovePolylines
    | RemoveObstacle
    | RemoveLight
    | RemoveRoute
)


def describe(edit: Edit) -> str:
    """One line a person reads, e.g. `agent 12 removed`."""
    if isinstance(edit, RemoveAgent):
        return f"agent {edit.agent_id} removed"
    if isinstance(edit, ShiftAgent):
        parts = [
            f"{abs(v):.1f} {unit} {pos if v > 0 else neg}"
            for v, unit, pos, neg in (
                (edit.ahead, "m", "ahead", "back"),
                (edit.left, "m", "left", "right"),
                (edit.speed, "m/s", "faster", "slower"),
            )
            if v
        ]
        return f"agent {edit.agent_id} " + (", ".join(parts) or "unchanged")
    if isinstance(edit, PlaceAgent):
        return f"agent {edit.agent_id} moved to ({edit.x:.1f}, {edit.y:.1f})"
    if isinstance(edit, PlaceSdv):
        return f"SDV moved to ({edit.x:.1f}, {edit.y:.1f})"
    if isinstance(edit, AddStoppedVehicle):
        return f"stopped vehicle added at ({edit.x:.1f}, {edit.y:.1f})"
    if isinstance(edit, SetLight):
        return f"light {edit.row} set to {LightState(edit.state).name.lower()}"
    if isinstance(edit, SetSdvSpeed):
        return f"SDV speed set to {edit.speed:.1f} m/s"
    if isinstance(edit, RemovePolylines):
        return f"map polylines {', '.join(str(i) for i in edit.indices)} removed"
    if isinstance(edit, RemoveObstacle):
        return f"static obstacle {edit.index} removed"
    if isinstance(edit, RemoveRoute):
        return "route removed"
    return f"light {edit.row} removed"


def _agent_row(scene: Scene, agent_id: int) -> int:
    rows = np.flatnonzero(scene.agents.ids == agent_id)
    if not rows.size:
        raise EditError(f"{scene.id}: there is no agent {agent_id}")
    return int(rows[0])


def _add_track(tracks: Tracks, new_id: int, edit: AddStoppedVehicle) -> Tracks:
    t = tracks.num_frames
    return Tracks(
        ids=np.r_[tracks.ids, new_id].astype(np.int64),
        kind=np.r_[tracks.kind, AgentKind.VEHICLE].astype(np.int8),
        xy=np.concatenate([tracks.xy, np.broadcast_to([edit.x, edit.y], (1, t, 2))]),
        yaw=np.concatenate([tracks.yaw, np.full((1, t), edit.yaw)]),
        velocity=np.concatenate([tracks.velocity, np.zeros((1, t, 2))]),
        size=np.concatenate([tracks.size, [[edit.length, edit.width]]]),
        valid=np.concatenate([tracks.valid, np.ones((1, t), bool)]),
    )


def _shift(tracks: Tracks, row: int, frame: int, edit: ShiftAgent, dt: float) -> Tracks:
    if not all(np.isfinite([edit.ahead, edit.left, edit.speed])):
        raise EditError("a shift must be finite")
    yaw = tracks.yaw[row, frame]
    h = np.array([np.cos(yaw), np.sin(yaw)])
    n = np.array([-h[1], h[0]])
    t = (np.arange(tracks.num_frames) - frame) * dt  # s from the frame edited
    xy, vel = tracks.xy.copy(), tracks.velocity.copy()
    ok = tracks.valid[row]
    move = edit.ahead * h + edit.left * n + edit.speed * t[:, None] * h
    xy[row] = np.where(ok[:, None], xy[row] + move, 0.0)
    vel[row] = np.where(ok[:, None], vel[row] + edit.speed * h, 0.0)
    return replace(tracks, xy=xy, velocity=vel)


def new_agent_id(scene: Scene) -> int:
    """The id an added agent gets: one above every id in the scene (the SDV's included)."""
    return int(max([*scene.agents.ids.tolist(), *scene.sdv.ids.tolist(), -1])) + 1


def edit_scene(scene: Scene, frame: int, edit: Edit) -> Scene:
    """`scene` with `edit` made at `frame` (`SetSdvSpeed` changes no scene)."""
    if isinstance(edit, RemoveAgent):
        keep = np.ones(scene.agents.num_objects, bool)
        keep[_agent_row(scene, edit.agent_id)] = False
        return scene.replace(agents=scene.agents.select(keep))
    if isinstance(edit, ShiftAgent):
        return scene.replace(
            agents=_shift(scene.agents, _agent_row(scene, edit.agent_id), frame, edit, scene.dt)
        )
    if isinstance(edit, PlaceAgent):
        ag, r = scene.agents, _agent_row(scene, edit.agent_id)
        if not all(np.isfinite([edit.x, edit.y, edit.yaw])):
            raise EditError("a placed agent needs a finite position and heading")
        d_xy = np.array([edit.x, edit.y]) - ag.xy[r, frame]
        d_yaw = edit.yaw - ag.yaw[r, frame]
        xy, yaw = ag.xy.copy(), ag.yaw.copy()
        lo = max(0, frame - PLACE_HISTORY)  # its recent history and its future move with it
        ok = ag.valid[r, lo:]
        xy[r, lo:] = np.where(ok[:, None], xy[r, lo:] + d_xy, 0.0)
        yaw[r, lo:] = np.where(ok, yaw[r, lo:] + d_yaw, 0.0)
        return scene.replace(agents=replace(ag, xy=xy, yaw=yaw))
    if isinstance(edit, AddStoppedVehicle):
        if scene.agents.num_objects >= limits.MAX_AGENTS:
            raise EditError(f"{scene.id}: {limits.MAX_AGENTS} agents already, no more fit")
        if not all(np.isfinite([edit.x, edit.y, edit.yaw])):
            raise EditError("a stopped vehicle needs a finite position and heading")
        return scene.replace(agents=_add_track(scene.agents, new_agent_id(scene), edit))
    m, lights = scene.map, scene.lights
    if isinstance(edit, (SetLight, RemoveLight)) and not 0 <= edit.row < len(lights.lane_ids):
        raise EditError(f"{scene.id}: there is no light {edit.row}")
    if isinstance(edit, SetLight):
        state = lights.state.copy()
        state[edit.row, frame:] = int(LightState(edit.state))
        return scene.replace(lights=replace(lights, state=state))
    if isinstance(edit, RemoveLight):
        keep = np.arange(len(lights.lane_ids)) != edit.row
        return scene.replace(
            lights=replace(lights, lane_ids=lights.lane_ids[keep], state=lights.state[keep])
        )
    if isinstance(edit, RemovePolylines):
        bad = [i for i in edit.indices if not 0 <= i < m.num_polylines]
        if bad:
            raise EditError(f"{scene.id}: there is no map polyline {bad[0]}")
        keep = ~np.isin(np.arange(m.num_polylines), np.asarray(edit.indices, np.int64))
        lengths = np.diff(m.starts)
        point_keep = np.repeat(keep, lengths)
        return scene.replace(
            map=replace(
                m,
                points=m.points[point_keep],
                starts=np.r_[0, np.cumsum(lengths[keep])].astype(np.int64),
                kind=m.kind[keep],
                lane_id=m.lane_id[keep],
            )
        )
    if isinstance(edit, RemoveObstacle):
        if not 0 <= edit.index < len(m.obstacles):
            raise EditError(f"{scene.id}: there is no static obstacle {edit.index}")
        keep = np.arange(len(m.obstacles)) != edit.index
        return scene.replace(map=replace(m, obstacles=m.obstacles[keep]))
    if isinstance(edit, RemoveRoute):
        return scene.replace(route=np.zeros((0, 2)))
    if isinstance(edit, (SetSdvSpeed, PlaceSdv)):
        return scene
    raise EditError(f"unknown edit {edit!r}")


def _edit_state(state: SimState, scene: Scene, edited: Scene, edit: Edit) -> SimState:
    """The simulation state with the agents' rows kept in step with the edited scene."""
    if not state.agent_s.size:
        return state
    if isinstance(edit, RemoveAgent):
        keep = scene.agents.ids != edit.agent_id
        return replace(state, agent_s=state.agent_s[keep], agent_v=state.agent_v[keep])
    if isinstance(edit, AddStoppedVehicle):
        s0 = log_progress(edited.agents)[-1, state.frame]
        return replace(state, agent_s=np.r_[state.agent_s, s0], agent_v=np.r_[state.agent_v, 0.0])
    return state


def apply_edits(inp: FrameInput, edits: Sequence[Edit]) -> FrameInput:
    """The input with every edit made, in order: to the scene as logged and as observed,
    to the SDV's state and to the simulation state."""
    for edit in edits:
        f = inp.frame
        if isinstance(edit, (SetSdvSpeed, PlaceSdv)):
            sdv, speeds = inp.sdv.copy(), inp.speeds
            if isinstance(edit, SetSdvSpeed):
                v = float(edit.speed)
                if not 0.0 <= v <= limits.MAX_SPEED_MS:
                    raise EditError(f"an SDV speed must be in 0..{limits.MAX_SPEED_MS:g} m/s")
                sdv[3] = v
            else:
                if not all(np.isfinite([edit.x, edit.y, edit.yaw])):
                    raise EditError("a placed SDV needs a finite position and heading")
                sdv[:3] = edit.x, edit.y, edit.yaw
            state = None if inp.state is None else replace(inp.state, sdv=sdv.copy())
            inp = replace(inp, sdv=sdv, speeds=speeds, state=state)
            continue
        log = edit_scene(inp.log, f, edit)
        observed = log if inp.observed is inp.log else edit_scene(inp.observed, f, edit)
        state = None if inp.state is None else _edit_state(inp.state, inp.log, log, edit)
        inp = replace(inp, log=log, observed=observed, state=state)
    return inp
