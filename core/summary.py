"""A plain summary of a scene, as `spn-viz scenes inspect` prints it."""

from __future__ import annotations

import numpy as np

from core.scene import AgentKind, PolylineKind, Scene


def summarize(scene: Scene) -> dict:
    """Counts and figures of a scene: JSON-ready (str keys, Python numbers)."""
    kinds = {k.name.lower(): int((scene.agents.kind == k).sum()) for k in AgentKind}
    polys = {k.name.lower(): int((scene.map.kind == k).sum()) for k in PolylineKind}
    xy = scene.sdv.xy[0]
    return {
        "id": scene.id,
        "source": scene.source,
        "num_frames": scene.num_frames,
        "dt": scene.dt,
        "duration_s": round(scene.duration_s, 6),
        "num_agents": scene.agents.num_objects,
        "agent_kinds": kinds,
        "sdv_path_length_m": round(float(np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum()), 3),
        "sdv_max_speed_mps": round(float(scene.sdv.speed[0].max()), 3),
        "map_polylines": polys,
        "static_obstacles": int(scene.map.obstacles.shape[0]),
        "traffic_lights": int(scene.lights.lane_ids.shape[0]),
    }
