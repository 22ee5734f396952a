"""Core scene types: the SDV, other agents, the map, traffic lights and the route.

Every array is in the world frame, metres, radians and seconds unless its docstring says
otherwise. Frames are evenly spaced by `Scene.dt`. Types are frozen; derive a changed
scene with `dataclasses.replace`.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from core import limits
from core.errors import SceneError

_ID = re.compile(limits.ID_PATTERN)


class AgentKind(IntEnum):
    """What a track is. Stored as int8 in `Tracks.kind`."""

    UNKNOWN = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    STATIC = 4  # a static obstacle that is tracked (cone, barrier, parked object)


class PolylineKind(IntEnum):
    """What a map polyline is. Stored as int8 in `MapData.kind`."""

    LANE_CENTER = 0
    LANE_BOUNDARY = 1
    ROAD_EDGE = 2
    CROSSWALK = 3  # closed polygon
    STOP_LINE = 4
    INTERSECTION = 5  # closed polygon


class LightState(IntEnum):
    """A traffic light's state for one lane. Stored as int8 in `TrafficLights.state`."""

    UNKNOWN = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


def _fail(field: str, problem: str) -> None:
    raise SceneError(f"{field}: {problem}")


def _check_array(
    field: str, arr: object, shape: tuple, dtype_kind: str, bound: float | None = None
) -> np.ndarray:
    """Check `arr` is an ndarray of `shape` (None = any) and dtype kind (`f`, `i`, `b`, `U`),
    with finite values and, given `bound`, |values| <= bound."""
    if not isinstance(arr, np.ndarray):
        _fail(field, f"expected a numpy array, got {type(arr).__name__}")
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        _fail(field, f"expected shape {want}, got {arr.shape}")
    if arr.dtype.kind not in dtype_kind:
        _fail(field, f"expected dtype kind {dtype_kind!r}, got {arr.dtype}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        _fail(field, f"non-finite value (NaN or inf) at index {bad}")
    if bound is not None and arr.size and np.abs(arr).max() > bound:
        bad = np.argwhere(np.abs(arr) > bound)[0].tolist()
        _fail(field, f"value {arr[tuple(bad)]:.6g} at index {bad} is beyond the limit {bound:g}")
    return arr


@dataclass(frozen=True, eq=False)
class Tracks:
    """A set of A tracked objects over T frames.

    ids:      (A,) int64, unique per scene (the SDV's id never repeats an agent's).
    kind:     (A,) int8, `AgentKind`.
    xy:       (A, T, 2) float64, metres, world frame; box centre.
    yaw:      (A, T) float64, radians, world frame, heading of the box's length axis.
    velocity: (A, T, 2) float64, m/s, world frame.
    size:     (A, 2) float64, metres, (length, width).
    valid:    (A, T) bool, whether the object is observed at that frame; invalid entries
              hold zeros and must be ignored.
    """

    ids: np.ndarray
    kind: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    valid: np.ndarray

    @property
    def num_objects(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.xy.shape[1])

    @property
    def speed(self) -> np.ndarray:
        """(A, T) float64, m/s."""
        return np.linalg.norm(self.velocity, axis=-1)

    def boxes(self) -> np.ndarray:
        """(A, T, 5) float64 oriented boxes (x, y, yaw, length, width)."""
        a, t = self.yaw.shape
        size = np.broadcast_to(self.size[:, None, :], (a, t, 2))
        return np.concatenate([self.xy, self.yaw[..., None], size], axis=-1)

    def select(self, index: np.ndarray) -> Tracks:
        """The tracks at `index` (an int or bool array over A), in that order."""
        return Tracks(
            ids=self.ids[index],
            kind=self.kind[index],
            xy=self.xy[index],
            yaw=self.yaw[index],
            velocity=self.velocity[index],
            size=self.size[index],
            valid=self.valid[index],
        )

    def validate(self, name: str = "tracks", num_frames: int | None = None) -> None:
        ids = _check_array(f"{name}.ids", self.ids, (None,), "i")
        a = ids.shape[0]
        if a > limits.MAX_AGENTS:
            _fail(f"{name}.ids", f"{a} objects, more than the limit {limits.MAX_AGENTS}")
        t = num_frames
        xy = _check_array(f"{name}.xy", self.xy, (a, t, 2), "f", limits.MAX_COORD_M)
        t = xy.shape[1]
        if a * t > limits.MAX_AGENT_FRAMES:
            _fail(f"{name}.xy", f"{a} objects x {t} frames, more than {limits.MAX_AGENT_FRAMES}")
        _check_array(f"{name}.kind", self.kind, (a,), "i")
        _check_array(f"{name}.yaw", self.yaw, (a, t), "f", limits.MAX_YAW_RAD)
        vel = _check_array(f"{name}.velocity", self.velocity, (a, t, 2), "f")
        size = _check_array(f"{name}.size", self.size, (a, 2), "f", limits.MAX_SIZE_M)
        _check_array(f"{name}.valid", self.valid, (a, t), "b")
        speed = np.linalg.norm(vel, axis=-1)
        if speed.size and speed.max() > limits.MAX_SPEED_MS:
            i, k = np.argwhere(speed > limits.MAX_SPEED_MS)[0].tolist()
            _fail(
                f"{name}.velocity",
                f"{speed[i, k]:.6g} m/s (object {int(ids[i])}, frame {k}) is beyond the "
                f"limit {limits.MAX_SPEED_MS:g} m/s",
            )
        if len(np.unique(ids)) != a:
            _fail(f"{name}.ids", "ids are not unique")
        if a and (self.kind.min() < 0 or self.kind.max() > max(AgentKind)):
            _fail(f"{name}.kind", f"values must be AgentKind 0..{int(max(AgentKind))}")
        if a and (size <= 0).any():
            bad = int(np.argwhere((size <= 0).any(axis=1))[0, 0])
            _fail(f"{name}.size", f"length and width must be > 0 (object {int(ids[bad])})")


@dataclass(frozen=True, eq=False)
class MapData:
    """The static map as E polylines stored flat, plus static obstacles.

    points:     (P, 2) float64, metres, world frame; polyline e is
                points[starts[e]:starts[e + 1]].
    starts:     (E + 1,) int64, increasing, starts[0] == 0, starts[-1] == P.
    kind:       (E,) int8, `PolylineKind`.
    lane_id:    (E,) int64, the lane's id for LANE_CENTER polylines, -1 for the others.
    successors: (S, 2) int64 pairs (lane id, successor lane id); a successor may name a lane
                that is not in this map (real maps are cut at their edges).
    obstacles:  (O, 5) float64 static obstacle boxes (x, y, yaw, length, width).
    """

    points: np.ndarray
    starts: np.ndarray
    kind: np.ndarray
    lane_id: np.ndarray
    successors: np.ndarray
    obstacles: np.ndarray

    @staticmethod
    def empty() -> MapData:
        return MapData(
            points=np.zeros((0, 2)),
            starts=np.zeros(1, np.int64),
            kind=np.zeros(0, np.int8),
            lane_id=np.zeros(0, np.int64),
            successors=np.zeros((0, 2), np.int64),
            obstacles=np.zeros((0, 5)),
        )

    @staticmethod
    def from_polylines(
        polys: list[tuple[int, int, np.ndarray]],
        successors: list[tuple[int, int]],
        obstacles: list | np.ndarray | None = None,
    ) -> MapData:
        """MapData from (PolylineKind, lane id or -1, (K, 2+) points) triples; polylines of
        fewer than 2 points are dropped, lane ids kept for lane centrelines only."""
        polys = [(k, i, np.asarray(p, np.float64)[:, :2]) for k, i, p in polys if len(p) >= 2]
        polys = [(k, i if k == PolylineKind.LANE_CENTER else -1, p) for k, i, p in polys]
        return MapData(
            points=np.concatenate([p for _, _, p in polys]) if polys else np.zeros((0, 2)),
            starts=np.cumsum([0] + [len(p) for _, _, p in polys]).astype(np.int64),
            kind=np.array([k for k, _, _ in polys], np.int8),
            lane_id=np.array([i for _, i, _ in polys], np.int64),
            successors=np.array(successors, np.int64).reshape(-1, 2),
            obstacles=np.array([] if obstacles is None else obstacles, np.float64).reshape(-1, 5),
        )

    @property
    def num_polylines(self) -> int:
        return int(self.kind.shape[0])

    def polyline(self, e: int) -> np.ndarray:
        """(K, 2) float64 points of polyline e."""
        return self.points[self.starts[e] : self.starts[e + 1]]

    def validate(self) -> None:
        pts = _check_array("map.points", self.points, (None, 2), "f", limits.MAX_COORD_M)
        if pts.shape[0] > limits.MAX_MAP_POINTS:
            _fail("map.points", f"{pts.shape[0]} points, more than {limits.MAX_MAP_POINTS}")
        starts = _check_array("map.starts", self.starts, (None,), "i")
        e = starts.shape[0] - 1
        for f in ("starts", "successors", "obstacles"):
            if getattr(self, f).shape[0] > limits.MAX_MAP_POLYLINES + 1:
                _fail(f"map.{f}", f"more than {limits.MAX_MAP_POLYLINES} entries")
        if e < 0 or starts[0] != 0 or starts[-1] != pts.shape[0]:
            _fail("map.starts", f"must run from 0 to the number of points ({pts.shape[0]})")
        if (np.diff(starts) < 2).any():
            _fail("map.starts", "every polyline needs at least 2 points")
        _check_array("map.kind", self.kind, (e,), "i")
        _check_array("map.lane_id", self.lane_id, (e,), "i")
        _check_array("map.successors", self.successors, (None, 2), "i")
        obs = _check_array("map.obstacles", self.obstacles, (None, 5), "f", limits.MAX_COORD_M)
        if e and (self.kind.min() < 0 or self.kind.max() > max(PolylineKind)):
            _fail("map.kind", f"values must be PolylineKind 0..{int(max(PolylineKind))}")
        if ((self.kind == PolylineKind.LANE_CENTER) != (self.lane_id >= 0)).any():
            _fail("map.lane_id", "lane centrelines need an id >= 0 and other polylines -1")
        if (obs[:, 3:] <= 0).any() or (obs[:, 3:] > limits.MAX_SIZE_M).any():
            _fail("map.obstacles", f"length and width must be in (0, {limits.MAX_SIZE_M:g}] m")


@dataclass(frozen=True, eq=False)
class TrafficLights:
    """Per-frame traffic-light states for L controlled lanes.

    lane_ids: (L,) int64, the lane each light controls (its stop line is at the lane's end).
    state:    (L, T) int8, `LightState` per frame.
    """

    lane_ids: np.ndarray
    state: np.ndarray

    @staticmethod
    def empty(num_frames: int) -> TrafficLights:
        return TrafficLights(np.zeros(0, np.int64), np.zeros((0, num_frames), np.int8))

    def validate(self, num_frames: int) -> None:
        ids = _check_array("lights.lane_ids", self.lane_ids, (None,), "i")
        st = _check_array("lights.state", self.state, (ids.shape[0], num_frames), "i")
        if st.size and (st.min() < 0 or st.max() > max(LightState)):
            _fail("lights.state", "values must be LightState 0..3")


@dataclass(frozen=True, eq=False)
class Scene:
    """One logged (or generated) driving scene.

    id:      a unique name, e.g. `synth-000042-cut_in`.
    dt:      seconds between frames (0.1 for every built-in source).
    sdv:     the self-driving vehicle's logged drive, `Tracks` with A == 1, valid everywhere.
    agents:  every other road user, `Tracks` with the same T.
    map:     `MapData`.
    lights:  `TrafficLights` over the same T.
    route:   (R, 2) float64, metres, world frame: centreline of the lanes the SDV should follow.
    source:  where it came from: `synth`, `mcap`, `av2`, `l5kit`, `scenarionet`.
    """

    id: str
    dt: float
    sdv: Tracks
    agents: Tracks
    map: MapData
    lights: TrafficLights
    route: np.ndarray
    source: str

    @property
    def num_frames(self) -> int:
        return self.sdv.num_frames

    @property
    def duration_s(self) -> float:
        return (self.num_frames - 1) * self.dt

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)

    def validate(self) -> Scene:
        """Raise `SceneError` naming the first bad field; return self when valid."""
        if not isinstance(self.id, str) or not _ID.fullmatch(self.id):
            _fail(
                "id",
                f"{self.id!r} is not a scene id: 1-128 characters of A-Z a-z 0-9 . _ -, "
                "not starting with . _ or -",
            )
        lo, hi = limits.DT_RANGE_S
        if not (isinstance(self.dt, float) and np.isfinite(self.dt) and lo <= self.dt <= hi):
            _fail("dt", f"must be a float in [{lo:g}, {hi:g}] s, got {self.dt!r}")
        self.sdv.validate("sdv")
        if self.sdv.num_objects != 1:
            _fail("sdv", f"must hold exactly one track, got {self.sdv.num_objects}")
        t = self.num_frames
        if t < 1:
            _fail("sdv.xy", "scene has zero frames")
        if t > limits.MAX_FRAMES:
            _fail("sdv.xy", f"{t} frames, more than the limit {limits.MAX_FRAMES}")
        if not self.sdv.valid.all():
            _fail("sdv.valid", "the SDV must be valid at every frame")
        self.agents.validate("agents", num_frames=t)
        if np.isin(self.agents.ids, self.sdv.ids).any():
            _fail("agents.ids", "an agent shares the SDV's id")
        self.map.validate()
        self.lights.validate(t)
        route = _check_array("route", self.route, (None, 2), "f", limits.MAX_COORD_M)
        if route.shape[0] > limits.MAX_MAP_POINTS:
            _fail("route", f"{route.shape[0]} points, more than {limits.MAX_MAP_POINTS}")
        return self


