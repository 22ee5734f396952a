"""ScenarioNet scenario descriptions (nuScenes, Waymo, ... converted by ScenarioNet): tracks
with state arrays and `valid`, `metadata.sdc_id`, `map_features` (lanes, road lines, road
edges, crosswalks, stop signs) and `dynamic_map_states` (traffic lights). These are
pickles: read only through the restricted unpickler (numpy arrays and containers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core import limits
from core.errors import SceneError
from core.real.common import RawTrack, assemble, build_map, grid_over, reading
from core.real.safe_pickle import load_pickle
from core.scene import AgentKind, LightState, PolylineKind, Scene, TrafficLights

KINDS = {
    "VEHICLE": AgentKind.VEHICLE,
    "PEDESTRIAN": AgentKind.PEDESTRIAN,
    "CYCLIST": AgentKind.CYCLIST,
    "TRAFFIC_CONE": AgentKind.STATIC,
    "TRAFFIC_BARRIER": AgentKind.STATIC,
    "TRAFFIC_OBJECT": AgentKind.STATIC,
}
LIGHT = {
    "LANE_STATE_STOP": LightState.RED,
    "LANE_STATE_ARROW_STOP": LightState.RED,
    "LANE_STATE_FLASHING_STOP": LightState.RED,
    "LANE_STATE_CAUTION": LightState.YELLOW,
    "LANE_STATE_ARROW_CAUTION": LightState.YELLOW,
    "LANE_STATE_FLASHING_CAUTION": LightState.YELLOW,
    "LANE_STATE_GO": LightState.GREEN,
    "LANE_STATE_ARROW_GO": LightState.GREEN,
    "TRAFFIC_LIGHT_RED": LightState.RED,
    "TRAFFIC_LIGHT_YELLOW": LightState.YELLOW,
    "TRAFFIC_LIGHT_GREEN": LightState.GREEN,
}


def _kind_of_feature(ty: str) -> PolylineKind | None:
    if ty.startswith("LANE"):
        return PolylineKind.LANE_CENTER
    if ty.startswith("ROAD_LINE"):
        return PolylineKind.LANE_BOUNDARY
    if ty.startswith("ROAD_EDGE") or ty == "BOUNDARY_LINE":
        return PolylineKind.ROAD_EDGE
    if ty == "CROSSWALK":
        return PolylineKind.CROSSWALK
    if ty == "STOP_SIGN":
        return PolylineKind.STOP_LINE
    return None


def _arr(x) -> np.ndarray:
    return np.asarray(x, np.float64)


def load(rest: str, uri: str) -> Scene:
    path = Path(rest)
    if not path.exists():
        raise SceneError(f"{uri}: no such file")
    d = load_pickle(path)
    with reading(path, "ScenarioNet scenario"):
        return _scene(d, path)


def _dict(d: dict, key: str, path: Path, required: bool = True) -> dict:
    v = d.get(key) if required is False else d[key]
    if v is None and not required:
        return {}
    if not isinstance(v, dict):
        raise SceneError(f"{path}: {key} is a {type(v).__name__}, not a dict")
    for k, item in v.items():
        if not isinstance(item, dict):
            raise SceneError(f"{path}: {key}[{k!r}] is a {type(item).__name__}, not a dict")
    return v


def _scene(d: dict, path: Path) -> Scene:
    if not isinstance(d, dict):
        raise SceneError(f"{path}: the pickle holds a {type(d).__name__}, not a scenario dict")
    meta = d["metadata"]
    if not isinstance(meta, dict):
        raise SceneError(f"{path}: metadata is a {type(meta).__name__}, not a dict")
    sdc = meta["sdc_id"]
    n = int(d["length"])
    if not 1 <= n <= limits.MAX_FRAMES:
        raise SceneError(f"{path}: length {n} is not in 1..{limits.MAX_FRAMES}")
    rate = meta.get("sample_rate", 0.1)
    rate = 0.1 if rate is None else float(rate)
    lo, hi = limits.DT_RANGE_S
    if not (np.isfinite(rate) and lo <= rate <= hi):
        raise SceneError(f"{path}: sample_rate {rate!r} s is not in [{lo:g}, {hi:g}]")
    tracks = _dict(d, "tracks", path)
    if len(tracks) > limits.MAX_AGENTS + 1:
        raise SceneError(f"{path}: {len(tracks)} tracks, more than {limits.MAX_AGENTS}")
    t = np.arange(n) * rate
    raws, sdv = [], None
    for tid, tr in tracks.items():
        st = tr["state"]
        if not isinstance(st, dict):
            raise SceneError(f"{path}: tracks[{tid!r}].state is not a dict")
        valid = _arr(st["valid"]).reshape(-1) > 0.5
        if not valid.any():
            continue
        size = (
            float(np.median(_arr(st["length"]).reshape(-1)[valid])),
            float(np.median(_arr(st["width"]).reshape(-1)[valid])),
        )
        r = RawTrack(
            int(KINDS.get(tr["type"], AgentKind.UNKNOWN)),
            t[valid],
            _arr(st["position"])[valid, :2],
            _arr(st["heading"]).reshape(-1)[valid],
            size,
            _arr(st["velocity"])[valid, :2] if "velocity" in st else None,
        )
        if tid == sdc:
            sdv = r
        else:
            raws.append(r)
    if sdv is None:
        raise SceneError(f"{path}: the sdc_id {sdc!r} has no track")
    polys, lane_ids, succ, obstacles = [], {}, [], []
    for fid, feat in _dict(d, "map_features", path, required=False).items():
        kind = _kind_of_feature(str(feat.get("type", "")))
        if kind is None:
            continue
        if kind == PolylineKind.STOP_LINE:
            p = _arr(feat.get("position", [0, 0, 0])).reshape(-1)[:2]
            polys.append((kind, -1, np.stack([p - [0.5, 0], p + [0.5, 0]])))
            continue
        pts = feat.get("polyline", feat.get("polygon"))
        if kind == PolylineKind.CROSSWALK and "polygon" in feat:
            pts = feat["polygon"]
        pts = _arr(pts).reshape(-1, _arr(pts).shape[-1])[:, :2] if len(pts) else np.zeros((0, 2))
        if kind == PolylineKind.CROSSWALK and len(pts) >= 3:
            pts = np.concatenate([pts, pts[:1]])
        lid = -1
        if kind == PolylineKind.LANE_CENTER:
            lid = lane_ids.setdefault(str(fid), len(lane_ids))
        polys.append((kind, lid, pts))
        for s in feat.get("exit_lanes", []) if kind == PolylineKind.LANE_CENTER else []:
            succ.append((str(fid), str(s)))
    successors = [
        (lane_ids[a], lane_ids.setdefault(b, len(lane_ids))) for a, b in succ if a in lane_ids
    ]
    grid = grid_over(float(sdv.t.min()), float(sdv.t.max()))
    # traffic lights: a state per lane and frame, resampled by nearest frame
    rows, states = [], []
    for light in _dict(d, "dynamic_map_states", path, required=False).values():
        lane = str(light.get("lane", ""))
        obj = light.get("state", {}).get("object_state", [])
        if lane not in lane_ids or not len(obj):
            continue
        k = np.clip(np.round(grid / rate).astype(int), 0, len(obj) - 1)
        states.append([int(LIGHT.get(str(obj[i]), LightState.UNKNOWN)) for i in k])
        rows.append(lane_ids[lane])
    lights = TrafficLights(
        np.array(rows, np.int64), np.array(states, np.int8).reshape(len(rows), len(grid))
    )
    return assemble(
        f"scenarionet-{d.get('id', path.stem)}",  # made a safe id by assemble
        "scenarionet",
        sdv,
        raws,
        build_map(polys, successors, obstacles),
        grid,
        lights,
    )
