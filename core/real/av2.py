"""Argoverse 2: a motion-forecasting scenario directory (parquet + log_map_archive JSON) or a
sensor log directory (annotations.feather in the ego frame, city_SE3_egovehicle.feather
poses matched by exact timestamp, quaternions w first, and map/log_map_archive_*.json).

Motion-forecasting tracks carry no sizes: `FORECASTING_SIZES` gives documented defaults
per object type (length, width in metres).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core import limits
from core.errors import SceneError
from core.geometry import wrap_angle
from core.real.common import RawTrack, assemble, build_map, centreline, grid_over, reading
from core.scene import AgentKind, PolylineKind, Scene

FORECASTING_KINDS = {
    "vehicle": AgentKind.VEHICLE,
    "bus": AgentKind.VEHICLE,
    "motorcyclist": AgentKind.CYCLIST,
    "cyclist": AgentKind.CYCLIST,
    "riderless_bicycle": AgentKind.CYCLIST,
    "pedestrian": AgentKind.PEDESTRIAN,
    "static": AgentKind.STATIC,
    "construction": AgentKind.STATIC,
    "background": AgentKind.UNKNOWN,
    "unknown": AgentKind.UNKNOWN,
}
FORECASTING_SIZES = {
    "vehicle": (4.5, 2.0),
    "bus": (12.0, 2.6),
    "motorcyclist": (2.0, 0.8),
    "cyclist": (1.8, 0.7),
    "riderless_bicycle": (1.8, 0.6),
    "pedestrian": (0.7, 0.7),
    "static": (1.0, 1.0),
    "construction": (1.0, 1.0),
    "background": (1.0, 1.0),
    "unknown": (1.0, 1.0),
}
SENSOR_KINDS = {
    "REGULAR_VEHICLE": AgentKind.VEHICLE,
    "LARGE_VEHICLE": AgentKind.VEHICLE,
    "BUS": AgentKind.VEHICLE,
    "BOX_TRUCK": AgentKind.VEHICLE,
    "TRUCK": AgentKind.VEHICLE,
    "TRUCK_CAB": AgentKind.VEHICLE,
    "VEHICULAR_TRAILER": AgentKind.VEHICLE,
    "SCHOOL_BUS": AgentKind.VEHICLE,
    "ARTICULATED_BUS": AgentKind.VEHICLE,
    "MESSAGE_BOARD_TRAILER": AgentKind.VEHICLE,
    "RAILED_VEHICLE": AgentKind.VEHICLE,
    "PEDESTRIAN": AgentKind.PEDESTRIAN,
    "OFFICIAL_SIGNALER": AgentKind.PEDESTRIAN,
    "WHEELED_RIDER": AgentKind.CYCLIST,
    "BICYCLIST": AgentKind.CYCLIST,
    "MOTORCYCLIST": AgentKind.CYCLIST,
    "BICYCLE": AgentKind.CYCLIST,
    "MOTORCYCLE": AgentKind.CYCLIST,
    "WHEELED_DEVICE": AgentKind.CYCLIST,
    "WHEELCHAIR": AgentKind.PEDESTRIAN,
    "STROLLER": AgentKind.PEDESTRIAN,
    "DOG": AgentKind.PEDESTRIAN,
    "BOLLARD": AgentKind.STATIC,
    "CONSTRUCTION_CONE": AgentKind.STATIC,
    "CONSTRUCTION_BARREL": AgentKind.STATIC,
    "SIGN": AgentKind.STATIC,
    "STOP_SIGN": AgentKind.STATIC,
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": AgentKind.STATIC,
    "TRAFFIC_LIGHT_TRAILER": AgentKind.STATIC,
}


def _pts(seq) -> np.ndarray:
    pts = np.array([[p["x"], p["y"]] for p in seq], np.float64).reshape(-1, 2)
    if not np.isfinite(pts).all() or np.abs(pts).max(initial=0.0) > limits.MAX_COORD_M:
        raise SceneError(f"a map point is non-finite or beyond {limits.MAX_COORD_M:g} m")
    return pts


def read_map(path: Path):
    """MapData from a log_map_archive JSON: lane centrelines (from the boundaries), their
    boundaries, crosswalks (from edge1 / edge2) and drivable-area rings as road edges."""
    _bounded(path)
    try:
        m = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise SceneError(f"{path}: unreadable map JSON ({e})") from None
    with reading(path, "Argoverse 2 map"):
        return _map(m, path)


def _bounded(path: Path) -> None:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise SceneError(f"{path}: cannot read ({e.strerror})") from None
    if size > limits.MAX_REAL_FILE_BYTES:
        raise SceneError(f"{path}: {size} bytes, more than the limit {limits.MAX_REAL_FILE_BYTES}")


def _map(m, path: Path):
    if not isinstance(m, dict):
        raise SceneError(f"{path}: the map is a JSON {type(m).__name__}, not an object")
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if not isinstance(m.get(key, {}), dict):
            raise SceneError(f"{path}: {key} is not a JSON object")
    polys, succ = [], []
    for lane in m.get("lane_segments", {}).values():
        lid = int(lane["id"])
        left, right = _pts(lane["left_lane_boundary"]), _pts(lane["right_lane_boundary"])
        polys.append((PolylineKind.LANE_CENTER, lid, centreline(left, right)))
        polys.append((PolylineKind.LANE_BOUNDARY, -1, left))
        polys.append((PolylineKind.LANE_BOUNDARY, -1, right))
        succ += [
            (lid, int(s)) for s in lane.get("successors", [])
        ]  # may name lanes not in the file
    for cw in m.get("pedestrian_crossings", {}).values():
        e1, e2 = _pts(cw["edge1"]), _pts(cw["edge2"])
        polys.append((PolylineKind.CROSSWALK, -1, np.concatenate([e1, e2[::-1], e1[:1]])))
    for area in m.get("drivable_areas", {}).values():
        ring = _pts(area["area_boundary"])  # the ring is open: close it
        polys.append((PolylineKind.ROAD_EDGE, -1, np.concatenate([ring, ring[:1]])))
    return build_map(polys, succ)


def load_forecasting(d: Path) -> Scene:
    import pyarrow.parquet as pq

    files = sorted(d.glob("scenario_*.parquet"))
    maps = sorted(d.glob("log_map_archive_*.json"))
    if not files:
        raise SceneError(f"{d}: no scenario_*.parquet (not an Argoverse 2 scenario directory)")
    _bounded(files[0])
    try:
        t = pq.read_table(files[0]).to_pydict()
    except Exception as e:  # pyarrow raises many types for a bad file
        raise SceneError(f"{files[0]}: unreadable parquet ({e})") from None
    with reading(files[0], "Argoverse 2 scenario"):
        return _forecasting(t, files[0], maps)


def _forecasting(t: dict, file: Path, maps: list[Path]) -> Scene:
    d = file.parent
    need = {
        "track_id",
        "object_type",
        "timestep",
        "position_x",
        "position_y",
        "heading",
        "velocity_x",
        "velocity_y",
    }
    if not need <= set(t):
        raise SceneError(f"{file}: missing columns {sorted(need - set(t))}")
    track = np.array(t["track_id"])
    step = np.array(t["timestep"], np.int64)
    xy = np.stack([t["position_x"], t["position_y"]], -1).astype(np.float64)
    vel = np.stack([t["velocity_x"], t["velocity_y"]], -1).astype(np.float64)
    yaw = np.array(t["heading"], np.float64)
    otype = np.array(t["object_type"])
    raws, sdv = [], None
    for tid in dict.fromkeys(track.tolist()):
        m = track == tid
        ty = str(otype[m][0])
        r = RawTrack(
            int(FORECASTING_KINDS.get(ty, AgentKind.UNKNOWN)),
            step[m] * 0.1,
            xy[m],
            yaw[m],
            FORECASTING_SIZES.get(ty, (1.0, 1.0)),
            vel[m],
        )
        if tid == "AV":
            sdv = r
        else:
            raws.append(r)
    if sdv is None:
        raise SceneError(f"{file}: no track 'AV'")
    grid = grid_over(sdv.t.min(), sdv.t.max())
    map_data = read_map(maps[0]) if maps else build_map([], [])
    return assemble(f"av2-{d.name}", "av2", sdv, raws, map_data, grid)


def _quat_yaw(qw, qx, qy, qz) -> np.ndarray:
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))


def load_sensor(d: Path) -> Scene:
    import pyarrow.feather as pf

    for name in ("annotations.feather", "city_SE3_egovehicle.feather"):
        _bounded(d / name)
    try:
        ann = pf.read_table(d / "annotations.feather").to_pydict()
        pose = pf.read_table(d / "city_SE3_egovehicle.feather").to_pydict()
    except Exception as e:
        raise SceneError(f"{d}: unreadable feather files ({e})") from None
    need_ann = {
        "timestamp_ns",
        "track_uuid",
        "category",
        "length_m",
        "width_m",
        "tx_m",
        "ty_m",
        "qw",
        "qx",
        "qy",
        "qz",
    }
    need_pose = {"timestamp_ns", "tx_m", "ty_m", "qw", "qx", "qy", "qz"}
    for name, table, need in (
        ("annotations.feather", ann, need_ann),
        ("city_SE3_egovehicle.feather", pose, need_pose),
    ):
        if not need <= set(table):
            raise SceneError(f"{d / name}: missing columns {sorted(need - set(table))}")
    with reading(d, "Argoverse 2 sensor log"):
        return _sensor(ann, pose, d)


def _sensor(ann: dict, pose: dict, d: Path) -> Scene:
    ts_pose = np.array(pose["timestamp_ns"], np.int64)
    index = {int(t): i for i, t in enumerate(ts_pose)}
    ts = np.array(ann["timestamp_ns"], np.int64)
    frames = np.unique(ts)
    missing = [int(t) for t in frames if int(t) not in index]
    if missing:
        raise SceneError(
            f"{d}: {len(missing)} annotation timestamps have no ego pose with the same timestamp"
        )
    pi = np.array([index[int(t)] for t in ts])
    e_yaw = _quat_yaw(*(np.array(pose[k], np.float64)[pi] for k in ("qw", "qx", "qy", "qz")))
    e_xy = np.stack([np.array(pose["tx_m"])[pi], np.array(pose["ty_m"])[pi]], -1)
    # boxes from the ego frame into the city frame
    lx, ly = np.array(ann["tx_m"], np.float64), np.array(ann["ty_m"], np.float64)
    c, s = np.cos(e_yaw), np.sin(e_yaw)
    xy = e_xy + np.stack([c * lx - s * ly, s * lx + c * ly], -1)
    yaw = wrap_angle(
        e_yaw + _quat_yaw(*(np.array(ann[k], np.float64) for k in ("qw", "qx", "qy", "qz")))
    )
    t0 = float(frames[0])
    t = (ts - t0) / 1e9
    uuid = np.array(ann["track_uuid"])
    cat = np.array(ann["category"])
    size = np.stack([ann["length_m"], ann["width_m"]], -1).astype(np.float64)
    raws = []
    for u in dict.fromkeys(uuid.tolist()):
        m = uuid == u
        if str(cat[m][0]) == "EGO_VEHICLE":  # the AV annotated by itself: it is the SDV
            continue
        raws.append(
            RawTrack(
                int(SENSOR_KINDS.get(str(cat[m][0]), AgentKind.UNKNOWN)),
                t[m],
                xy[m],
                yaw[m],
                tuple(np.median(size[m], 0)),
            )
        )
    # the ego at its own ~200 Hz poses over the annotated span
    tp = (ts_pose - t0) / 1e9
    keep = (tp >= -0.05) & (tp <= t.max() + 0.05)
    p_yaw = _quat_yaw(*(np.array(pose[k], np.float64)[keep] for k in ("qw", "qx", "qy", "qz")))
    p_xy = np.stack([np.array(pose["tx_m"])[keep], np.array(pose["ty_m"])[keep]], -1)
    sdv = RawTrack(int(AgentKind.VEHICLE), tp[keep], p_xy, p_yaw, (4.9, 2.0))
    grid = grid_over(max(0.0, tp[keep].min()), min(t.max(), tp[keep].max()))
    maps = sorted((d / "map").glob("log_map_archive_*.json")) if (d / "map").is_dir() else []
    map_data = read_map(maps[0]) if maps else build_map([], [])
    return assemble(f"av2-{d.name}", "av2", sdv, raws, map_data, grid)


def load(rest: str, uri: str) -> Scene:
    d = Path(rest)
    if not d.is_dir():
        raise SceneError(f"{uri}: not a directory")
    if (d / "annotations.feather").exists():
        return load_sensor(d)
    return load_forecasting(d)
