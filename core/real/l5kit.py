"""L5Kit's zarr v2 layout (Lyft Level 5 / Woven Planet): scenes, frames, agents and
traffic_light_faces arrays with structured dtypes, blosc-compressed chunks decoded with
numcodecs (zarr 3 cannot open these structured arrays). Index intervals are half-open.

The ego comes from the frames (its yaw from the rotation matrix). Agents are kept as l5kit
does: when their label probabilities for classes 3..15 sum above 0.5; their kind is the
most probable label (3 car, 12 cyclist, 14 pedestrian). Velocities in these files are often
zero, so speeds come from positions. The sample ships no map: the scene's map is empty.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core import limits
from core.errors import SceneError
from core.real.common import RawTrack, assemble, build_map, grid_over, reading
from core.scene import AgentKind, Scene

LABEL_KIND = {3: AgentKind.VEHICLE, 12: AgentKind.CYCLIST, 14: AgentKind.PEDESTRIAN}


def _dtype(spec) -> np.dtype:
    if isinstance(spec, str):
        return np.dtype(spec)
    return np.dtype([(f[0], f[1], tuple(f[2])) if len(f) > 2 else (f[0], f[1]) for f in spec])


MAX_CHUNK_BYTES = limits.MAX_REAL_FILE_BYTES // 4
MAX_ZARRAY_BYTES = 2**20
"""Size of a zarr array's .zarray header (a few hundred bytes in L5Kit)."""


