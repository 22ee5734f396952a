"""Shared pieces of the importers: resampling tracks onto a 10 Hz grid, yaw clean-up,
lane centrelines from boundaries, and the Scene assembly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import arc_length, resample, wrap_angle
from core.scene import MapData, Scene, Tracks, TrafficLights

DT = 0.1
MAX_GAP_S = 0.35  # a track is not interpolated across a longer gap


@dataclass
class RawTrack:
    """One object's observations at its own times (seconds)."""

    kind: int
    t: np.ndarray  # (K,)
    xy: np.ndarray  # (K, 2)
    yaw: np.ndarray  # (K,)
    size: tuple[float, float]
    velocity: np.ndarray | None = None  # (K, 2)


def fix_yaw(yaw: np.ndarray) -> np.ndarray:
    """Unwrapped yaw with pi flips (a box seen the other way round) undone."""
    yaw = np.asarray(yaw, np.float64)
    if len(yaw) < 2:
        return yaw.copy()
    d = wrap_angle(np.diff(yaw))
    flip = np.abs(d) > 2.6  # ~150 deg in one step: the detector turned the box round
    d = np.where(flip, wrap_angle(d - np.pi), d)
    return yaw[0] + np.concatenate([[0.0], np.cumsum(d)])


def to_grid(
    tr: RawTrack, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xy (T, 2), yaw (T,), velocity (T, 2), valid (T,) on `grid` (seconds)."""
    order = np.argsort(tr.t)
    t, xy, yaw = tr.t[order], tr.xy[order], fix_yaw(tr.yaw[order])
    n = len(grid)
    tol = DT / 4  # logs are not exactly at 10 Hz: accept a quarter step at either end
    valid = (grid >= t[0] - tol) & (grid <= t[-1] + tol)
    if len(t) > 1:  # no interpolation across gaps
        k = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
        gap = t[k] - t[k - 1]
        near = np.minimum(np.abs(grid - t[k]), np.abs(grid - t[k - 1]))
        valid &= (gap <= MAX_GAP_S) | (near <= tol)
    else:
        valid &= np.abs(grid - t[0]) <= DT / 2
    out_xy = np.stack([np.interp(grid, t, xy[:, 0]), np.interp(grid, t, xy[:, 1])], -1)
    out_yaw = np.interp(grid, t, yaw)
    if tr.velocity is not None and np.abs(tr.velocity).sum() > 0:
        v = tr.velocity[order]
        vel = np.stack([np.interp(grid, t, v[:, 0]), np.interp(grid, t, v[:, 1])], -1)
    else:  # velocities are often missing or zero: derive them from positions
        vel = np.gradient(out_xy, DT, axis=0) if n > 1 else np.zeros((n, 2))
    valid_f = valid[:, None]
    return (
        np.where(valid_f, out_xy, 0.0),
        np.where(valid, wrap_angle(out_yaw), 0.0),
        np.where(valid_f, vel, 0.0),
        valid,
    )


def tracks_on_grid(raw: list[RawTrack], grid: np.ndarray, ids: np.ndarray) -> Tracks:
    a, t = len(raw), len(grid)
    xy, yaw, vel, valid = (
        np.zeros((a, t, 2)),
        np.zeros((a, t)),
        np.zeros((a, t, 2)),
        np.zeros((a, t), bool),
    )
    for i, r in enumerate(raw):
        xy[i], yaw[i], vel[i], valid[i] = to_grid(r, grid)
    size = np.array([r.size for r in raw], np.float64).reshape(a, 2)
    return Tracks(
        ids=ids.astype(np.int64),
        kind=np.array([r.kind for r in raw], np.int8).reshape(a),
        xy=xy,
        yaw=yaw,
        velocity=vel,
        size=np.maximum(size, 0.1),
        valid=valid,
    )


def centreline(left: np.ndarray, right: np.ndarray, num: int | None = None) -> np.ndarray:
    """The centre of a lane from its boundaries, both resampled by arc length."""
    if num is None:
        num = max(2, int(np.ceil(max(arc_length(left)[-1], arc_length(right)[-1]) / 1.0)) + 1)
    return (resample(left, num=num) + resample(right, num=num)) / 2


build_map = MapData.from_polylines


def assemble(
    scene_id: str,
    source: str,
    sdv: RawTrack,
    agents: list[RawTrack],
    map_data: MapData,
    grid: np.ndarray,
    lights: TrafficLights | None = None,
    route: np.ndarray | None = None,
) -> Scene:
    """The Scene on `grid`; the SDV must be observed over the whole grid."""
    sdv_tracks = tracks_on_grid([sdv], grid, np.array([0]))
    ag = tracks_on_grid(agents, grid, np.arange(1, len(agents) + 1))
    keep = ag.valid.any(1)
    ag = ag.select(np.flatnonzero(keep))
    if route is None:
        route = resample(sdv_tracks.xy[0], step=2.0) if len(grid) > 1 else sdv_tracks.xy[0]
    return Scene(
        id=scene_id,
        dt=DT,
        sdv=sdv_tracks,
        agents=ag,
        map=map_data,
        lights=lights if lights is not None else TrafficLights.empty(len(grid)),
        route=np.asarray(route, np.float64),
        source=source,
    ).validate()


def grid_over(t0: float, t1: float) -> np.ndarray:
    """10 Hz times from t0 covering t1 (to within a quarter step)."""
    n = int(np.floor((t1 - t0) / DT + 0.25)) + 1
    return t0 + np.arange(n) * DT
