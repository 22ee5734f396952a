"""Shared pieces of the importers: resampling tracks onto a 10 Hz grid, yaw clean-up,
lane centrelines from boundaries, and the Scene assembly."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import numpy as np

from core import limits
from core.errors import SceneError
from core.geometry import arc_length, resample, wrap_angle
from core.kinematics import track_velocity
from core.scene import AgentKind, MapData, Scene, Tracks, TrafficLights, safe_name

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


ELONGATED = (AgentKind.VEHICLE, AgentKind.CYCLIST)  # boxes longer than wide
SELF_RADIUS_M = 1.0
"""An agent whose centre stays within this of the SDV's (in 80 % of its frames) is the SDV
seen by its own sensors, and is dropped."""

SPEED_FILTER_FRAMES = 5
"""Velocities (given or derived from positions) are filtered over each stretch of a track
observed without a gap: a median over this many frames (0.5 s; a one-frame jump of the
detected position, which differentiates into a spike of tens of m/s, goes), then a mean
over as many."""

MAX_TRACK_ACCEL = 8.0
"""m/s^2: then the speed changes by at most this much a second (a hard brake): the mean of
the speed bounded forwards and bounded backwards in time (each within the bound, so their
mean is, and their lags cancel)."""

MIN_SIZE_M = 0.1
"""Real detectors report 0 for an extent they did not measure: such sizes are raised to
this; a negative or non-finite size is refused."""


@contextlib.contextmanager
def reading(path, what: str):
    """Errors while reading `path` become one `SceneError` that names it: a malformed file
    (a missing key, a wrong type, a bad shape) says so instead of raising a traceback."""
    try:
        yield
    except SceneError as e:
        if str(e).startswith(str(path)):
            raise
        raise SceneError(f"{path}: {e}") from None
    except (
        KeyError,
        TypeError,
        ValueError,
        IndexError,
        AttributeError,
        OverflowError,
        RecursionError,
        MemoryError,
        ZeroDivisionError,
    ) as e:
        raise SceneError(f"{path}: not a valid {what} ({type(e).__name__}: {e})") from None


def check_raw(tr: RawTrack, name: str) -> None:
    """Refuse a raw track with non-finite or absurd values, naming it."""
    for field, arr in (("times", tr.t), ("positions", tr.xy), ("headings", tr.yaw)):
        a = np.asarray(arr, np.float64)
        if not np.isfinite(a).all():
            raise SceneError(f"{name}: non-finite {field} (NaN or inf)")
    if np.abs(tr.xy).max(initial=0.0) > limits.MAX_COORD_M:
        raise SceneError(f"{name}: a position beyond {limits.MAX_COORD_M:g} m")
    if len(tr.t) != len(tr.xy) or len(tr.t) != len(tr.yaw):
        raise SceneError(
            f"{name}: {len(tr.t)} times, {len(tr.xy)} positions, {len(tr.yaw)} headings"
        )
    size = np.asarray(tr.size, np.float64)
    if size.shape != (2,) or not np.isfinite(size).all() or (size < 0).any():
        raise SceneError(f"{name}: size {tuple(size.tolist())} must be two finite numbers >= 0")
    if (size > limits.MAX_SIZE_M).any():
        raise SceneError(f"{name}: size {tuple(size.tolist())} beyond {limits.MAX_SIZE_M:g} m")
    if tr.velocity is not None and not np.isfinite(np.asarray(tr.velocity, np.float64)).all():
        raise SceneError(f"{name}: non-finite velocities (NaN or inf)")


def length_first(tr: RawTrack, elongated: bool) -> RawTrack:
    """Boxes are (length along the heading, width). Some sources give a vehicle's the other
    way round (ScenarioNet's nuScenes conversion does for the ego): for vehicles and
    cyclists, a width above the length is swapped back."""
    length, width = tr.size
    if elongated and width > length:
        return dataclasses.replace(tr, size=(width, length))
    return tr


def fix_yaw(yaw: np.ndarray) -> np.ndarray:
    """Unwrapped yaw with pi flips (a box seen the other way round) undone."""
    yaw = np.asarray(yaw, np.float64)
    if len(yaw) < 2:
        return yaw.copy()
    d = wrap_angle(np.diff(yaw))
    flip = np.abs(d) > 2.6  # ~150 deg in one step: the detector turned the box round
    d = np.where(flip, wrap_angle(d - np.pi), d)
    return yaw[0] + np.concatenate([[0.0], np.cumsum(d)])


def _filtered(x: np.ndarray, k: int, reduce) -> np.ndarray:
    """x (T, ...) filtered by `reduce` over a centred window of k (odd) frames, edges padded."""
    from numpy.lib.stride_tricks import sliding_window_view

    h = k // 2
    pad = np.concatenate([np.repeat(x[:1], h, 0), x, np.repeat(x[-1:], h, 0)])
    return reduce(sliding_window_view(pad, k, axis=0), axis=-1)


def _rate_limited(speed: np.ndarray, step: float) -> np.ndarray:
    """speed (T,) with |change| <= step a frame: the mean of the forward- and the
    backward-bounded profiles."""
    fwd, bwd = speed.copy(), speed.copy()
    for t in range(1, len(speed)):
        fwd[t] = np.clip(fwd[t], fwd[t - 1] - step, fwd[t - 1] + step)
    for t in range(len(speed) - 2, -1, -1):
        bwd[t] = np.clip(bwd[t], bwd[t + 1] - step, bwd[t + 1] + step)
    return (fwd + bwd) / 2


def smooth_velocity(vel: np.ndarray, valid: np.ndarray, dt: float = DT) -> np.ndarray:
    """vel (T, 2) m/s filtered per stretch of `valid` (T,) frames: median then mean over
    `SPEED_FILTER_FRAMES`, then the speed bounded to change by `MAX_TRACK_ACCEL`; the
    direction kept. Frames outside `valid` are returned as they were."""
    out = vel.copy()
    edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(np.int8), [0]])))
    for i, j in zip(edges[::2], edges[1::2], strict=True):
        seg = vel[i:j]
        k = min(SPEED_FILTER_FRAMES, len(seg) - (len(seg) + 1) % 2)  # odd, <= its length
        if k >= 3:
            seg = _filtered(_filtered(seg, k, np.median), k, np.mean)
        speed = np.linalg.norm(seg, axis=-1)
        unit = np.where(speed[:, None] > 1e-6, seg / np.maximum(speed, 1e-6)[:, None], 0.0)
        out[i:j] = unit * _rate_limited(speed, MAX_TRACK_ACCEL * dt)[:, None]
    return out


def to_grid(
    tr: RawTrack, grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xy (T, 2), yaw (T,), velocity (T, 2), valid (T,) on `grid` (seconds)."""
    order = np.argsort(tr.t)
    t, xy, yaw = tr.t[order], tr.xy[order], fix_yaw(tr.yaw[order])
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
        vel = track_velocity(out_xy, valid, DT)  # over the observed frames only
    vel = smooth_velocity(vel, valid)
    valid_f = valid[:, None]
    return (
        np.where(valid_f, out_xy, 0.0),
        np.where(valid, wrap_angle(out_yaw), 0.0),
        np.where(valid_f, vel, 0.0),
        valid,
    )


def tracks_on_grid(raw: list[RawTrack], grid: np.ndarray, ids: np.ndarray) -> Tracks:
    a, t = len(raw), len(grid)
    if a > limits.MAX_AGENTS or a * t > limits.MAX_AGENT_FRAMES:
        raise SceneError(
            f"{a} tracks x {t} frames is beyond the limits ({limits.MAX_AGENTS} tracks, "
            f"{limits.MAX_AGENT_FRAMES} track-frames)"
        )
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
        size=np.maximum(size, MIN_SIZE_M),
        valid=valid,
    )


