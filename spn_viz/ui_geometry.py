"""Pure array builders for the viser scene: boxes, segments, colours. No viser in here."""

from __future__ import annotations

import numpy as np

from core.scene import AgentKind, PolylineKind

KIND_RGB = {
    AgentKind.UNKNOWN: (160, 160, 160),
    AgentKind.VEHICLE: (66, 135, 245),
    AgentKind.PEDESTRIAN: (245, 170, 66),
    AgentKind.CYCLIST: (80, 200, 120),
    AgentKind.STATIC: (120, 100, 90),
}
MAP_RGB = {
    PolylineKind.LANE_CENTER: (70, 70, 90),
    PolylineKind.LANE_BOUNDARY: (130, 130, 130),
    PolylineKind.ROAD_EDGE: (210, 210, 210),
    PolylineKind.CROSSWALK: (235, 235, 120),
    PolylineKind.STOP_LINE: (230, 60, 60),
    PolylineKind.INTERSECTION: (110, 80, 140),
}
HEIGHT = {
    AgentKind.VEHICLE: 1.6,
    AgentKind.PEDESTRIAN: 1.75,
    AgentKind.CYCLIST: 1.7,
    AgentKind.STATIC: 1.0,
    AgentKind.UNKNOWN: 1.5,
}


def unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) faces of a unit cube centred at the origin."""
    v = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float32
    )
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        np.uint32,
    )
    return v, f


def wxyz_from_yaw(yaw: np.ndarray) -> np.ndarray:
    h = np.asarray(yaw, np.float64) / 2
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], -1).astype(np.float32)


def polyline_segments(lines: list[np.ndarray], z: float) -> np.ndarray:
    """(S, 2, 3) segments joining consecutive points of each (K, 2) polyline."""
    segs = [np.stack([p[:-1], p[1:]], 1) for p in lines if len(p) >= 2]
    if not segs:
        return np.zeros((0, 2, 3), np.float32)
    s = np.concatenate(segs)
    return np.concatenate([s, np.full((*s.shape[:2], 1), z)], -1).astype(np.float32)


def trajectories_segments(xy: np.ndarray, z: float, start: np.ndarray | None = None) -> np.ndarray:
    """(K, T, 2) trajectories -> (K * (T - 1) [+ K], 2, 3) segments, optionally from `start` (K, 2)."""
    if start is not None:
        xy = np.concatenate([start[:, None], xy], 1)
    k, t = xy.shape[:2]
    if k == 0 or t < 2:
        return np.zeros((0, 2, 3), np.float32)
    seg = np.stack([xy[:, :-1], xy[:, 1:]], 2).reshape(-1, 2, 2)
    return np.concatenate([seg, np.full((len(seg), 2, 1), z)], -1).astype(np.float32)


def expert_rgb(n: int) -> np.ndarray:
    import colorsys

    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb(i / n, 0.75, 1.0)] for i in range(n)], np.uint8
    )


def shade(rgb: np.ndarray, weight: np.ndarray, background: float = 25.0) -> np.ndarray:
    """Blend colours (K, 3) towards a dark background by weight (K,) in [0, 1]."""
    w = np.clip(np.asarray(weight, np.float64), 0, 1)[:, None]
    return (background + (rgb.astype(np.float64) - background) * (0.25 + 0.75 * w)).astype(np.uint8)
