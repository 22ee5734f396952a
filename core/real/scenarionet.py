"""ScenarioNet scenario descriptions (nuScenes, Waymo, ... converted by ScenarioNet): tracks
with state arrays and `valid`, `metadata.sdc_id`, `map_features` (lanes, road lines, road
edges, crosswalks, stop signs) and `dynamic_map_states` (traffic lights). These are
pickles: read only through the restricted unpickler (numpy arrays and containers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import SceneError
from core.real.common import RawTrack, assemble, build_map, grid_over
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
    try:
        return _scene(d, path)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise SceneError(f"{path}: not a ScenarioNet scenario ({type(e).__name__}: {e})") from None


def _scene(d: dict, path: Path) -> Scene:
    meta = d["metadata"]
    sdc = meta["sdc_id"]
    n = int(d["length"])
    rate = float(meta.get("sample_rate", 0.1) or 0.1)
    t = np.arange(n) * rate
    raws, sdv = [], None
    for tid, tr in d["tracks"].items():
        st = tr["state"]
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
    for fid, feat in d.get("map_features", {}).items():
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
    for light in d.get("dynamic_map_states", {}).values():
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
        f"scenarionet-{d.get('id', path.stem)}",
        "scenarionet",
        sdv,
        raws,
        build_map(polys, successors, obstacles),
        grid,
        lights,
    )
