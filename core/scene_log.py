"""MCAP scene logs: one file per scene, readable by any MCAP reader (Foxglove included).

Layout: JSON messages with embedded JSON Schemas, zstd chunks.
- `/scene` (schema `spn_viz.SceneInfo`), once: id, dt, source, the static parts of the
  tracks (ids, kinds, sizes), the route, the controlled lanes and the dtypes.
- `/map` (schema `spn_viz.Map`), once: the flat map arrays.
- `/frame` (schema `spn_viz.Frame`), per frame, log time = frame * dt: the SDV's and the
  agents' poses, velocities and validity, and the light states.
Floats are written with Python's shortest round-trip repr, so reading back gives every
array bit for bit, in its original dtype.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from core.errors import SceneError
from core.fileio import atomic_path
from core.scene import MapData, Scene, Tracks, TrafficLights

FORMAT = "spn-viz-scene"
VERSION = 1

_ARRAY = {"type": "array"}
SCHEMAS = {
    "spn_viz.SceneInfo": {
        "type": "object",
        "title": "spn_viz.SceneInfo",
        "description": "Static part of an spn-viz scene: ids, kinds and sizes of the tracks, route.",
        "properties": {
            "format": {"type": "string"},
            "version": {"type": "integer"},
            "id": {"type": "string"},
            "dt": {"type": "number"},
            "source": {"type": "string"},
            "num_frames": {"type": "integer"},
            "sdv": {"type": "object"},
            "agents": {"type": "object"},
            "route": _ARRAY,
            "light_lane_ids": _ARRAY,
            "dtypes": {"type": "object"},
        },
        "required": ["format", "version", "id", "dt", "num_frames", "sdv", "agents"],
    },
    "spn_viz.Map": {
        "type": "object",
        "title": "spn_viz.Map",
        "description": "Map polylines stored flat (points, starts), kinds, lane ids, successors, obstacles.",
        "properties": {
            k: _ARRAY for k in ("points", "starts", "kind", "lane_id", "successors", "obstacles")
        },
    },
    "spn_viz.Frame": {
        "type": "object",
        "title": "spn_viz.Frame",
        "description": "One frame: SDV and agent xy, yaw, velocity, valid; light states per lane.",
        "properties": {
            "frame": {"type": "integer"},
            "sdv": {"type": "object"},
            "agents": {"type": "object"},
            "lights": _ARRAY,
        },
    },
}
TOPICS = {"/scene": "spn_viz.SceneInfo", "/map": "spn_viz.Map", "/frame": "spn_viz.Frame"}
_DYNAMIC = ("xy", "yaw", "velocity", "valid")


def _dtypes(scene: Scene) -> dict[str, str]:
    out = {}
    for name, tr in (("sdv", scene.sdv), ("agents", scene.agents)):
        for f in ("ids", "kind", "xy", "yaw", "velocity", "size", "valid"):
            out[f"{name}.{f}"] = getattr(tr, f).dtype.str
    for f in ("points", "starts", "kind", "lane_id", "successors", "obstacles"):
        out[f"map.{f}"] = getattr(scene.map, f).dtype.str
    out["lights.lane_ids"] = scene.lights.lane_ids.dtype.str
    out["lights.state"] = scene.lights.state.dtype.str
    out["route"] = scene.route.dtype.str
    return out


def write_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write `scene` to an MCAP file at `path` (via a temporary file renamed into place)."""
    scene.validate()
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="", library="spn-viz")
            ch = {}
            for topic, schema in TOPICS.items():
                sid = w.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
                ch[topic] = w.register_channel(topic, "json", sid)
            info = {
                "format": FORMAT,
                "version": VERSION,
                "id": scene.id,
                "dt": scene.dt,
                "source": scene.source,
                "num_frames": scene.num_frames,
                "sdv": {k: getattr(scene.sdv, k).tolist() for k in ("ids", "kind", "size")},
                "agents": {k: getattr(scene.agents, k).tolist() for k in ("ids", "kind", "size")},
                "route": scene.route.tolist(),
                "light_lane_ids": scene.lights.lane_ids.tolist(),
                "dtypes": _dtypes(scene),
            }
            m = scene.map
            map_msg = {
                k: getattr(m, k).tolist()
                for k in ("points", "starts", "kind", "lane_id", "successors", "obstacles")
            }
            w.add_message(ch["/scene"], 0, json.dumps(info).encode(), 0)
            w.add_message(ch["/map"], 0, json.dumps(map_msg).encode(), 0)
            sdv = {k: getattr(scene.sdv, k).swapaxes(0, 1).tolist() for k in _DYNAMIC}
            ags = {k: getattr(scene.agents, k).swapaxes(0, 1).tolist() for k in _DYNAMIC}
            lights = scene.lights.state.T.tolist()
            for t in range(scene.num_frames):
                msg = {
                    "frame": t,
                    "sdv": {k: sdv[k][t] for k in _DYNAMIC},
                    "agents": {k: ags[k][t] for k in _DYNAMIC},
                    "lights": lights[t],
                }
                stamp = int(round(t * scene.dt * 1e9))
                w.add_message(ch["/frame"], stamp, json.dumps(msg).encode(), stamp)
            w.finish()
            f.flush()
            os.fsync(f.fileno())
    return path


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene written by `write_scene`; raises `SceneError` naming the file."""
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise SceneError(f"{name}: no such file")
    if path.is_dir():
        raise SceneError(f"{name}: is a directory, not an MCAP scene log")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise SceneError(f"{name}: not an MCAP file (bad magic bytes)")
        f.seek(0)
        info = map_msg = None
        frames: list[dict] = []
        try:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                if (
                    channel.topic not in TOPICS
                    or schema is None
                    or schema.name != TOPICS[channel.topic]
                ):
                    raise SceneError(
                        f"{name}: topic {channel.topic!r} with schema "
                        f"{getattr(schema, 'name', None)!r} is not an spn-viz scene log"
                    )
                data = json.loads(message.data)
                if channel.topic == "/scene":
                    info = data
                elif channel.topic == "/map":
                    map_msg = data
                else:
                    frames.append(data)
        except SceneError:
            raise
        except (McapError, EOFError, ValueError, KeyError, OSError) as e:
            raise SceneError(f"{name}: truncated or corrupt MCAP ({type(e).__name__}: {e})") from e
    if info is None or info.get("format") != FORMAT:
        raise SceneError(
            f"{name}: no /scene message of format {FORMAT!r}; not an spn-viz scene log"
        )
    if info.get("version") != VERSION:
        raise SceneError(
            f"{name}: scene log version {info.get('version')} (this reader: {VERSION})"
        )
    if map_msg is None:
        raise SceneError(f"{name}: the /map message is missing")
    if len(frames) != info["num_frames"]:
        raise SceneError(
            f"{name}: {len(frames)} frames, the header says {info['num_frames']} (truncated?)"
        )
    frames.sort(key=lambda m: m["frame"])
    dt = info["dtypes"]
    try:

        def arr(key, value, shape=None):
            a = np.array(value, dtype=np.dtype(dt[key]))
            return a.reshape(shape) if shape is not None else a

        def tracks(name_):
            st = info[name_]
            n = len(st["ids"])
            t = len(frames)
            dyn = {k: [fr[name_][k] for fr in frames] for k in _DYNAMIC}
            return Tracks(
                ids=arr(f"{name_}.ids", st["ids"], (n,)),
                kind=arr(f"{name_}.kind", st["kind"], (n,)),
                size=arr(f"{name_}.size", st["size"], (n, 2)),
                xy=arr(f"{name_}.xy", dyn["xy"], (t, n, 2)).swapaxes(0, 1).copy(),
                yaw=arr(f"{name_}.yaw", dyn["yaw"], (t, n)).T.copy(),
                velocity=arr(f"{name_}.velocity", dyn["velocity"], (t, n, 2)).swapaxes(0, 1).copy(),
                valid=arr(f"{name_}.valid", dyn["valid"], (t, n)).T.copy(),
            )

        ll = info["light_lane_ids"]
        scene = Scene(
            id=info["id"],
            dt=float(info["dt"]),
            sdv=tracks("sdv"),
            agents=tracks("agents"),
            map=MapData(
                points=arr("map.points", map_msg["points"], (-1, 2)),
                starts=arr("map.starts", map_msg["starts"]),
                kind=arr("map.kind", map_msg["kind"]),
                lane_id=arr("map.lane_id", map_msg["lane_id"]),
                successors=arr("map.successors", map_msg["successors"], (-1, 2)),
                obstacles=arr("map.obstacles", map_msg["obstacles"], (-1, 5)),
            ),
            lights=TrafficLights(
                lane_ids=arr("lights.lane_ids", ll, (len(ll),)),
                state=arr(
                    "lights.state", [fr["lights"] for fr in frames], (len(frames), len(ll))
                ).T.copy(),
            ),
            route=arr("route", info["route"], (-1, 2)),
            source=info.get("source", "mcap"),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise SceneError(f"{name}: malformed scene log ({type(e).__name__}: {e})") from e
    try:
        return scene.validate()
    except SceneError as e:
        raise SceneError(f"{name}: {e}") from e