def centreline(left: np.ndarray, right: np.ndarray, num: int | None = None) -> np.ndarray:
    """The centre of a lane from its boundaries, both resampled by arc length."""
    if num is None:
        length = max(arc_length(left)[-1], arc_length(right)[-1])
        num = max(2, min(limits.MAX_LANE_POINTS, int(np.ceil(length / 1.0)) + 1))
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
    check_raw(sdv, "the SDV's track")
    for i, r in enumerate(agents):
        check_raw(r, f"track {i}")
    sdv = length_first(sdv, elongated=True)
    agents = [length_first(r, r.kind in ELONGATED) for r in agents]
    sdv_tracks = tracks_on_grid([sdv], grid, np.array([0]))
    ag = tracks_on_grid(agents, grid, np.arange(1, len(agents) + 1))
    near = np.linalg.norm(ag.xy - sdv_tracks.xy, axis=-1) < SELF_RADIUS_M
    itself = (near & ag.valid).sum(1) >= 0.8 * np.maximum(ag.valid.sum(1), 1)
    keep = ag.valid.any(1) & ~itself
    ag = ag.select(np.flatnonzero(keep))
    if route is None:
        route = resample(sdv_tracks.xy[0], step=2.0) if len(grid) > 1 else sdv_tracks.xy[0]
    return Scene(
        id=safe_name(scene_id),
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
    if not (np.isfinite(t0) and np.isfinite(t1) and t1 >= t0):
        raise SceneError(f"the SDV's times run from {t0} to {t1} s")
    if (t1 - t0) / DT >= limits.MAX_FRAMES:
        raise SceneError(
            f"{t1 - t0:.6g} s of log is more than {limits.MAX_FRAMES} frames at {1 / DT:g} Hz"
        )
    n = int(np.floor((t1 - t0) / DT + 0.25)) + 1
    return t0 + np.arange(n) * DT
