"""Traffic rules on a scene's map: where each light's stop line is, and when a path crosses one.

A light controls a lane and its stop line is at the end of that lane's centreline
(`core.scene.TrafficLights`). Pure numpy; read by the closed-loop metric of red lights run
(`core.metrics.red_light_violations`) and by the DAgger labels' check that a drive is safe
(`core.training`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.scene import Scene

STOP_LINE_LATERAL_M = 2.5
"""How far from the lane's centre a crossing point may be and still cross its stop line
(a lane is 3-4 m wide; the next lane's centre is further)."""


@dataclass(frozen=True)
class StopLines:
    """The stop lines of a scene's lights, S of them (a lane in several pieces has a line
    at the end of each, as the features take them; the debugger draws the first one).

    rows:       (S,) int64, the light's row in `scene.lights.state`.
    points:     (S, 2) float64, metres, world: the end of the controlled lane's centreline.
    directions: (S, 2) float64, unit: the lane's direction there (travel across the line).
    """

    rows: np.ndarray
    points: np.ndarray
    directions: np.ndarray

    def __len__(self) -> int:
        return int(self.rows.shape[0])


def stop_lines(scene: Scene) -> StopLines:
    """Every light's stop line in `scene`'s map (lanes not in the map have none)."""
    m = scene.map
    rows, points, dirs = [], [], []
    for row, lane in enumerate(scene.lights.lane_ids):
        for e in np.flatnonzero(m.lane_id == lane):
            pts = m.polyline(int(e))
            if len(pts) < 2:
                continue
            u = pts[-1] - pts[-2]
            rows.append(row)
            points.append(pts[-1])
            dirs.append(u / max(float(np.linalg.norm(u)), 1e-9))
    return StopLines(
        np.array(rows, np.int64),
        np.array(points, np.float64).reshape(-1, 2),
        np.array(dirs, np.float64).reshape(-1, 2),
    )


def crossings(
    lines: StopLines, path: np.ndarray, lateral: float = STOP_LINE_LATERAL_M
) -> tuple[np.ndarray, np.ndarray]:
    """Where `path` ((P, 2) world points in order) crosses a stop line in its lane's
    direction: from behind the line (< 0 along the lane) to on or past it (>= 0), the
    second point within `lateral` m of the line's centre. Returns (K,) the step k (the
    crossing lies between points k and k + 1) and (K,) the line's index in `lines`, in
    order of k."""
    if not len(lines) or len(path) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d = path[None] - lines.points[:, None]  # (S, P, 2)
    lon = (d * lines.directions[:, None]).sum(-1)
    lat = np.abs(
        d[..., 0] * lines.directions[:, None, 1] - d[..., 1] * lines.directions[:, None, 0]
    )
    hit = (lon[:, :-1] < 0) & (lon[:, 1:] >= 0) & (lat[:, 1:] < lateral)  # (S, P - 1)
    j, k = np.nonzero(hit)
    order = np.argsort(k, kind="stable")
    return k[order].astype(np.int64), j[order].astype(np.int64)


ALONG_RAD = np.pi / 4
"""How far a heading may turn from a lane's direction and still travel along it."""


def line_ahead(
    lines: StopLines, xy: np.ndarray, yaw: float, front: float, lateral: float = STOP_LINE_LATERAL_M
) -> tuple[int, float]:
    """The nearest stop line ahead of the SDV at a pose (`xy` (2,) world centre, `yaw`
    radians, `front` m from its centre to its front): the line's index in `lines` and the
    distance from the front to it (m, >= 0), among the lines the SDV heads along (within
    ALONG_RAD of the lane's direction) with its front behind the line and within `lateral`
    m of the line's centre; (-1, inf) where there is none."""
    if not len(lines):
        return -1, float("inf")
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    d = np.asarray(xy, np.float64) + front * heading - lines.points  # (S, 2)
    lon = (d * lines.directions).sum(-1)
    lat = np.abs(d[:, 0] * lines.directions[:, 1] - d[:, 1] * lines.directions[:, 0])
    ok = (lon < 0) & (lat < lateral) & (lines.directions @ heading > np.cos(ALONG_RAD))
    if not ok.any():
        return -1, float("inf")
    j = int(np.flatnonzero(ok)[np.argmax(lon[ok])])
    return j, float(-lon[j])
