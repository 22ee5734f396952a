"""The frame model's geometry and colour helpers: line segments from polylines and boxes,
circles, per-segment colours, blending over the canvas, and which dots stand clear of a
path."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from spn_viz import look

BACKGROUND = np.array([20, 20, 20], np.float64)  # the canvas, as Chromium shows it

Colour = Callable[[np.ndarray], np.ndarray]


def identity(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.uint8)


# --- geometry ---------------------------------------------------------------------------------


def blend(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Opacity on a line without per-segment alpha: blend towards the background, in the
    colours shown."""
    # in 1/64 steps: no eye tells them apart, and a sink's colour transform then meets a
    # few dozen colours per base colour, not a new one every frame
    a = np.round(np.asarray(alpha, np.float64) * 64.0)[..., None] / 64.0
    return (BACKGROUND + (rgb.astype(np.float64) - BACKGROUND) * a).astype(np.uint8)


def segments(lines: np.ndarray, z: float) -> np.ndarray:
    """(K, P, 2) polylines -> (K * (P - 1), 2, 3) segments at height z."""
    lines = np.asarray(lines, np.float64)
    if lines.ndim != 3 or lines.shape[0] == 0 or lines.shape[1] < 2:
        return np.zeros((0, 2, 3), np.float32)
    seg = np.stack([lines[:, :-1], lines[:, 1:]], 2).reshape(-1, 2, 2)
    return np.concatenate([seg, np.full((len(seg), 2, 1), z)], -1).astype(np.float32)


def polyline_segments(lines: list[np.ndarray], z: float) -> tuple[np.ndarray, np.ndarray]:
    """Ragged polylines -> (S, 2, 3) segments and (S,) the polyline index of each."""
    segs, owner = [], []
    for i, p in enumerate(lines):
        if len(p) >= 2:
            segs.append(np.stack([p[:-1], p[1:]], 1))
            owner.append(np.full(len(p) - 1, i))
    if not segs:
        return np.zeros((0, 2, 3), np.float32), np.zeros(0, np.int64)
    s = np.concatenate(segs)
    return (
        np.concatenate([s, np.full((*s.shape[:2], 1), z)], -1).astype(np.float32),
        np.concatenate(owner),
    )


def outline(boxes: np.ndarray, z: float) -> np.ndarray:
    """(K, 5) boxes -> (4 K, 2, 3) their outlines as segments."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    if not len(boxes):
        return np.zeros((0, 2, 3), np.float32)
    c = look.box_corners(boxes)  # (K, 4, 2)
    return segments(np.concatenate([c, c[:, :1]], 1), z)


def circle(xy: np.ndarray, r: float, z: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n + 1)
    ring = np.asarray(xy, np.float64)[:, None] + r * np.stack([np.cos(a), np.sin(a)], -1)[None]
    return segments(ring, z)


def paint(rgb: np.ndarray, per: int) -> np.ndarray:
    """(K, 3) colours -> (K * per, 2, 3): each item's colour on its `per` segments' ends."""
    rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
    return np.repeat(rgb, per, 0)[:, None].repeat(2, 1)


# --- the frame model --------------------------------------------------------------------------


OVERLAP_M = 1.0
"""Two plans' dots this close (m) are one place: only the first plan's is drawn, so where
the plans run together their dots do not bury each other (and the chosen plan's) in
confetti; a plan's dot this close to the chosen plan's path is not drawn either."""


def thin_dots(dots: np.ndarray, order, path: np.ndarray | None, within: float = OVERLAP_M):
    """(N, D) which dots (N plans, D dots, 2) to draw, taking the plans in `order` (indices,
    first the most important): all of the first plan's; of each next plan's, those farther
    than `within` from every dot already drawn of another plan and, given a `path` (P, 2, the
    chosen plan's), from that path. A plan not in `order` draws none."""
    keep = np.zeros(dots.shape[:2], bool)
    clear = clear_of(dots, path, within) if path is not None else np.ones_like(keep)
    drawn = np.empty((0, 2))
    for i, k in enumerate(order):
        mine = dots[k]
        ok = np.ones(len(mine), bool) if i == 0 else clear[k].copy()
        if len(drawn):
            near = np.linalg.norm(mine[:, None] - drawn[None], axis=-1).min(1) <= within
            ok &= ~near
        keep[k] = ok
        drawn = np.concatenate([drawn, mine[ok]])
    return keep


def clear_of(dots: np.ndarray, path: np.ndarray, within: float = OVERLAP_M) -> np.ndarray:
    """(N, D) whether each dot (N, D, 2) is farther than `within` from the polyline `path`
    (P, 2); every point of `path` itself is not (distance to its segments)."""
    a, b = path[:-1], path[1:]  # (S, 2) segments
    ab = b - a
    pts = dots.reshape(-1, 1, 2)
    t = np.clip(((pts - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(pts - (a + t[..., None] * ab), axis=-1).min(1)  # (N * D,)
    return (d > within).reshape(dots.shape[:2])


def ground_point(ray_origin, ray_direction, z: float = 0.0) -> np.ndarray | None:
    """(3,) where a ray (a click's, scene coordinates) meets the plane at height `z` (m), or
    None for a ray that runs parallel to it or away from it."""
    o, d = np.asarray(ray_origin, np.float64), np.asarray(ray_direction, np.float64)
    if abs(d[2]) < 1e-9:
        return None
    t = (z - o[2]) / d[2]
    return o + t * d if t > 0 else None


def measure_segments(points: np.ndarray, z: float, cross_m: float = 0.6) -> np.ndarray:
    """(S, 2, 3) what a measurement draws at height `z`: a cross at each point (2, scene
    metres) and, with two, the line between them."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    out = []
    for p in pts:
        for d in ((cross_m, cross_m), (cross_m, -cross_m)):
            out.append([[p[0] - d[0], p[1] - d[1], z], [p[0] + d[0], p[1] + d[1], z]])
    if len(pts) == 2:
        out.append([[*pts[0], z], [*pts[1], z]])
    return np.array(out, np.float32).reshape(-1, 2, 3)
