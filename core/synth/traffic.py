"""Lane-following traffic for the synthetic scenes: IDM car following, yielding at conflicts,
traffic lights and stop signs, all agents advanced together one 0.1 s step at a time.

Each moving agent drives along a fixed path (a lane sequence, optionally shifted sideways)
by arc length s. Who follows whom comes from shared lanes; who yields to whom from the
crossing and merging points of the lane graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.collision import boxes_overlap
from core.geometry import arc_length, curvature, headings, offset_polyline
from core.scene import AgentKind, LightState
from core.synth.roads import STEP, RoadNet

A_LAT_MAX = 3.0  # m/s^2, lateral acceleration that sets curve speeds
B_MAX = 8.0  # m/s^2, emergency braking
B_COMFORT = 4.0  # m/s^2, the hardest non-emergency braking


@dataclass
class Driver:
    """Car-following and gap-acceptance parameters (IDM and a critical gap)."""

    v0: float  # m/s desired speed
    headway: float  # s
    a_max: float  # m/s^2
    b_comf: float  # m/s^2
    s_min: float  # m jam distance
    gap_accept: float  # s, critical gap at conflicts

    @staticmethod
    def sample(rng: np.random.Generator, speed_limit: float, z: float | None = None) -> Driver:
        """A driver between cautious (z = 0) and assertive (z = 1)."""
        z = float(rng.uniform()) if z is None else z
        return Driver(
            v0=speed_limit * (0.8 + 0.35 * z) * rng.uniform(0.95, 1.05),
            headway=2.2 - 1.2 * z,
            a_max=1.2 + 1.3 * z,
            b_comf=1.6 + 1.4 * z,
            s_min=3.0 - 1.2 * z,
            gap_accept=3.5 - 2.3 * z,
        )

    @staticmethod
    def pedestrian(rng: np.random.Generator) -> Driver:
        return Driver(rng.uniform(1.0, 1.7), 1.0, 1.0, 1.5, 0.6, rng.uniform(1.5, 4.0))


@dataclass
class AgentSpec:
    """One moving agent: its path, body, driver and script."""

    kind: AgentKind
    length: float
    width: float
    lanes: list[int]  # lane sequence in the RoadNet
    driver: Driver
    s0: float = 0.0  # m along the path at its first frame
    v_init: float | None = None  # m/s, default driver.v0
    start_frame: int = 0  # appears at this frame (or later, when there is room)
    lateral: list[tuple[float, float, float, float]] = field(default_factory=list)
    # (s_from, s_to, offset m, ramp m): shift the path sideways (nudging)
    brake: tuple[int, float, float, int] | None = None  # (frame, decel, v_floor, hold frames)
    oscillate: tuple[float, float] | None = None  # (amplitude fraction, period s) of v0
    stop_sign: bool = False  # must stop at the end of its first junction-entry lane
    light: int = -1  # index into the light schedule of the lane it stops for


@dataclass
class Parked:
    """A parked or stopped object: a box that never moves."""

    kind: AgentKind
    x: float
    y: float
    yaw: float
    length: float
    width: float


def _bump(s: np.ndarray, s_from: float, s_to: float, offset: float, ramp: float) -> np.ndarray:
    up = np.clip((s - (s_from - ramp)) / ramp, 0, 1)
    down = np.clip(((s_to + ramp) - s) / ramp, 0, 1)
    w = np.minimum(up, down)
    return offset * w**3 * (10 - 15 * w + 6 * w**2)  # smootherstep: continuous curvature


def build_path(net: RoadNet, spec: AgentSpec) -> tuple[np.ndarray, dict[int, float]]:
    """(K, 2) path points every STEP metres and each lane's start arc length on it."""
    pts, starts, s = [], {}, 0.0
    for k, lane_id in enumerate(spec.lanes):
        lp = net.lanes[lane_id].pts
        if k:
            lp = lp[1:]
        starts[lane_id] = s
        pts.append(lp)
        s = float(arc_length(np.concatenate(pts))[-1])
    path = np.concatenate(pts)
    if spec.lateral:
        sl = arc_length(path)
        off = sum(_bump(sl, *lat) for lat in spec.lateral)
        path = offset_polyline(path, off)
    return path, starts


