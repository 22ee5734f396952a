"""Vectorised, SDV-centric model inputs and training targets from (scene, frame).

Everything is expressed in the SDV's frame at the current frame (x forward, y left, metres),
then scaled by `XY_SCALE` for the network. Three element groups, each a set of points:
- sdv:    (1, Ks + 1, F_SDV)  moving/stationary flags over the last Ks steps + current state
          (with `FeatureConfig.speed_history`, each past point carries its own speed)
- agents: (A, Ka + 1, F_AGENT) the nearest agents' poses, speed, size and kind over Ka steps
- map:    (E, P, F_MAP) map pieces (lanes, boundaries, edges, crosswalks, stop lines,
          intersections), the route and static obstacles, with traffic-light states.
Padding masks mark real points and real elements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from core.geometry import arc_length, resample, wrap_angle
from core.rules import stop_lines
from core.scene import AgentKind, LightState, PolylineKind, Scene

XY_SCALE = 1.0 / 20.0
NUM_AGENT_KINDS = len(AgentKind)
NUM_POLY_KINDS = len(PolylineKind)
# map point: x, y, cos, sin, polyline kind one-hot, obstacle, route, light one-hot
F_MAP = 4 + NUM_POLY_KINDS + 2 + len(LightState)
# agent point: x, y, cos, sin, speed, length, width, time, kind one-hot
F_AGENT = 8 + NUM_AGENT_KINDS
# sdv point: moving flag, time, speed (current, or then with speed_history), acceleration,
# length, width
F_SDV = 6
SDV_HORIZON = 45
AGENT_HORIZON = 30


@dataclass(frozen=True)
class FeatureConfig:
    """Caps and radii of the vectorised input."""

    max_agents: int = 64
    agent_history: int = 10  # steps (1 s at 10 Hz)
    sdv_history: int = 30  # steps (3 s)
    agent_radius: float = 60.0  # m
    max_map: int = 160  # map elements
    map_radius: float = 70.0  # m
    piece_length: float = 20.0  # m, long polylines are cut into pieces this long
    points_per_piece: int = 8
    moving_speed: float = 0.5  # m/s, moving/stationary threshold
    # each past SDV point carries the speed the SDV had then (else all carry the current
    # speed): the driver's recent speeds, what a per-scene driving style shows itself in
    speed_history: bool = False
    # the route's pieces carry the light of each stop line they pass (`route_light_rows`):
    # the SDV's own light on its own way, rather than only on the lanes it controls
    route_lights: bool = False

    def __post_init__(self):
        if min(self.max_agents, self.max_map, self.points_per_piece) < 1:
            raise ValueError("FeatureConfig: caps must be >= 1")


@dataclass(frozen=True, eq=False)
class MapPieces:
    """A scene's map cut into fixed-size pieces, world frame (precomputed once per scene).

    xy:        (E, P, 2) float64 points.
    kind:      (E,) int, PolylineKind, or -1 route, -2 obstacle.
    light_row: (E,) int, row in scene.lights.state controlling it (for a route piece with
               `FeatureConfig.route_lights`: the light of the stop line it passes), -1 none.
    source:    (E,) int, what the piece was cut from: the map polyline's index (kind >= 0),
               the obstacle's row in `scene.map.obstacles` (obstacle), 0 (route).
    """

    xy: np.ndarray
    kind: np.ndarray
    light_row: np.ndarray
    source: np.ndarray


ROUTE, OBSTACLE = -1, -2
ROUTE_LIGHT_M = 1.5  # m: a route piece passes a stop line that lies this close to it
ROUTE_LIGHT_RAD = np.pi / 4  # and runs within this of the controlled lane's heading there


def route_light_rows(scene: Scene, pieces: list[np.ndarray]) -> np.ndarray:
    """(len(pieces),) int: for each piece of the route ((P, 2) world points), the row in
    `scene.lights.state` of the light whose stop line (the end of the lane it controls) it
    passes: within ROUTE_LIGHT_M, heading along that lane within ROUTE_LIGHT_RAD (so the
    far side's stop lines, which an intersection's route passes too, are not taken); the
    nearest where several; -1 none."""
    sl = stop_lines(scene)
    headings = np.arctan2(sl.directions[:, 1], sl.directions[:, 0])
    lines = list(zip(sl.rows.tolist(), sl.points, headings.tolist()))  # (row, point, heading)
    out = np.full(len(pieces), -1, np.int64)
    for i, piece in enumerate(pieces):
        a, b = piece[:-1], piece[1:]
        seg = b - a
        seg_len2 = np.maximum((seg**2).sum(-1), 1e-12)
        best = ROUTE_LIGHT_M
        for row, stop, heading in lines:
            t = np.clip(((stop - a) * seg).sum(-1) / seg_len2, 0.0, 1.0)
            dist = np.linalg.norm(a + t[:, None] * seg - stop, axis=1)
            k = int(dist.argmin())
            h = np.arctan2(seg[k, 1], seg[k, 0])
            if dist[k] <= best and abs(wrap_angle(h - heading)) <= ROUTE_LIGHT_RAD:
                best, out[i] = float(dist[k]), row
    return out


def _pieces(pts: np.ndarray, length: float, p: int) -> list[np.ndarray]:
    s = arc_length(pts)
    total = s[-1]
    n = max(1, int(np.ceil(total / length)))
    out = []
    for k in range(n):
        q = np.linspace(k * total / n, (k + 1) * total / n, p)
        out.append(np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], -1))
    return out


def map_pieces(scene: Scene, cfg: FeatureConfig) -> MapPieces:
    m = scene.map
    light_of = {int(lane): r for r, lane in enumerate(scene.lights.lane_ids)}
    xy, kind, light, source = [], [], [], []
    for e in range(m.num_polylines):
        pts = m.polyline(e)
        for piece in _pieces(pts, cfg.piece_length, cfg.points_per_piece):
            xy.append(piece)
            kind.append(int(m.kind[e]))
            light.append(light_of.get(int(m.lane_id[e]), -1))
            source.append(e)
    if len(scene.route) >= 2:
        route = _pieces(scene.route, cfg.piece_length, cfg.points_per_piece)
        rows = route_light_rows(scene, route) if cfg.route_lights else np.full(len(route), -1)
        for piece, row in zip(route, rows, strict=True):
            xy.append(piece)
            kind.append(ROUTE)
            light.append(int(row))
            source.append(0)
    from core.collision import box_corners

    for o, box in enumerate(m.obstacles):
        c = box_corners(box)
        xy.append(resample(np.concatenate([c, c[:1]]), num=cfg.points_per_piece))
        kind.append(OBSTACLE)
        light.append(-1)
        source.append(o)
    p = cfg.points_per_piece
    return MapPieces(
        xy=np.array(xy, np.float64).reshape(-1, p, 2),
        kind=np.array(kind, np.int64),
        light_row=np.array(light, np.int64),
        source=np.array(source, np.int64),
    )


@dataclass(frozen=True, eq=False)
class Features:
    """One sample's inputs (numpy, float32), SDV frame, scaled by XY_SCALE where positions.

    sdv:         (1, Ks + 1, F_SDV);  sdv_mask (1, Ks + 1)
    agents:      (A, Ka + 1, F_AGENT); agents_mask (A, Ka + 1); agent_index (A,) into
                 scene.agents (the agents kept, nearest first)
    map:         (E, P, F_MAP); map_mask (E, P); map_index (E,) into the scene's
                 `MapPieces` (the pieces kept, nearest first)
    sdv_state:   (5,) x, y, theta, v, a of the SDV now (x = y = theta = 0: SDV frame)
    pose:        (3,) the SDV's world pose (x, y, yaw) defining the frame
    """

    sdv: np.ndarray
    sdv_mask: np.ndarray
    agents: np.ndarray
    agents_mask: np.ndarray
    agent_index: np.ndarray
    map: np.ndarray
    map_mask: np.ndarray
    sdv_state: np.ndarray
    pose: np.ndarray
    map_index: np.ndarray


@dataclass(frozen=True, eq=False)
class Targets:
    """Training targets in the SDV frame (metres, radians, not scaled).

    sdv:         (T_s, 3) x, y, theta;  sdv_mask (T_s,)
    agents:      (A, T_a, 3);           agents_mask (A, T_a)
    on_log:      the SDV's state is the log's own (not perturbed, not a closed-loop state)
    """

    sdv: np.ndarray
    sdv_mask: np.ndarray
    agents: np.ndarray
    agents_mask: np.ndarray
    on_log: bool = True


def to_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World (..., 2) -> the frame of pose (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = xy - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Frame of pose (..., 2) -> world."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return (
        np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + pose[:2]
    )


def sdv_state_at(scene: Scene, frame: int) -> np.ndarray:
    """(5,) world x, y, yaw, speed, acceleration of the logged SDV at `frame`."""
    v = scene.sdv.speed[0]
    a = (v[frame] - v[frame - 1]) / scene.dt if frame > 0 else 0.0
    return np.array([*scene.sdv.xy[0, frame], scene.sdv.yaw[0, frame], v[frame], a])


def input_agents(scene: Scene, frame: int, xy: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """(A,) rows of `scene.agents` the input holds at `frame` around world point `xy`: the
    `cfg.max_agents` nearest valid agents within `cfg.agent_radius`, nearest first."""
    ag = scene.agents
    if not ag.num_objects:
        return np.zeros(0, np.int64)
    d = np.linalg.norm(ag.xy[:, frame] - xy, axis=-1)
    cand = np.flatnonzero(ag.valid[:, frame] & (d < cfg.agent_radius))
    return cand[np.argsort(d[cand], kind="stable")][: cfg.max_agents]


def input_pieces(pieces: MapPieces, pose: np.ndarray, cfg: FeatureConfig):
    """(E,) rows of `pieces` the input holds seen from `pose`: the `cfg.max_map` nearest
    within `cfg.map_radius` (by their nearest point), nearest first; and every piece's
    points in the frame of `pose` (E_all, P, 2)."""
    if not pieces.xy.shape[0]:
        return np.zeros(0, np.int64), np.zeros((0, cfg.points_per_piece, 2))
    local = to_frame(pieces.xy, pose)  # (E, P, 2)
    dmin = np.linalg.norm(local, axis=-1).min(axis=1)
    near = np.flatnonzero(dmin < cfg.map_radius)
    return near[np.argsort(dmin[near], kind="stable")][: cfg.max_map], local


def featurize(
    scene: Scene,
    frame: int,
    cfg: FeatureConfig,
    pieces: MapPieces | None = None,
    sdv_now: np.ndarray | None = None,
    sdv_speeds: np.ndarray | None = None,
) -> Features:
    """The model input at `frame`.

    sdv_now:    (5,) world x, y, yaw, v, a to use instead of the log (closed loop, perturbation).
    sdv_speeds: (Ks,) m/s the SDV's speeds 1..Ks steps ago, newest first, instead of the
                log's (closed loop); the moving flags follow from them.
    """
    if not 0 <= frame < scene.num_frames:
        raise IndexError(f"frame {frame} outside 0..{scene.num_frames - 1}")
    pieces = map_pieces(scene, cfg) if pieces is None else pieces
    now = sdv_state_at(scene, frame) if sdv_now is None else np.asarray(sdv_now, np.float64)
    pose = now[:3]

    # --- SDV: moving flags over the past Ks steps, and the current state
    ks = cfg.sdv_history
    past = frame - np.arange(ks + 1)  # (Ks + 1,) now, 1 step ago, ...
    ok = past >= 0
    if sdv_speeds is None:
        speeds = scene.sdv.speed[0, np.clip(past, 0, None)].astype(np.float64)
        speeds[0] = now[3]
    else:
        hist = np.asarray(sdv_speeds, np.float64)[:ks]
        speeds = np.concatenate(
            [[now[3]], hist, np.full(ks - len(hist), hist[-1] if len(hist) else now[3])]
        )
    moving = speeds > cfg.moving_speed
    length, width = scene.sdv.size[0]
    sdv = np.zeros((1, ks + 1, F_SDV), np.float32)
    sdv[0, :, 0] = moving
    sdv[0, :, 1] = -np.arange(ks + 1) / ks
    sdv[0, :, 2] = (speeds if cfg.speed_history else now[3]) / 10.0
    sdv[0, :, 3] = now[4] / 3.0
    sdv[0, :, 4] = length / 5.0
    sdv[0, :, 5] = width / 2.0
    sdv_mask = ok[None].copy()

    # --- agents: the nearest valid at this frame
    ag = scene.agents
    ka = cfg.agent_history
    order = input_agents(scene, frame, pose[:2], cfg)
    hist = frame - np.arange(ka + 1)
    hist_ok = hist >= 0
    hc = np.clip(hist, 0, None)
    a_n = len(order)
    agents = np.zeros((a_n, ka + 1, F_AGENT), np.float32)
    amask = np.zeros((a_n, ka + 1), bool)
    if a_n:
        xy = to_frame(ag.xy[order][:, hc], pose)  # (A, Ka + 1, 2)
        yaw = wrap_angle(ag.yaw[order][:, hc] - pose[2])
        amask = ag.valid[order][:, hc] & hist_ok[None]
        agents[..., 0:2] = xy * XY_SCALE
        agents[..., 2] = np.cos(yaw)
        agents[..., 3] = np.sin(yaw)
        agents[..., 4] = np.linalg.norm(ag.velocity[order][:, hc], axis=-1) / 10.0
        agents[..., 5] = (ag.size[order, 0] / 5.0)[:, None]
        agents[..., 6] = (ag.size[order, 1] / 2.0)[:, None]
        agents[..., 7] = -np.arange(ka + 1) / ka
        agents[np.arange(a_n), :, 8 + ag.kind[order].astype(int)] = 1.0
        agents[~amask] = 0.0

    # --- map pieces near the SDV
    sel, local = input_pieces(pieces, pose, cfg)
    e_n, p = len(sel), cfg.points_per_piece
    mp = np.zeros((e_n, p, F_MAP), np.float32)
    if e_n:
        lx = local[sel]
        d = np.diff(lx, axis=1)
        d = np.concatenate([d, d[:, -1:]], axis=1)
        h = np.arctan2(d[..., 1], d[..., 0])
        mp[..., 0:2] = lx * XY_SCALE
        mp[..., 2] = np.cos(h)
        mp[..., 3] = np.sin(h)
        kind = pieces.kind[sel]
        rows = np.arange(e_n)
        is_poly = kind >= 0
        mp[rows[is_poly], :, 4 + kind[is_poly]] = 1.0
        mp[rows[kind == OBSTACLE], :, 4 + NUM_POLY_KINDS] = 1.0
        mp[rows[kind == ROUTE], :, 5 + NUM_POLY_KINDS] = 1.0
        lr = pieces.light_row[sel]
        state = np.zeros(e_n, np.int64)
        lit = lr >= 0
        if lit.any():
            state[lit] = scene.lights.state[lr[lit], frame]
        mp[rows, :, 6 + NUM_POLY_KINDS + state] = 1.0
    map_mask = np.ones((e_n, p), bool)
    return Features(
        sdv=sdv,
        sdv_mask=sdv_mask,
        agents=agents,
        agents_mask=amask,
        agent_index=order,
        map=mp,
        map_mask=map_mask,
        sdv_state=np.array([0.0, 0.0, 0.0, now[3], now[4]], np.float32),
        pose=pose,
        map_index=sel,
    )


def targets(scene: Scene, frame: int, feats: Features) -> Targets:
    """Future SDV (45 steps) and agent (30 steps) poses in the frame of `feats.pose`."""
    t = scene.num_frames
    fut_s = frame + 1 + np.arange(SDV_HORIZON)
    ok_s = fut_s < t
    fs = np.clip(fut_s, 0, t - 1)
    sxy = to_frame(scene.sdv.xy[0, fs], feats.pose)
    syaw = np.unwrap(wrap_angle(scene.sdv.yaw[0, fs] - feats.pose[2]))
    sdv = np.concatenate([sxy, syaw[:, None]], -1).astype(np.float32)
    fut_a = frame + 1 + np.arange(AGENT_HORIZON)
    ok_a = fut_a < t
    fa = np.clip(fut_a, 0, t - 1)
    idx = feats.agent_index
    axy = to_frame(scene.agents.xy[idx][:, fa], feats.pose)
    ayaw = wrap_angle(scene.agents.yaw[idx][:, fa] - feats.pose[2])
    ayaw = np.unwrap(ayaw, axis=-1) if len(idx) else ayaw
    agents = np.concatenate([axy, ayaw[..., None]], -1).astype(np.float32)
    amask = scene.agents.valid[idx][:, fa] & ok_a[None]
    return Targets(sdv=sdv, sdv_mask=ok_s, agents=agents, agents_mask=amask)


def collate(feats: list[Features], tgts: list[Targets] | None = None) -> dict[str, torch.Tensor]:
    """Pad a list of samples to the largest agent and map counts: a dict of tensors.

    Keys: sdv (B, 1, Ks+1, F), sdv_mask, agents (B, A, Ka+1, F), agents_mask, agent_valid
    (B, A), map (B, E, P, F), map_mask, map_valid (B, E), sdv_state (B, 5) and, with targets,
    sdv_target (B, T_s, 3), sdv_target_mask (B, T_s), agent_target (B, A, T_a, 3),
    agent_target_mask (B, A, T_a), sdv_on_log (B,).
    """
    b = len(feats)
    a = max([f.agents.shape[0] for f in feats] + [1])
    e = max([f.map.shape[0] for f in feats] + [1])
    f0 = feats[0]
    out = {
        "sdv": torch.from_numpy(np.stack([f.sdv for f in feats])),
        "sdv_mask": torch.from_numpy(np.stack([f.sdv_mask for f in feats])),
        "sdv_state": torch.from_numpy(np.stack([f.sdv_state for f in feats])),
    }
    ag = np.zeros((b, a, *f0.agents.shape[1:]), np.float32)
    am = np.zeros((b, a, f0.agents.shape[1]), bool)
    mp = np.zeros((b, e, *f0.map.shape[1:]), np.float32)
    mm = np.zeros((b, e, f0.map.shape[1]), bool)
    for i, f in enumerate(feats):
        ag[i, : len(f.agents)] = f.agents
        am[i, : len(f.agents)] = f.agents_mask
        mp[i, : len(f.map)] = f.map
        mm[i, : len(f.map)] = f.map_mask
    out.update(
        agents=torch.from_numpy(ag),
        agents_mask=torch.from_numpy(am),
        map=torch.from_numpy(mp),
        map_mask=torch.from_numpy(mm),
    )
    out["agent_valid"] = out["agents_mask"].any(-1)
    out["map_valid"] = out["map_mask"].any(-1)
    if tgts is not None:
        at = np.zeros((b, a, AGENT_HORIZON, 3), np.float32)
        atm = np.zeros((b, a, AGENT_HORIZON), bool)
        for i, t in enumerate(tgts):
            at[i, : len(t.agents)] = t.agents
            atm[i, : len(t.agents)] = t.agents_mask
        out.update(
            sdv_target=torch.from_numpy(np.stack([t.sdv for t in tgts])),
            sdv_target_mask=torch.from_numpy(np.stack([t.sdv_mask for t in tgts])),
            agent_target=torch.from_numpy(at),
            agent_target_mask=torch.from_numpy(atm),
            sdv_on_log=torch.tensor([t.on_log for t in tgts], dtype=torch.bool),
        )
    return out
