"""Built-in synthetic urban scenes: deterministic from a seed, 10 Hz, 20-25 s.

`generate(seed, family=None)` builds one scene; `synth:SEED` cycles through the eight
families of `FAMILIES` by seed (seed % 8), `synth:SEED?family=NAME` picks one of those or of
`EXTRA_FAMILIES` (outside the cycle: the parking lot).
"""

from __future__ import annotations

import numpy as np

from core.errors import SceneError
from core.geometry import resample, wrap_angle
from core.scene import MapData, Scene, Tracks, TrafficLights
from core.synth.families import DESCRIPTIONS, EXTRA_FAMILIES, FAMILIES
from core.synth.roads import STEP
from core.synth.traffic import colliding_agents, simulate

DT = 0.1  # s

__all__ = ["ALL_FAMILIES", "DESCRIPTIONS", "EXTRA_FAMILIES", "FAMILIES", "family_of", "generate"]

ALL_FAMILIES = {**FAMILIES, **EXTRA_FAMILIES}  # the cycle's first, in its order


def family_of(seed: int) -> str:
    """The family `synth:SEED` uses."""
    return list(FAMILIES)[seed % len(FAMILIES)]


def generate(seed: int, family: str | None = None) -> Scene:
    """The synthetic scene for `seed` (and `family`, default `family_of(seed)`)."""
    if family is None:
        family = family_of(seed)
    if family not in ALL_FAMILIES:
        raise SceneError(
            f"synth:{seed}?family={family}: unknown family (known: {', '.join(ALL_FAMILIES)})"
        )
    if seed < 0:
        raise SceneError(f"synth:{seed}: the seed must be >= 0")
    fam_idx = list(ALL_FAMILIES).index(family)
    rng = np.random.default_rng([seed, fam_idx, 7])
    frames = int(rng.integers(201, 252))  # 20-25 s at 10 Hz
    layout = ALL_FAMILIES[family](rng, frames)
    light_states = (
        layout.light_states if layout.light_states is not None else np.zeros((0, frames), np.int8)
    )
    traffic = simulate(layout.net, layout.agents, frames, DT, light_states)

    n_mov, n_park = len(layout.agents), len(layout.parked)
    kind = np.array([a.kind for a in layout.agents] + [p.kind for p in layout.parked], np.int8)
    size = np.array(
        [[a.length, a.width] for a in layout.agents] + [[p.length, p.width] for p in layout.parked],
        float,
    )
    xy = np.zeros((n_mov + n_park, frames, 2))
    yaw = np.zeros((n_mov + n_park, frames))
    speed = np.zeros((n_mov + n_park, frames))
    valid = np.zeros((n_mov + n_park, frames), bool)
    xy[:n_mov], yaw[:n_mov], speed[:n_mov], valid[:n_mov] = (
        traffic.xy,
        traffic.yaw,
        traffic.speed,
        traffic.valid,
    )
    for k, p in enumerate(layout.parked):
        xy[n_mov + k] = (p.x, p.y)
        yaw[n_mov + k] = p.yaw
        valid[n_mov + k] = True
    # The log must hold no collision: drop whatever the simple traffic rules let collide.
    boxes = np.concatenate(
        [xy, yaw[..., None], np.broadcast_to(size[:, None], (len(size), frames, 2))], -1
    )
    keep = np.ones(len(kind), bool)
    keep[colliding_agents(boxes, valid, keep=0)] = False
    keep &= valid.any(axis=1)
    keep[0] = True

    # A random rigid transform of the whole scene, so nothing depends on world coordinates.
    theta = rng.uniform(-np.pi, np.pi)
    shift = rng.uniform(-2000.0, 2000.0, size=2)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])

    def move(p: np.ndarray) -> np.ndarray:
        return p @ rot.T + shift

    xy = move(xy)
    yaw = wrap_angle(yaw + theta)
    vel = speed[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = np.where(valid[..., None], np.round(xy, 3), 0.0)
    yaw = np.where(valid, np.round(yaw, 4), 0.0)
    vel = np.where(valid[..., None], np.round(vel, 3), 0.0)

    def tracks(idx: np.ndarray, ids: np.ndarray) -> Tracks:
        return Tracks(
            ids=ids.astype(np.int64),
            kind=kind[idx],
            xy=xy[idx],
            yaw=yaw[idx],
            velocity=vel[idx],
            size=np.round(size[idx], 2),
            valid=valid[idx],
        )

    agent_idx = np.flatnonzero(keep[1:]) + 1
    m = layout.net.to_map()
    obstacles = m.obstacles.copy()
    if len(obstacles):
        obstacles[:, :2] = move(obstacles[:, :2])
        obstacles[:, 2] = wrap_angle(obstacles[:, 2] + theta)
    map_data = MapData(
        points=np.round(move(m.points), 3),
        starts=m.starts,
        kind=m.kind,
        lane_id=m.lane_id,
        successors=m.successors,
        obstacles=np.round(obstacles, 3),
    )
    route_pts = np.concatenate([layout.net.lanes[lane].pts for lane in layout.agents[0].lanes])
    route = np.round(move(resample(route_pts, step=2 * STEP)), 3)
    lights = TrafficLights(np.array(layout.light_lanes, np.int64).reshape(-1), light_states)
    scene = Scene(
        id=f"synth-{seed:06d}-{family}",
        dt=DT,
        sdv=tracks(np.array([0]), np.array([0])),
        agents=tracks(agent_idx, agent_idx),
        map=map_data,
        lights=lights,
        route=route,
        source="synth",
    )
    return scene.validate()