def _static_priority(net: RoadNet, la: int, lb: int) -> int:
    """+1 when the agent on lane `lb` has right of way over the one on `la`, -1 for the
    reverse, 0 when they negotiate (first come, first served)."""
    a, b = net.lanes[la], net.lanes[lb]
    if a.hidden or b.hidden:  # walkers: right of way on a crossing, none when jaywalking
        walker, sign = (a, -1) if a.hidden else (b, 1)
        return sign if walker.junction else 0
    if net.left_yields and a.arm >= 0 and b.arm >= 0 and (a.arm - b.arm) % 4 == 2:
        if a.turn == "left" and b.turn != "left":
            return 1
        if b.turn == "left" and a.turn != "left":
            return -1
    return 0


def _speed_limits(path: np.ndarray, b: float) -> np.ndarray:
    """(K,) m/s: the speed at each path point from which every later curve can still be
    taken at A_LAT_MAX while braking at `b` (a backward pass)."""
    kappa = np.maximum(curvature(path), 1e-4)
    # the highest curvature within a car length: sampling must not hide a peak
    pad = np.pad(kappa, 2, mode="edge")
    kappa = np.lib.stride_tricks.sliding_window_view(pad, 5).max(axis=1)
    vlim = np.sqrt(A_LAT_MAX / kappa)
    out = vlim.copy()
    for k in range(len(out) - 2, -1, -1):
        out[k] = min(out[k], np.sqrt(out[k + 1] ** 2 + 2 * b * STEP))
    return out


@dataclass
class Traffic:
    """The simulated tracks of the moving agents, index 0 is the SDV."""

    xy: np.ndarray  # (A, T, 2)
    yaw: np.ndarray  # (A, T)
    speed: np.ndarray  # (A, T)
    valid: np.ndarray  # (A, T)
    paths: list[np.ndarray]


