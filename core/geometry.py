"""Small pure geometry helpers on polylines and angles (numpy)."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def arc_length(points: np.ndarray) -> np.ndarray:
    """(K,) cumulative arc length of a (K, 2) polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, num: int | None = None, step: float | None = None) -> np.ndarray:
    """Resample a (K, 2) polyline by arc length to `num` points or a spacing of `step` metres."""
    s = arc_length(points)
    if s[-1] <= 0:
        n = num or 2
        return np.repeat(points[:1], n, axis=0)
    if num is None:
        num = max(2, int(np.ceil(s[-1] / step)) + 1)
    q = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=-1)


def headings(points: np.ndarray) -> np.ndarray:
    """(K,) heading of a (K, 2) polyline at each point (forward difference, last repeated)."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def curvature(points: np.ndarray) -> np.ndarray:
    """(K,) absolute curvature (1/m) of a (K, 2) polyline by heading change over arc length."""
    h = np.unwrap(headings(points))
    s = arc_length(points)
    k = np.abs(np.gradient(h, s, edge_order=1)) if len(s) > 2 else np.zeros(len(s))
    return np.nan_to_num(k)


def offset_polyline(points: np.ndarray, offset: np.ndarray | float) -> np.ndarray:
    """Shift a (K, 2) polyline to its left by `offset` metres (scalar or (K,))."""
    h = headings(points)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=-1)
    return points + normal * np.asarray(offset, np.float64).reshape(-1, 1)


def segment_crossings(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
    """Arc lengths (s_a, s_b) where polylines a (K, 2) and b (L, 2) cross, sorted by s_a."""
    p, r = a[:-1], np.diff(a, axis=0)  # (K-1, 2)
    q, s = b[:-1], np.diff(b, axis=0)  # (L-1, 2)
    rxs = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    qp = q[None] - p[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[None, :, 1] - qp[..., 1] * s[None, :, 0]) / rxs
        u = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / rxs
    hit = (np.abs(rxs) > 1e-12) & (t >= 0) & (t < 1) & (u >= 0) & (u < 1)
    ia, ib = np.nonzero(hit)
    if ia.size == 0:
        return []
    sa, sb = arc_length(a), arc_length(b)
    la, lb = np.diff(sa), np.diff(sb)
    out = sorted(zip(sa[ia] + t[ia, ib] * la[ia], sb[ib] + u[ia, ib] * lb[ib]))
    return [(float(x), float(y)) for x, y in out]
