"""L5Kit's zarr v2 layout (Lyft Level 5 / Woven Planet): scenes, frames, agents and
traffic_light_faces arrays with structured dtypes, blosc-compressed chunks decoded with
numcodecs (zarr 3 cannot open these structured arrays). Index intervals are half-open.

The ego comes from the frames (its yaw from the rotation matrix). Agents are kept as l5kit
does: when their label probabilities for classes 3..15 sum above 0.5; their kind is the
most probable label (3 car, 12 cyclist, 14 pedestrian). Velocities in these files are often
zero, so speeds come from positions. The sample ships no map: the scene's map is empty.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.errors import SceneError
from core.real.common import RawTrack, assemble, build_map, grid_over
from core.scene import AgentKind, Scene

LABEL_KIND = {3: AgentKind.VEHICLE, 12: AgentKind.CYCLIST, 14: AgentKind.PEDESTRIAN}


def _dtype(spec) -> np.dtype:
    if isinstance(spec, str):
        return np.dtype(spec)
    return np.dtype([(f[0], f[1], tuple(f[2])) if len(f) > 2 else (f[0], f[1]) for f in spec])


def read_array(path: Path) -> np.ndarray:
    """A whole zarr v2 array (structured dtypes included) from its chunk files."""
    import numcodecs

    try:
        meta = json.loads((path / ".zarray").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SceneError(f"{path}: not a zarr v2 array ({e})") from None
    if meta.get("zarr_format") != 2 or len(meta["shape"]) != 1:
        raise SceneError(f"{path}: expected a 1-D zarr v2 array")
    dtype = _dtype(meta["dtype"])
    n, chunk = meta["shape"][0], meta["chunks"][0]
    codec = numcodecs.get_codec(meta["compressor"]) if meta.get("compressor") else None
    parts = []
    for k in range(-(-n // chunk)):
        f = path / str(k)
        if not f.exists():
            raise SceneError(f"{f}: missing chunk")
        raw = f.read_bytes()
        try:
            buf = codec.decode(raw) if codec else raw
        except Exception as e:
            raise SceneError(f"{f}: corrupt chunk ({e})") from None
        arr = np.frombuffer(buf, dtype=dtype)
        parts.append(arr[: min(chunk, n - k * chunk)])
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


def load(rest: str, uri: str) -> Scene:
    path_s, _, scene_s = rest.partition("#")
    root = Path(path_s)
    if not root.is_dir():
        raise SceneError(f"{uri}: no such zarr directory")
    scenes = read_array(root / "scenes")
    try:
        si = int(scene_s) if scene_s else 0
    except ValueError:
        raise SceneError(f"{uri}: the scene index must be an integer") from None
    if not 0 <= si < len(scenes):
        raise SceneError(f"{uri}: scene {si} outside 0..{len(scenes) - 1}")
    frames = read_array(root / "frames")
    agents = read_array(root / "agents")
    f0, f1 = scenes["frame_index_interval"][si]
    fr = frames[f0:f1]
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