def simulate(
    net: RoadNet,
    specs: list[AgentSpec],
    num_frames: int,
    dt: float,
    light_states: np.ndarray,  # (L, T) LightState
) -> Traffic:
    """Advance every agent in `specs` together; returns their tracks."""
    n = len(specs)
    paths, lane_starts = zip(*(build_path(net, sp) for sp in specs))
    path_s = [arc_length(p) for p in paths]
    plen = np.array([s[-1] for s in path_s])
    length = np.array([sp.length for sp in specs])
    width = np.array([sp.width for sp in specs])
    drv = specs
    v0 = np.array([d.driver.v0 for d in drv])
    th = np.array([d.driver.headway for d in drv])
    amax = np.array([d.driver.a_max for d in drv])
    bc = np.array([d.driver.b_comf for d in drv])
    smin = np.array([d.driver.s_min for d in drv])
    gacc = np.array([d.driver.gap_accept for d in drv])
    vlims = [_speed_limits(p, b) for p, b in zip(paths, bc)]
    vl_off = np.cumsum([0] + [len(v) for v in vlims])
    vl_flat = np.concatenate(vlims)
    vl_n = np.array([len(v) for v in vlims])

    # Following: j is i's leader while j is on a lane both paths use. In i's arc length j
    # is at s_j + off[i, j]; valid while j's s lies in [jlo, jhi].
    off = np.full((n, n), np.nan)
    jlo = np.zeros((n, n))
    jhi = np.zeros((n, n))
    lane_agents: dict[int, list[int]] = {}
    for i, ls in enumerate(lane_starts):
        for lane in ls:
            lane_agents.setdefault(lane, []).append(i)
    for lane, ags in lane_agents.items():
        ll = net.lanes[lane].length
        for i in ags:
            for j in ags:
                if i == j:
                    continue
                o = lane_starts[i][lane] - lane_starts[j][lane]
                lo, hi = lane_starts[j][lane], lane_starts[j][lane] + ll
                if np.isnan(off[i, j]):
                    off[i, j], jlo[i, j], jhi[i, j] = o, lo, hi
                elif abs(off[i, j] - o) < 1.0:
                    jlo[i, j], jhi[i, j] = min(jlo[i, j], lo), max(jhi[i, j], hi)
    # a leader that has just turned off is still alongside for a car length or so
    jhi += length[None, :] + 10.0
    rel = ~np.isnan(off)
    off = np.nan_to_num(off)

    # Conflicts: entries (i, j, zone centre on i, on j, zone half-lengths, static priority).
    ci, cj, cs_i, cs_j, hz_i, hz_j, prio = [], [], [], [], [], [], []

    def add(i, j, si, sj, hi_, hj_, p):
        ci.append(i), cj.append(j), cs_i.append(si), cs_j.append(sj)
        hz_i.append(hi_), hz_j.append(hj_), prio.append(p)

    for la, lb, sa, sb, sin in net.crossings():
        for i in lane_agents.get(la, []):
            for j in lane_agents.get(lb, []):
                if i == j or rel[i, j]:
                    continue
                sin_ = max(sin, 0.25)
                hi_ = min((width[i] / 2 + width[j] / 2 + 0.8) / sin_, 15.0)
                hj_ = min((width[i] / 2 + width[j] / 2 + 0.8) / sin_, 15.0)
                si, sj = lane_starts[i][la] + sa, lane_starts[j][lb] + sb
                p = _static_priority(net, la, lb)  # +1: j (on lb) goes first
                add(i, j, si, sj, hi_, hj_, p)
                add(j, i, sj, si, hj_, hi_, -p)
    for la, lb, succ, za, zb in net.merges():
        for i in lane_agents.get(la, []):
            for j in lane_agents.get(lb, []):
                if i == j or succ not in lane_starts[i] or succ not in lane_starts[j]:
                    continue
                mi, mj = lane_starts[i][succ], lane_starts[j][succ]
                add(i, j, mi - za / 2, mj - zb / 2, za / 2 + 1, zb / 2 + 1, 0)
                add(j, i, mj - zb / 2, mi - za / 2, zb / 2 + 1, za / 2 + 1, 0)
    ci, cj = np.array(ci, int), np.array(cj, int)
    cs_i, cs_j = np.array(cs_i), np.array(cs_j)
    hz_i, hz_j, prio = np.array(hz_i), np.array(hz_j), np.array(prio)

    # Signals and stop signs: each at the end of the agent's first lane that enters a junction.
    stop_s = np.full(n, np.nan)
    for i, sp in enumerate(specs):
        if sp.stop_sign or sp.light >= 0:
            for lane in sp.lanes:
                nxt = [s for s in net.lanes[lane].successors if net.lanes[s].junction]
                if nxt and not net.lanes[lane].junction:
                    stop_s[i] = lane_starts[i][lane] + net.lanes[lane].length
                    break
    light_idx = np.array([sp.light for sp in specs])
    has_sign = np.array([sp.stop_sign for sp in specs]) & ~np.isnan(stop_s)
    sign_wait = np.zeros(n)
    sign_done = ~has_sign

    s = np.array([sp.s0 for sp in specs], float)
    v = np.array([sp.driver.v0 if sp.v_init is None else sp.v_init for sp in specs], float)
    k0 = np.minimum(np.maximum(np.array([sp.s0 for sp in specs]), 0) / STEP, vl_n - 1).astype(int)
    v = np.minimum(v, vl_flat[vl_off[:-1] + k0])  # no one starts too fast for the curve ahead
    acc_prev = np.zeros(n)
    start = np.array([sp.start_frame for sp in specs])
    active = start <= 0
    done = np.zeros(n, bool)
    brake = [sp.brake for sp in specs]
    osc = [sp.oscillate for sp in specs]
    hl_sum = (length[:, None] + length[None, :]) / 2
    eye = np.eye(n, dtype=bool)
    ar = np.arange(n)

    s_hist = np.zeros((num_frames, n))
    v_hist = np.zeros((num_frames, n))
    valid = np.zeros((num_frames, n), bool)
    for t in range(num_frames):
        s_hist[t], v_hist[t], valid[t] = s, v, active
        if t == num_frames - 1:
            break
        # --- leaders on shared lanes
        pos = s[None, :] + off
        cand = rel & active[None, :] & (s[None, :] >= jlo) & (s[None, :] <= jhi)
        cand &= (pos > s[:, None]) & ~eye
        gap_m = np.where(cand, pos - s[:, None] - hl_sum, np.inf)
        jl = gap_m.argmin(axis=1)
        gap = gap_m[ar, jl]
        v_lead = np.where(np.isfinite(gap), v[jl], 0.0)
        # --- lights and stop signs: a standing obstacle at the stop line
        d_line = stop_s - s - length / 2
        stop_gap = np.full(n, np.inf)
        held = np.zeros(n, bool)
        lit = light_idx >= 0
        if lit.any():
            st = np.full(n, LightState.GREEN)
            st[lit] = light_states[light_idx[lit], t]
            must = (st == LightState.RED) & (d_line > -0.5)
            must |= (st == LightState.YELLOW) & (d_line > v**2 / (2 * 3.0))
            must &= lit
            stop_gap = np.where(must, d_line - 1.0, stop_gap)
            held |= must
        at_sign = ~sign_done & (d_line > -1.0)
        sign_wait = np.where(at_sign & (v < 0.3) & (d_line < 3.0), sign_wait + dt, sign_wait)
        sign_done |= sign_wait >= 1.0
        sign_done |= has_sign & (d_line <= -1.0)
        stop_gap = np.where(~sign_done, np.minimum(stop_gap, d_line - 0.5), stop_gap)
        held |= ~sign_done
        # --- conflicts
        if ci.size:
            di, dj = cs_i - s[ci], cs_j - s[cj]
            front_i = di - hz_i - length[ci] / 2
            front_j = dj - hz_j - length[cj] / 2
            j_clear = dj < -(hz_j + length[cj] / 2)
            i_in = front_i < 0.3
            t_j = np.maximum(front_j, 0) / np.maximum(v[cj], 0.5)
            t_i = np.maximum(front_i, 0) / np.maximum(v[ci], 0.5)
            dist_clear = di + hz_i + length[ci] / 2
            a_i = amax[ci]
            t_i_clear = (-v[ci] + np.sqrt(v[ci] ** 2 + 2 * a_i * np.maximum(dist_clear, 0))) / a_i
            committed_i = front_i < v[ci] ** 2 / (2 * B_COMFORT)
            committed_j = front_j < v[cj] ** 2 / (2 * B_COMFORT)
            j_first = (committed_j & ~committed_i) | (
                (committed_j == committed_i) & ((t_j < t_i) | ((t_j == t_i) & (cj < ci)))
            )
            j_prio = np.where(prio > 0, True, np.where(prio < 0, False, j_first & ~held[cj]))
            y = active[ci] & active[cj] & ~j_clear & ~i_in & j_prio
            y &= (t_j < t_i_clear + gacc[ci]) & (t_j < 10.0)
            y &= (prio > 0) | ~committed_i
            if y.any():
                np.minimum.at(stop_gap, ci[y], front_i[y] - 1.0)
        use_stop = stop_gap < gap
        gap = np.where(use_stop, stop_gap, gap)
        v_lead = np.where(use_stop, 0.0, v_lead)
        # --- IDM
        v0_t = v0.copy()
        for i, o in enumerate(osc):
            if o is not None:
                v0_t[i] = v0[i] * (1 - o[0] * (0.5 + 0.5 * np.sin(2 * np.pi * t * dt / o[1])))
        k = np.minimum(np.maximum(s, 0) / STEP, vl_n - 1).astype(int)
        v_des = np.maximum(np.minimum(v0_t, vl_flat[vl_off[:-1] + k]), 0.5)
        s_star = smin + np.maximum(0, v * th + v * (v - v_lead) / (2 * np.sqrt(amax * bc)))
        interact = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
        acc = amax * (1 - (v / v_des) ** 4 - interact)
        # curve speeds: never above the brake-able limit profile one step ahead
        k1 = np.minimum((np.maximum(s, 0) + v * dt) / STEP, vl_n - 1).astype(int)
        v_curve = vl_flat[vl_off[:-1] + k1]
        acc = np.minimum(acc, np.maximum((v_curve - v) / dt, -B_COMFORT))
        acc = np.clip(acc, -B_MAX, amax)
        acc = np.minimum(acc, acc_prev + 5.0 * dt)  # limited jerk when speeding up
        for i, b in enumerate(brake):
            if b is not None and b[0] <= t < b[0] + b[3]:
                if v[i] > b[2]:
                    acc[i] = min(acc[i], -b[1])
                else:
                    acc[i] = min(acc[i], 0.0)
        acc = np.where(active, acc, 0.0)
        v_new = np.where(active, np.maximum(v + acc * dt, 0.0), v)
        s = np.where(active, s + (v + v_new) / 2 * dt, s)
        acc_prev = np.where(active, (v_new - v) / dt, 0.0)
        v = v_new
        # --- agents leave at their path's end and enter when there is room
        leaving = active & (s > plen - length / 2 - 1.0)
        leaving[0] = False
        done |= leaving
        active &= ~leaving
        waiting = ~active & ~done & (start <= t + 1)
        if waiting.any():
            room = ~np.isfinite(gap) | (gap > v * th + smin + 4.0)
            # and no one just behind the entry point
            behind = rel & active[None, :] & (s[None, :] >= jlo) & (s[None, :] <= jhi)
            behind &= (pos <= s[:, None]) & ~eye
            back_gap = np.where(behind, s[:, None] - pos - hl_sum, np.inf).min(axis=1)
            room &= back_gap > 2.0 * v + 5.0
            if ci.size:
                close = active[cj] & ~j_clear & (t_j < 4.0) & (prio <= 0)
                blocked = np.zeros(n, bool)
                blocked[ci[close]] = True
                room &= ~blocked
            accepted: list[int] = []
            for i in np.flatnonzero(waiting & room):  # one at a time onto the same spot
                if all(
                    not rel[i, j] or abs(s[j] + off[i, j] - s[i]) > hl_sum[i, j] + 3.0
                    for j in accepted
                ):
                    accepted.append(i)
            active[accepted] = True

    xy = np.zeros((n, num_frames, 2))
    yaw = np.zeros((n, num_frames))
    for i in range(n):
        ps, p = path_s[i], paths[i]
        si = np.clip(s_hist[:, i], 0, ps[-1])
        xy[i, :, 0] = np.interp(si, ps, p[:, 0])
        xy[i, :, 1] = np.interp(si, ps, p[:, 1])
        h = np.unwrap(headings(p))
        yaw[i] = np.interp(si + 0.5, ps, h)
    return Traffic(xy=xy, yaw=yaw, speed=v_hist.T.copy(), valid=valid.T.copy(), paths=list(paths))