def safe_name(text: str) -> str:
    """`text` as a file-name stem that `limits.ID_PATTERN` accepts: other characters become
    `_`, a leading `.`, `_` or `-` is dropped, at most 128 characters."""
    out = re.sub(r"[^A-Za-z0-9._-]", "_", str(text)).lstrip("._-")[:128]
    return out or "scene"


def transform_scene(scene: Scene, yaw: float, shift: np.ndarray) -> Scene:
    """The same scene moved rigidly: rotated by `yaw` (rad) about the origin, then shifted."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    shift = np.asarray(shift, np.float64)

    def pts(p):
        return p @ rot.T + shift

    def tracks(tr: Tracks) -> Tracks:
        v = tr.valid[..., None]
        return dataclasses.replace(
            tr,
            xy=np.where(v, pts(tr.xy), 0.0),
            yaw=np.where(tr.valid, (tr.yaw + yaw + np.pi) % (2 * np.pi) - np.pi, 0.0),
            velocity=np.where(v, tr.velocity @ rot.T, 0.0),
        )

    obs = scene.map.obstacles.copy()
    obs[:, :2] = pts(obs[:, :2])
    obs[:, 2] += yaw
    return dataclasses.replace(
        scene,
        sdv=tracks(scene.sdv),
        agents=tracks(scene.agents),
        map=dataclasses.replace(scene.map, points=pts(scene.map.points), obstacles=obs),
        route=pts(scene.route),
    )
