"""A small lane-graph builder for the synthetic scenes: lanes, links and map polylines."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry import arc_length, offset_polyline, resample, segment_crossings
from core.scene import MapData, PolylineKind

LANE_WIDTH = 3.5  # m
STEP = 1.0  # m, internal sampling of lanes and paths


def line(p0, p1) -> np.ndarray:
    """(K, 2) straight polyline from p0 to p1 sampled every STEP metres."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return resample(np.stack([p0, p1]), step=STEP)


def bezier(p0, h0: float, p1, h1: float) -> np.ndarray:
    """Cubic Bezier from p0 with heading h0 (rad) to p1 with heading h1, resampled by arc."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    k = 0.45 * np.linalg.norm(p1 - p0)
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    u = np.linspace(0, 1, 200)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c0 + 3 * (1 - u) * u**2 * c1 + u**3 * p1
    return resample(pts, step=STEP)


def integrate_curvature(p0, h0: float, kappa: np.ndarray) -> np.ndarray:
    """Polyline from p0 with heading h0 whose curvature per STEP metre is `kappa` (1/m)."""
    h = h0 + np.concatenate([[0.0], np.cumsum(kappa[:-1] * STEP)])
    d = np.stack([np.cos(h), np.sin(h)], -1) * STEP
    return np.asarray(p0, float) + np.concatenate([np.zeros((1, 2)), np.cumsum(d[:-1], 0)])


@dataclass
class Lane:
    id: int
    pts: np.ndarray  # (K, 2)
    width: float = LANE_WIDTH
    junction: bool = False  # inside an intersection (for a walking path: a marked crossing)
    hidden: bool = False  # a walking path: not exported as a lane centreline
    turn: str = "straight"  # straight / left / right, for connectors
    arm: int = -1  # for connectors: the incoming arm
    successors: list[int] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(arc_length(self.pts)[-1])


@dataclass
class RoadNet:
    """Lanes and the non-lane map polylines of one synthetic scene (mutable while built)."""

    lanes: list[Lane] = field(default_factory=list)
    polylines: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (PolylineKind, pts)
    obstacles: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    left_yields: bool = False  # signalised: left turns yield to oncoming traffic
    walk_lanes: dict = field(default_factory=dict)  # (from, to, slot) -> walking lane id

    def add_lane(self, pts: np.ndarray, **kw) -> int:
        lane = Lane(id=len(self.lanes), pts=np.asarray(pts, float), **kw)
        self.lanes.append(lane)
        return lane.id

    def link(self, a: int, b: int) -> None:
        self.lanes[a].successors.append(b)

    def add_polyline(self, kind: PolylineKind, pts: np.ndarray) -> None:
        self.polylines.append((int(kind), np.asarray(pts, float)))

    def add_road_edges(self, centre: np.ndarray, left: float, right: float) -> None:
        """Road edges `left` m left and `right` m right of a road's centre polyline."""
        self.add_polyline(PolylineKind.ROAD_EDGE, offset_polyline(centre, left))
        self.add_polyline(PolylineKind.ROAD_EDGE, offset_polyline(centre, -right))

    def add_boundaries(self, lane: int) -> None:
        pts = self.lanes[lane].pts
        w = self.lanes[lane].width / 2
        self.add_polyline(PolylineKind.LANE_BOUNDARY, offset_polyline(pts, w))
        self.add_polyline(PolylineKind.LANE_BOUNDARY, offset_polyline(pts, -w))

    def add_crosswalk(self, centre, heading: float, length: float, width: float = 3.0) -> None:
        c, h = np.asarray(centre, float), heading
        u, n = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
        corners = [
            c + u * length / 2 + n * width / 2,
            c - u * length / 2 + n * width / 2,
            c - u * length / 2 - n * width / 2,
            c + u * length / 2 - n * width / 2,
        ]
        self.add_polyline(PolylineKind.CROSSWALK, np.array(corners + corners[:1]))

    def add_stop_line(self, lane: int) -> None:
        """A stop line across the end of `lane`."""
        pts, w = self.lanes[lane].pts, self.lanes[lane].width / 2
        d = pts[-1] - pts[-2]
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        self.add_polyline(PolylineKind.STOP_LINE, np.stack([pts[-1] + n * w, pts[-1] - n * w]))

    # --- relations used by the traffic simulation ---------------------------------------

    def crossings(self) -> list[tuple[int, int, float, float, float]]:
        """(lane a, lane b, s_a, s_b, angle) for lanes that cross geometrically.

        Checked for junction lanes against each other and for walking paths against every
        driving lane; lanes that share a start (diverge) or an end (merge) are left to
        `merges` and the shared-lane following.
        """
        out = []
        drive = [la for la in self.lanes if not la.hidden]
        walk = [la for la in self.lanes if la.hidden]
        pairs = [
            (a, b) for i, a in enumerate(drive) if a.junction for b in drive[i + 1 :] if b.junction
        ]
        pairs += [(a, b) for a in walk for b in drive]
        for a, b in pairs:
            if (
                np.linalg.norm(a.pts[0] - b.pts[0]) < 0.5
                or np.linalg.norm(a.pts[-1] - b.pts[-1]) < 0.5
            ):
                continue
            xs = segment_crossings(a.pts, b.pts)
            if not xs:
                continue
            sa, sb = xs[0]
            ha = _heading_at(a.pts, sa)
            hb = _heading_at(b.pts, sb)
            out.append((a.id, b.id, sa, sb, float(abs(np.sin(ha - hb)))))
        return out

    def merges(self) -> list[tuple[int, int, int, float, float]]:
        """(lane a, lane b, common successor, zone_a, zone_b): lanes that end where they merge.

        zone_x is the length before the merge point over which lane x runs within a car's
        width of the other lane.
        """
        out = []
        preds: dict[int, list[int]] = {}
        for la in self.lanes:
            for s in la.successors:
                preds.setdefault(s, []).append(la.id)
        for succ, ps in preds.items():
            for i, a in enumerate(ps):
                for b in ps[i + 1 :]:
                    za = _near_length(self.lanes[a].pts, self.lanes[b].pts)
                    zb = _near_length(self.lanes[b].pts, self.lanes[a].pts)
                    out.append((a, b, succ, za, zb))
        return out

    def to_map(self, export_step: float = 2.0) -> MapData:
        polys: list[tuple[int, int, np.ndarray]] = []
        for la in self.lanes:
            if not la.hidden:
                polys.append(
                    (int(PolylineKind.LANE_CENTER), la.id, resample(la.pts, step=export_step))
                )
        for kind, pts in self.polylines:
            if kind in (PolylineKind.CROSSWALK, PolylineKind.STOP_LINE, PolylineKind.INTERSECTION):
                polys.append((kind, -1, pts))
            else:
                polys.append((kind, -1, resample(pts, step=export_step)))
        succ = [(la.id, s) for la in self.lanes if not la.hidden for s in la.successors]
        return MapData.from_polylines(polys, succ, self.obstacles)


def _heading_at(pts: np.ndarray, s: float) -> float:
    sl = arc_length(pts)
    k = int(np.clip(np.searchsorted(sl, s), 1, len(pts) - 1))
    d = pts[k] - pts[k - 1]
    return float(np.arctan2(d[1], d[0]))


def _near_length(a: np.ndarray, b: np.ndarray, dist: float = 3.0) -> float:
    """Length at the end of polyline a over which it stays within `dist` m of polyline b."""
    d = np.linalg.norm(a[:, None] - b[None], axis=-1).min(axis=1)  # (K,)
    far = np.flatnonzero(d > dist)
    s = arc_length(a)
    return float(s[-1] - (s[far[-1]] if far.size else 0.0))