def colliding_agents(boxes: np.ndarray, valid: np.ndarray, keep: int = 0) -> list[int]:
    """Indices to drop so that no two valid boxes overlap at any frame; never drops `keep`.

    boxes: (A, T, 5); valid: (A, T). Greedy: drop the agent in the most overlaps (ties:
    the highest index) until none is left.
    """
    a = boxes.shape[0]
    r = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])  # (A, T) bounding circles
    # broad phase: only pairs whose swept extents (every valid centre, grown by the largest
    # circle) overlap can ever touch; parked objects far apart never get a per-frame check
    grow = np.where(valid, r, 0.0).max(1)[:, None]
    xy = boxes[..., :2]
    lo = np.where(valid[..., None], xy, np.inf).min(1) - grow  # (A, 2)
    hi = np.where(valid[..., None], xy, -np.inf).max(1) + grow
    cand = ((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None])).all(-1)
    pi, pj = np.nonzero(cand & np.triu(np.ones((a, a), bool), 1))
    d = np.linalg.norm(xy[pi] - xy[pj], axis=-1)  # (P, T)
    near = (d <= r[pi] + r[pj]) & valid[pi] & valid[pj]
    k, tt = np.nonzero(near)
    ii, jj = pi[k], pj[k]
    hit = boxes_overlap(boxes[ii, tt], boxes[jj, tt])
    pairs = {(int(i), int(j)) for i, j in zip(ii[hit], jj[hit])}
    dropped: list[int] = []
    while pairs:
        count: dict[int, int] = {}
        for i, j in pairs:
            for x in (i, j):
                if x != keep:
                    count[x] = count.get(x, 0) + 1
        worst = max(count, key=lambda x: (count[x], x))
        dropped.append(worst)
        pairs = {p for p in pairs if worst not in p}
    return dropped
