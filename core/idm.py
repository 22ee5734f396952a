"""A rule-based baseline: the Intelligent Driver Model along the route, with a few speed
and lateral candidates, as a multi-plan planner (`core.planning`).

It is the planner everyone understands, to put beside the learned one in every evaluation.
The reference is nuPlan's `IDMPlanner` (devkit `nuplan/planning/simulation/planner/
idm_planner.py`): follow the route's centreline, keep the IDM gap to the nearest object in
the way (an agent, a static obstacle, the stop line of a red light). Here each frame gives
`num_plans` = 9 candidates: three lateral offsets from the centreline (0 and +-`OFFSET_M`)
times three speed profiles (IDM to the desired speed, IDM to 60 % of it, a comfortable stop).
Their probabilities are a fixed prior, the nominal plan (IDM, centred) first and the others
by how far they depart from it, so MinCost is plain IDM and MinCostCC takes the most probable
candidate that its collision check finds clear. Agents are predicted at constant velocity
(one mode), which is what MinCostCC checks against.

The IDM (Treiber et al. 2000): a = a_max (1 - (v / v0)^4 - (s* / s)^2), with
s* = s0 + v T + v dv / (2 sqrt(a_max b)), s the bumper gap to the leader and dv the speed
difference to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import arc_length
from core.planning import (
    AGENT_PREDICTIONS,
    PLAN_STEPS,
    PlannerBase,
    constant_velocity_agents,
    prediction_from_plans,
)
from core.prediction import FramePrediction
from core.scene import LightState, Scene

OFFSET_M = 1.0  # m lateral offset of the side candidates
BLEND_S = 2.0  # s over which a plan moves from the SDV's lateral offset to its own
PATH_STEP_M = 0.5  # m between the path's samples
PATH_AHEAD_M = 150.0  # m of path ahead of the SDV (4.5 s at the top speed is 90 m)


@dataclass(frozen=True)
class IdmConfig:
    """IDM parameters (nuPlan's defaults where it has them) and the candidate set.

    target_speed:  v0, m/s desired speed (nuPlan: 10).
    min_gap:       s0, m bumper gap kept when standing (nuPlan: 1).
    headway:       T, s time headway (nuPlan: 1.5).
    accel:         a_max, m/s^2 (nuPlan: 1).
    decel:         b, m/s^2 comfortable deceleration (nuPlan: 3).
    max_brake:     m/s^2 the hardest the plan brakes.
    lateral_accel: m/s^2 at most in curves (the speed is capped by the path's curvature).
    stop_decel:    m/s^2 of the stopping candidate.
    slow_factor:   v0 of the slow candidate as a fraction of target_speed.
    corridor:      m added to half the two widths: how far sideways an object is in the way
                   (the lateral clearance a candidate passes an object with at least).
    look_s:        s over which an agent's constant-velocity motion is checked for entering
                   the way (a pedestrian about to cross).
    """

    target_speed: float = 12.0
    min_gap: float = 2.0
    headway: float = 1.5
    accel: float = 1.5
    decel: float = 3.0
    max_brake: float = 8.0
    lateral_accel: float = 2.5
    stop_decel: float = 3.0
    slow_factor: float = 0.6
    corridor: float = 0.75
    look_s: float = 3.0


class IdmPlanner(PlannerBase):
    """IDM along the route with 3 lateral x 3 speed candidates (see the module)."""

    name = "IDM"
    num_plans = 9
    capabilities = frozenset({AGENT_PREDICTIONS})  # constant velocity, one mode

    def __init__(self, policy: str = "mincostcc", config: IdmConfig | None = None):
        self.config = config or IdmConfig()
        super().__init__(policy)
        # plan k: (offset, profile), profile 0 IDM, 1 slow IDM, 2 stop; nominal first
        combos = [(off, prof) for prof in range(3) for off in (0.0, OFFSET_M, -OFFSET_M)]
        self.offsets = np.array([o for o, _ in combos])
        self.profiles = np.array([p for _, p in combos])
        # prior: e^-(speed rank) e^-(|offset| / OFFSET_M), normalised
        w = np.exp(-self.profiles - np.abs(self.offsets) / OFFSET_M)
        self.prior = w / w.sum()

    def predict_frame(
        self, scene: Scene, frame: int, sdv: np.ndarray, speeds: np.ndarray
    ) -> FramePrediction:
        c = self.config
        path = route_path(scene, sdv)
        s_path = arc_length(path)
        tangent = _tangents(path)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
        d0 = float(np.dot(sdv[:2] - path[0], normal[0]))  # the SDV's lateral offset
        v_cap = _curve_speed(path, s_path, c.lateral_accel)
        length, width = scene.sdv.size[0]
        lead, lat, half = _obstacles(
            scene, frame, path, s_path, tangent, normal, (length, width), sdv[3], c
        )
        in_way = np.abs(lat[None] - self.offsets[:, None]) < half[None]  # (N, K)
        v0 = c.target_speed * np.where(self.profiles == 1, c.slow_factor, 1.0)
        s = _longitudinal(
            sdv[3], lead, in_way, v0, self.profiles == 2, s_path, v_cap, length, scene.dt, c
        )
        t = np.arange(1, PLAN_STEPS + 1) * scene.dt
        w = np.clip(t / BLEND_S, 0.0, 1.0)
        blend = 3 * w**2 - 2 * w**3  # smoothstep from the SDV's offset to the plan's
        d = d0 + (self.offsets[:, None] - d0) * blend[None]
        plans = _along(path, s_path, normal, s, d)
        agents = constant_velocity_agents(scene, frame, sdv[:2])
        return prediction_from_plans(frame, sdv, plans, self.prior, scene.dt, agents)


def route_path(scene: Scene, sdv: np.ndarray) -> np.ndarray:
    """(S, 2) the route's centreline from the SDV's projection onto it, PATH_AHEAD_M ahead at
    PATH_STEP_M (continued straight past the route's end; along the SDV's heading where the
    scene has no route)."""
    route = scene.route
    heading = np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    if len(route) < 2 or arc_length(route)[-1] < 1.0:
        route = np.stack([sdv[:2], sdv[:2] + heading * PATH_AHEAD_M])
    s = arc_length(route)
    seg = np.diff(route, axis=0)
    seg_len = np.maximum(np.linalg.norm(seg, axis=-1), 1e-9)
    # the SDV's projection: the nearest point on any segment heading within 90 deg of it
    u = np.clip(np.einsum("ij,ij->i", sdv[:2] - route[:-1], seg) / seg_len**2, 0.0, 1.0)
    foot = route[:-1] + u[:, None] * seg
    dist = np.linalg.norm(foot - sdv[:2], axis=-1)
    dist = np.where(seg @ heading > 0, dist, dist + 1e3)
    i = int(np.argmin(dist))
    s0 = s[i] + u[i] * seg_len[i]
    tail = seg[-1] / seg_len[-1]
    ext = np.concatenate([route, route[-1:] + tail * (PATH_AHEAD_M + 1.0)])
    se = np.concatenate([s, [s[-1] + PATH_AHEAD_M + 1.0]])
    q = s0 + np.arange(0.0, PATH_AHEAD_M + PATH_STEP_M, PATH_STEP_M)
    return np.stack([np.interp(q, se, ext[:, 0]), np.interp(q, se, ext[:, 1])], -1)


def _tangents(path: np.ndarray) -> np.ndarray:
    d = np.gradient(path, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


def _curve_speed(path: np.ndarray, s: np.ndarray, lat: float) -> np.ndarray:
    """(S,) m/s the speed at which the path's curvature gives `lat` lateral acceleration,
    the minimum over the next 10 m (slow down before the curve). The curvature is the
    heading change over 5 m (a polyline's kinks are not curves)."""
    t = _tangents(path)
    yaw = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    h = max(1, int(2.5 / PATH_STEP_M))
    pad = np.concatenate([np.full(h, yaw[0]), yaw, np.full(h, yaw[-1])])
    kappa = np.abs(pad[2 * h :] - pad[: -2 * h]) / (2 * h * PATH_STEP_M)
    v = np.sqrt(lat / np.maximum(kappa, 1e-6))
    w = max(1, int(10.0 / PATH_STEP_M))
    pad = np.concatenate([v, np.full(w, v[-1])])
    return np.lib.stride_tricks.sliding_window_view(pad, w + 1).min(-1)[: len(v)]


def _project(points: np.ndarray, path: np.ndarray, s: np.ndarray, normal: np.ndarray):
    """(K,) arc length along the path and lateral offset of each point (K, 2)."""
    d = np.linalg.norm(points[:, None] - path[None], axis=-1)
    j = np.argmin(d, axis=1)
    lat = np.einsum("ij,ij->i", points - path[j], normal[j])
    return s[j], lat, d[np.arange(len(points)), j]


def _obstacles(scene, frame, path, s_path, tangent, normal, size, speed, c: IdmConfig):
    """What may be in the way, K rows: (K, 3) the arc length of its rear at t = 0 (m from
    the SDV's centre; a mover by its speed along the path), its speed along the path (m/s)
    and its half length (m); (K,) its lateral offset from the path (m) and (K,) how close a
    candidate's offset must come to it to be in its way (m). Agents count where they are
    now and, those moving across the path, where their constant velocity takes them in
    1..`look_s` s (a pedestrian about to cross); static obstacles; the stop lines of red lights on the path (and of yellow ones
    where a comfortable stop still can). size: the SDV's (length, width); speed its m/s."""
    length, width = size
    rows_lead, rows_lat, rows_half = [], [], []
    ag = scene.agents
    rows = np.flatnonzero(ag.valid[:, frame]) if ag.num_objects else np.zeros(0, int)
    if len(rows):
        xy, vel, size = ag.xy[rows, frame], ag.velocity[rows, frame], ag.size[rows]
        near = np.linalg.norm(xy - path[0], axis=-1) < PATH_AHEAD_M
        xy, vel, size = xy[near], vel[near], size[near]
        times = np.arange(0.0, c.look_s + 1e-9, 1.0)
        pts = (xy[None] + vel[None] * times[:, None, None]).reshape(-1, 2)
        sa, lat, dist = _project(pts, path, s_path, normal)
        tt = np.repeat(times, len(xy))
        v = np.tile(vel, (len(times), 1))
        sz = np.tile(size, (len(times), 1))
        half = (width + sz[:, 1]) / 2 + c.corridor
        j = np.minimum((sa / PATH_STEP_M).astype(int), len(tangent) - 1)
        v_along = np.maximum(0.0, np.einsum("ij,ij->i", v, tangent[j]))
        v_across = np.abs(np.einsum("ij,ij->i", v, normal[j]))
        # later positions only of those crossing the path (straight-line motion of one
        # that follows a curve would cut across the SDV's lane)
        crossing = v_across > np.abs(np.einsum("ij,ij->i", v, tangent[j]))
        ok = (dist < half + OFFSET_M + 1.0) & (sa > 0.0) & (sa < s_path[-1] - 1.0)
        ok &= (tt == 0.0) | crossing
        rows_lead.append(np.stack([sa - v_along * tt, v_along, sz[:, 0] / 2], -1)[ok])
        rows_lat.append(lat[ok])
        rows_half.append(half[ok])
    obs = scene.map.obstacles
    if len(obs):
        so, lat, dist = _project(obs[:, :2], path, s_path, normal)
        ok = (so > 0.0) & (dist < 10.0)
        rows_lead.append(np.stack([so, np.zeros_like(so), obs[:, 3] / 2], -1)[ok])
        rows_lat.append(lat[ok])
        rows_half.append(((width + obs[:, 4]) / 2 + c.corridor)[ok])
    lights, mp = scene.lights, scene.map
    red = np.isin(lights.state[:, frame], (LightState.RED, LightState.YELLOW))
    for li in np.flatnonzero(red):
        lane = np.flatnonzero(mp.lane_id == lights.lane_ids[li])
        if not len(lane):
            continue
        line = mp.polyline(int(lane[0]))
        sl, lat, _ = _project(line[-1:], path, s_path, normal)
        j = min(int(sl[0] / PATH_STEP_M), len(tangent) - 1)
        end_dir = line[-1] - line[-2]
        along = float(end_dir @ tangent[j]) > 0.7 * float(np.linalg.norm(end_dir))
        # yellow: stop only where a comfortable stop still can
        can_stop = speed**2 / (2 * c.decel) < sl[0] - length / 2
        yellow = lights.state[li, frame] == LightState.YELLOW
        if along and abs(lat[0]) < 2.0 and sl[0] > 0.0 and (can_stop or not yellow):
            rows_lead.append(np.array([[sl[0], 0.0, 0.0]]))
            rows_lat.append(np.zeros(1))
            rows_half.append(np.full(1, np.inf))
    if not rows_lead:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    return np.concatenate(rows_lead), np.concatenate(rows_lat), np.concatenate(rows_half)


def _longitudinal(v, lead, in_way, v0, stop, s_path, v_cap, length, dt, c: IdmConfig):
    """(N, T) arc length of the SDV's centre at steps 1..T along the path for N candidates:
    the IDM to each v0 (N,) behind the leaders `in_way` (N, K) of `lead` (K, 3), moving at
    constant speed, with the speed capped by the curves; a comfortable stop where `stop`."""
    n = len(v0)
    s, out = np.zeros(n), np.zeros((n, PLAN_STEPS))
    v = np.full(n, max(float(v), 0.0))
    root = 2 * np.sqrt(c.accel * c.decel)
    for i in range(PLAN_STEPS):
        t = i * dt
        v_des = np.maximum(np.minimum(v0, np.interp(s, s_path, v_cap)), 0.1)
        a = c.accel * (1 - (v / v_des) ** 4)
        if lead.shape[0]:
            rear = lead[:, 0] + lead[:, 1] * t - lead[:, 2]  # (K,)
            gap = rear[None] - s[:, None] - length / 2  # (N, K)
            gap = np.where(in_way & (gap > -length), gap, np.inf)  # passed ones drop out
            k = np.argmin(gap, axis=1)
            g = gap[np.arange(n), k]
            has = np.isfinite(g)
            g = np.maximum(g, 0.1)
            dv = v - lead[k, 1]
            s_star = c.min_gap + np.maximum(0.0, v * c.headway + v * dv / root)
            a = a - np.where(has, c.accel * (s_star / np.where(has, g, 1.0)) ** 2, 0.0)
        a = np.where(stop, np.where(v > 0, -c.stop_decel, 0.0), a)
        a = np.clip(a, -c.max_brake, c.accel)
        v_next = np.maximum(0.0, v + a * dt)
        s = s + (v + v_next) / 2 * dt
        v = v_next
        out[:, i] = s
    return out


def _along(path, s_path, normal, s, d):
    """(..., 2) world points at arc lengths s (...) and lateral offsets d (...)."""
    x = np.interp(s, s_path, path[:, 0])
    y = np.interp(s, s_path, path[:, 1])
    nx = np.interp(s, s_path, normal[:, 0])
    ny = np.interp(s, s_path, normal[:, 1])
    return np.stack([x + d * nx, y + d * ny], -1)


def idm_planner(policy: str = "mincostcc") -> IdmPlanner:
    """The entry point `idm` (`--planner idm`)."""
    return IdmPlanner(policy)
