"""MCAP scene logs: one file per scene, readable by any MCAP reader (Foxglove included).

Layout: JSON messages with embedded JSON Schemas, zstd chunks.
- `/scene` (schema `spn_viz.SceneInfo`), once: id, dt, source, the static parts of the
  tracks (ids, kinds, sizes), the route, the controlled lanes and the dtypes.
- `/map` (schema `spn_viz.Map`), once: the flat map arrays.
- `/frame` (schema `spn_viz.Frame`), per frame, log time = frame * dt: the SDV's and the
  agents' poses, velocities and validity, and the light states.
Floats are written with Python's shortest round-trip repr, so reading back gives every
array bit for bit, in its original dtype. Chunk and data-section CRCs are written and, on
reading, checked; a file that fails them is refused, not loaded.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from core import limits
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
            w = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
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


class _Corrupt(Exception):
    """A structural problem found while reading; becomes a SceneError naming the file."""


def _decompress(chunk: Chunk, budget: int) -> bytes:
    """The chunk's records as bytes: at most `budget` of them, never more than its header
    says, and matching its CRC."""
    want = chunk.uncompressed_size
    if want > budget:
        raise _Corrupt(
            f"decompresses to more than the limit of {limits.MAX_SCENE_LOG_DECOMPRESSED} bytes"
        )
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        out = bytearray()
        reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data))
        while len(out) <= want:
            piece = reader.read(min(1 << 20, want + 1 - len(out)))
            if not piece:
                break
            out += piece
        data = bytes(out)
    else:
        raise _Corrupt(f"chunk compression {chunk.compression!r} (this reader: zstd or none)")
    if len(data) != want:
        raise _Corrupt(f"a chunk holds {len(data)} bytes, its header says {want}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Corrupt("a chunk fails its CRC check (the file is corrupt)")
    return data


def _chunk_records(data: bytes):
    stream = ReadDataStream(io.BytesIO(data))
    while stream.count < len(data):
        opcode, length = stream.read1(), stream.read8()
        if opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        elif opcode == Opcode.MESSAGE:
            yield Message.read(stream, length)
        elif opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        else:
            stream.read(length)


def _messages(f, size: int):
    """(topic, schema name, message bytes) of the data section, every CRC checked."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    budget = limits.MAX_SCENE_LOG_DECOMPRESSED
    reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size)

    def records():
        nonlocal budget
        for rec in reader.records:
            if isinstance(rec, DataEnd):
                return  # the summary after it repeats what the data section said
            if isinstance(rec, Chunk):
                data = _decompress(rec, budget)
                budget -= len(data)
                yield from _chunk_records(data)
            else:
                yield rec
        raise _Corrupt("no data-end record (truncated?)")

    for rec in records():
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, rec.schema_id)
        elif isinstance(rec, Message):
            if rec.channel_id not in channels:
                raise _Corrupt(f"a message on unknown channel {rec.channel_id}")
            topic, sid = channels[rec.channel_id]
            yield topic, schemas.get(sid), rec.data


def _expect(cond: bool, what: str) -> None:
    if not cond:
        raise _Corrupt(what)


def read_scene(path: str | os.PathLike) -> Scene:
    """Read a scene written by `write_scene`; raises `SceneError` naming the file.

    Every chunk and the data section are CRC-checked, decompression is bounded by
    `limits.MAX_SCENE_LOG_DECOMPRESSED`, and the messages must describe each frame once."""
    from core.fileio import open_input

    path = Path(path)
    name = str(path)
    with open_input(path, limits.MAX_SCENE_LOG_BYTES, "an MCAP scene log", SceneError) as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise SceneError(f"{name}: not an MCAP file (bad magic bytes)")
        f.seek(0)
        size = os.fstat(f.fileno()).st_size
        info = map_msg = None
        frames: list[dict] = []
        try:
            for topic, schema, data in _messages(f, size):
                if topic not in TOPICS or schema != TOPICS[topic]:
                    raise SceneError(
                        f"{name}: topic {topic!r} with schema {schema!r} is not an spn-viz "
                        "scene log"
                    )
                msg = json.loads(data)
                _expect(isinstance(msg, dict), f"a {topic} message is not a JSON object")
                if topic == "/scene":
                    _expect(info is None, "two /scene messages")
                    info = msg
                elif topic == "/map":
                    _expect(map_msg is None, "two /map messages")
                    map_msg = msg
                else:
                    frames.append(msg)
        except SceneError:
            raise
        except _Corrupt as e:
            raise SceneError(f"{name}: corrupt MCAP scene log: {e}") from None
        except (
            McapError,
            zstandard.ZstdError,
            struct.error,
            EOFError,
            ValueError,
            OSError,
            RecursionError,
            MemoryError,
        ) as e:
            raise SceneError(
                f"{name}: truncated or corrupt MCAP ({type(e).__name__}: {e})"
            ) from None
    if info is None or info.get("format") != FORMAT:
        raise SceneError(
            f"{name}: no /scene message of format {FORMAT!r}; not an spn-viz scene log"
        )
    if info.get("version") != VERSION:
        raise SceneError(
            f"{name}: scene log version {info.get('version')!r} (this reader: {VERSION})"
        )
    if map_msg is None:
        raise SceneError(f"{name}: the /map message is missing")
    try:
        return _assemble(info, map_msg, frames).validate()
    except _Corrupt as e:
        raise SceneError(f"{name}: malformed scene log: {e}") from None
    except SceneError as e:
        raise SceneError(f"{name}: {e}") from None
    except (KeyError, TypeError, ValueError, IndexError, OverflowError, MemoryError) as e:
        raise SceneError(f"{name}: malformed scene log ({type(e).__name__}: {e})") from None


def _assemble(info: dict, map_msg: dict, frames: list[dict]) -> Scene:
    n_frames = info["num_frames"]
    _expect(
        isinstance(n_frames, int) and 0 < n_frames <= limits.MAX_FRAMES,
        f"num_frames {n_frames!r} is not in 1..{limits.MAX_FRAMES}",
    )
    _expect(
        len(frames) == n_frames, f"{len(frames)} frames, the header says {n_frames} (truncated?)"
    )
    index = [fr.get("frame") for fr in frames]
    _expect(all(type(k) is int for k in index), "a /frame message without an integer frame")
    order = sorted(range(len(frames)), key=index.__getitem__)
    got = [index[k] for k in order]
    if got != list(range(n_frames)):
        dup = sorted({k for k in got if got.count(k) > 1})[:3]
        raise _Corrupt(
            f"frames must be 0..{n_frames - 1} once each"
            + (f" (frame {dup} repeated)" if dup else "")
        )
    frames = [frames[k] for k in order]
    dt = info["dtypes"]
    _expect(isinstance(dt, dict), "dtypes is not an object")

    def arr(key, value, shape=None):
        dtype = np.dtype(dt[key])
        _expect(dtype.kind in "fiub" and dtype.itemsize <= 8, f"{key}: dtype {dtype} not allowed")
        a = np.array(value, dtype=dtype)
        return a.reshape(shape) if shape is not None else a

    def tracks(name_):
        st = info[name_]
        n = len(st["ids"])
        _expect(n <= limits.MAX_AGENTS + 1, f"{name_}: {n} tracks, more than {limits.MAX_AGENTS}")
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
    dt_s = info["dt"]
    _expect(type(dt_s) in (int, float), f"dt {dt_s!r} is not a number")
    source = info.get("source", "mcap")
    _expect(isinstance(source, str), "source is not a string")
    return Scene(
        id=info["id"],
        dt=float(dt_s),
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
        source=source,
    )