def read_array(path: Path) -> np.ndarray:
    """A whole zarr v2 array (structured dtypes included) from its chunk files.

    Only blosc (or no) compression; every chunk must decode to exactly its header's size
    (zarr stores the last chunk padded to full size), so a header that claims more rows
    than the chunks hold is refused, not read short."""
    import numcodecs

    from core.fileio import read_input, read_input_json

    meta = read_input_json(path / ".zarray", MAX_ZARRAY_BYTES, "a zarr v2 header", SceneError)
    try:
        if meta.get("zarr_format") != 2:
            raise SceneError(f"{path}: expected a zarr v2 array")
        shape, chunks = meta["shape"], meta["chunks"]
        dtype = _dtype(meta["dtype"])
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise SceneError(f"{path}/.zarray: malformed ({type(e).__name__}: {e})") from None
    if not (
        isinstance(shape, list) and isinstance(chunks, list) and len(shape) == len(chunks) == 1
    ):
        raise SceneError(f"{path}: expected a 1-D zarr v2 array")
    n, chunk = shape[0], chunks[0]
    if type(n) is not int or type(chunk) is not int or n < 0 or chunk < 1:
        raise SceneError(
            f"{path}/.zarray: shape {shape} and chunks {chunks} must be counts >= 0 / >= 1"
        )
    if dtype.itemsize == 0 or n * dtype.itemsize > limits.MAX_REAL_FILE_BYTES:
        raise SceneError(f"{path}: {n} rows of {dtype.itemsize} bytes, beyond the limit")
    if chunk * dtype.itemsize > MAX_CHUNK_BYTES:
        raise SceneError(f"{path}: chunks of {chunk} rows are beyond the limit")
    comp = meta.get("compressor")
    if comp is not None and not (isinstance(comp, dict) and comp.get("id") == "blosc"):
        raise SceneError(f"{path}: compressor {comp!r} (this reader: blosc or none)")
    try:
        codec = numcodecs.get_codec(comp) if comp else None
    except (ValueError, TypeError, KeyError) as e:
        raise SceneError(f"{path}: bad compressor {comp!r} ({e})") from None
    if meta.get("filters"):
        raise SceneError(f"{path}: filters {meta['filters']!r} are not supported")
    want = chunk * dtype.itemsize
    parts = []
    for k in range(-(-n // chunk)):
        f = path / str(k)
        if not (f.exists() or f.is_symlink()) or f.is_dir():
            raise SceneError(f"{f}: missing chunk" + (" (a directory)" if f.is_dir() else ""))
        raw = read_input(f, MAX_CHUNK_BYTES + 64, "a zarr chunk", SceneError)
        if codec is not None:
            if len(raw) < 16 or int.from_bytes(raw[4:8], "little") != want:
                raise SceneError(f"{f}: corrupt chunk (its header does not say {want} bytes)")
            try:
                buf = codec.decode(raw)
            except Exception as e:  # numcodecs raises RuntimeError, ValueError, ...
                raise SceneError(f"{f}: corrupt chunk ({e})") from None
        else:
            buf = raw
        if len(buf) != want:
            raise SceneError(f"{f}: holds {len(buf)} bytes, a chunk of {chunk} rows is {want}")
        parts.append(np.frombuffer(buf, dtype=dtype)[: min(chunk, n - k * chunk)])
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


FIELDS = {
    "scenes": ("frame_index_interval",),
    "frames": ("timestamp", "agent_index_interval", "ego_translation", "ego_rotation"),
    "agents": ("centroid", "extent", "yaw", "track_id", "label_probabilities"),
}


def _table(root: Path, name: str) -> np.ndarray:
    arr = read_array(root / name)
    missing = [f for f in FIELDS[name] if f not in (arr.dtype.names or ())]
    if missing:
        raise SceneError(f"{root / name}: missing fields {missing}")
    return arr


def load(rest: str, uri: str) -> Scene:
    path_s, _, scene_s = rest.partition("#")
    root = Path(path_s)
    if not root.is_dir():
        raise SceneError(f"{uri}: no such zarr directory")
    with reading(root, "L5Kit zarr"):
        return _load(root, scene_s, uri)


def _load(root: Path, scene_s: str, uri: str) -> Scene:
    scenes = _table(root, "scenes")
    if scene_s and not (scene_s.isascii() and scene_s.isdigit()):
        raise SceneError(f"{uri}: the scene index must be ASCII digits, got {scene_s!r}")
    si = int(scene_s) if scene_s else 0
    if not 0 <= si < len(scenes):
        raise SceneError(f"{uri}: scene {si} outside 0..{len(scenes) - 1}")
    frames = _table(root, "frames")
    agents = _table(root, "agents")
    f0, f1 = (int(v) for v in scenes["frame_index_interval"][si])
    if not 0 <= f0 < f1 <= len(frames):
        raise SceneError(f"{uri}: scene {si} frames {f0}..{f1} outside the {len(frames)} frames")
    fr = frames[f0:f1]
    ai = fr["agent_index_interval"]
    if (ai < 0).any() or (ai > len(agents)).any() or (ai[:, 0] > ai[:, 1]).any():
        raise SceneError(f"{uri}: agent index intervals outside the {len(agents)} agents")
    t = (fr["timestamp"] - fr["timestamp"][0]) / 1e9
    rot = fr["ego_rotation"]
    sdv = RawTrack(
        int(AgentKind.VEHICLE),
        t,
        fr["ego_translation"][:, :2].astype(np.float64),
        np.arctan2(rot[:, 1, 0], rot[:, 0, 0]),
        (4.87, 1.85),
    )
    tracks: dict[int, list] = {}
    for k in range(len(fr)):
        a0, a1 = fr["agent_index_interval"][k]
        ag = agents[a0:a1]
        probs = ag["label_probabilities"]
        keep = probs[:, 3:16].sum(1) > 0.5
        for row in ag[keep]:
            tracks.setdefault(int(row["track_id"]), []).append((t[k], row))
    raws = []
    for rows in tracks.values():
        ts = np.array([r[0] for r in rows])
        arr = np.array([r[1] for r in rows], dtype=agents.dtype)
        label = int(np.argmax(arr["label_probabilities"].mean(0)))
        raws.append(
            RawTrack(
                int(LABEL_KIND.get(label, AgentKind.UNKNOWN)),
                ts,
                arr["centroid"].astype(np.float64),
                arr["yaw"].astype(np.float64),
                tuple(np.median(arr["extent"][:, :2], 0).astype(float)),
            )
        )
    grid = grid_over(0.0, float(t[-1]))
    return assemble(f"l5kit-{root.stem}-{si}", "l5kit", sdv, raws, build_map([], []), grid)
