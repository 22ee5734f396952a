"""Argoverse 2: a motion-forecasting scenario directory (parquet + log_map_archive JSON) or a
sensor log directory (annotations.feather in the ego frame, city_SE3_egovehicle.feather
poses matched by exact timestamp, quaternions w first, and map/log_map_archive_*.json).

Motion-forecasting tracks carry no sizes: `FORECASTING_SIZES` gives documented defaults
per object type (length, width in metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core import limits
from core.errors import SceneError
from core.fileio import read_input, read_input_json
from core.geometry import arc_length, wrap_angle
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
    m = read_input_json(path, limits.MAX_REAL_FILE_BYTES, "an Argoverse 2 map JSON", SceneError)
    with reading(path, "Argoverse 2 map"):
        return _map(m, path)


def _table(path: Path, kind: str) -> dict:
    """A parquet or feather file as {column: list}, read by the one way to open a user's
    file; what it decodes to is bounded before it is decoded (rows and uncompressed bytes,
    from the file's own metadata), so a small compressed file cannot expand without end."""
    import pyarrow as pa

    data = read_input(path, limits.MAX_REAL_FILE_BYTES, f"a {kind} file", SceneError)
    try:
        if kind == "parquet":
            import pyarrow.parquet as pq

            f = pq.ParquetFile(pa.BufferReader(data))
            md = f.metadata
            rows = md.num_rows
            size = sum(md.row_group(i).total_byte_size for i in range(md.num_row_groups))
            _decoded(path, rows, size)
            t = f.read()
        else:
            rows, size = feather_extent(data)
            _decoded(path, rows, size)
            import pyarrow.feather as pf

            t = pf.read_table(pa.BufferReader(data))
    except SceneError:
        raise
    except Exception as e:  # pyarrow raises many types for a bad file
        raise SceneError(f"{path}: unreadable {kind} ({' '.join(str(e).split())[:200]})") from None
    return t.to_pydict()


def feather_extent(data: bytes) -> tuple[int, int]:
    """(rows, bytes once decoded) of a feather (Arrow IPC file) from its messages' metadata,
    without decompressing anything: each record batch's length and, for each of its
    buffers, the uncompressed length a compressed buffer starts with (Arrow's format)."""
    import struct

    import pyarrow as pa
    import pyarrow.ipc as ipc

    if data[:6] != b"ARROW1":
        raise ValueError("not an Arrow IPC file (feather v2)")
    u16 = lambda b, o: struct.unpack_from("<H", b, o)[0]  # noqa: E731
    u32 = lambda b, o: struct.unpack_from("<I", b, o)[0]  # noqa: E731
    i64 = lambda b, o: struct.unpack_from("<q", b, o)[0]  # noqa: E731

    def field(b, t, i):  # the position of field i of the flatbuffer table at t, or None
        vt = t - struct.unpack_from("<i", b, t)[0]
        return (
            t + u16(b, vt + 4 + 2 * i)
            if 4 + 2 * i < u16(b, vt) and u16(b, vt + 4 + 2 * i)
            else None
        )

    def table(b, pos):
        return pos + u32(b, pos)

    rows = size = 0
    reader = ipc.MessageReader.open_stream(pa.BufferReader(data[8:]))
    while True:
        try:
            m = reader.read_next_message()
        except StopIteration:
            break
        if m.type not in ("record batch", "dictionary"):
            continue
        b, body = m.metadata.to_pybytes(), m.body
        msg = u32(b, 0)
        rb = table(b, field(b, msg, 2))
        if m.type == "dictionary":
            rb = table(b, field(b, rb, 1))
        else:
            at = field(b, rb, 0)
            rows += i64(b, at) if at is not None else 0
        at = field(b, rb, 2)
        compressed = field(b, rb, 3) is not None
        if at is None:
            continue
        v = table(b, at)
        for k in range(u32(b, v)):
            off, length = i64(b, v + 4 + 16 * k), i64(b, v + 12 + 16 * k)
            if length <= 0:
                continue
            if compressed:
                raw = struct.unpack_from("<q", body.slice(off, 8).to_pybytes())[0]
                size += length - 8 if raw < 0 else raw
            else:
                size += length
    return rows, size


def _decoded(path: Path, rows: int, size: int) -> None:
    if rows > limits.MAX_REAL_ROWS or size > limits.MAX_REAL_DECODED_BYTES:
        raise SceneError(
            f"{path}: {rows} rows, {size} bytes decoded, beyond the limits of "
            f"{limits.MAX_REAL_ROWS} rows and {limits.MAX_REAL_DECODED_BYTES} bytes"
        )


def _map(m, path: Path):
    if not isinstance(m, dict):
        raise SceneError(f"{path}: the map is a JSON {type(m).__name__}, not an object")
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if not isinstance(m.get(key, {}), dict):
            raise SceneError(f"{path}: {key} is not a JSON object")
    polys, succ = [], []
    points = 0  # what the map will hold, counted before each lane is resampled
    for lane in m.get("lane_segments", {}).values():
        lid = int(lane["id"])
        left, right = _pts(lane["left_lane_boundary"]), _pts(lane["right_lane_boundary"])
        length = max(arc_length(left)[-1], arc_length(right)[-1]) if len(left) and len(right) else 0
        num = max(2, min(limits.MAX_LANE_POINTS, int(np.ceil(length / 1.0)) + 1))
        points += num + len(left) + len(right)
        if points > limits.MAX_MAP_POINTS:
            raise SceneError(
                f"{path}: the lanes resample to more than {limits.MAX_MAP_POINTS} map points"
            )
        polys.append((PolylineKind.LANE_CENTER, lid, centreline(left, right, num)))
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

    files = sorted(d.glob("scenario_*.parquet"))
    maps = sorted(d.glob("log_map_archive_*.json"))
    if not files:
        raise SceneError(f"{d}: no scenario_*.parquet (not an Argoverse 2 scenario directory)")
    t = _table(files[0], "parquet")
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

    ann = _table(d / "annotations.feather", "feather")
    pose = _table(d / "city_SE3_egovehicle.feather", "feather")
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
