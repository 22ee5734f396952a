"""The synthetic scene families: road layout, agents and scripts from a seeded RNG.

Every family returns a `Layout`: the road net, the moving agents (the SDV first), parked
objects, and the light schedule. Geometry is built with the SDV driving towards +x or +y
from near the origin; `core.synth.generate` then moves the whole scene by a random rigid
transform.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.geometry import offset_polyline
from core.scene import AgentKind, LightState, PolylineKind
from core.synth.roads import LANE_WIDTH, STEP, RoadNet, bezier, integrate_curvature, line
from core.synth.traffic import AgentSpec, Driver, Parked

W = LANE_WIDTH


@dataclass
class Layout:
    net: RoadNet
    agents: list[AgentSpec]  # index 0 is the SDV
    parked: list[Parked] = field(default_factory=list)
    light_lanes: list[int] = field(
        default_factory=list
    )  # lanes with a light (their stop line at the end)
    light_states: np.ndarray | None = None  # (L, T) LightState


def _car(rng, kind=AgentKind.VEHICLE) -> tuple[float, float]:
    if kind == AgentKind.PEDESTRIAN:
        return rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.8)
    if kind == AgentKind.CYCLIST:
        return rng.uniform(1.6, 1.9), rng.uniform(0.6, 0.8)
    if rng.uniform() < 0.12:
        return rng.uniform(7.0, 11.0), rng.uniform(2.4, 2.6)  # truck or bus
    return rng.uniform(4.0, 5.2), rng.uniform(1.75, 2.05)


def _sdv(rng, lanes, speed_limit, s0, **kw) -> AgentSpec:
    z = rng.uniform()  # the logged driver's profile: 0 cautious .. 1 assertive
    drv = Driver.sample(rng, speed_limit, z)
    v = kw.pop("v_init", drv.v0 * rng.uniform(0.6, 1.0))
    return AgentSpec(AgentKind.VEHICLE, 4.9, 2.0, lanes, drv, s0=s0, v_init=v, **kw)


def _queue(rng, lanes, speed_limit, s_max, count, s_min=0.0, kind=AgentKind.VEHICLE, **kw):
    """Up to `count` agents spread back from arc length s_max along a lane sequence."""
    out, s = [], s_max
    for _ in range(count):
        length, width = _car(rng, kind)
        drv = Driver.sample(rng, speed_limit)
        v = drv.v0 * rng.uniform(0.5, 1.0)
        s -= length / 2
        if s < s_min:
            break
        out.append(AgentSpec(kind, length, width, list(lanes), drv, s0=s, v_init=v, **kw))
        s -= length / 2 + drv.s_min + v * drv.headway * rng.uniform(1.0, 2.5)
    return out


def _spawn_later(rng, lanes, speed_limit, frames, count, kind=AgentKind.VEHICLE, **kw):
    out = []
    for f in np.sort(rng.integers(1, frames - 40, size=count)):
        length, width = _car(rng, kind)
        drv = (
            Driver.sample(rng, speed_limit)
            if kind != AgentKind.PEDESTRIAN
            else Driver.pedestrian(rng)
        )
        out.append(
            AgentSpec(
                kind,
                length,
                width,
                list(lanes),
                drv,
                s0=length / 2,
                v_init=drv.v0 * 0.8,
                start_frame=int(f),
                **kw,
            )
        )
    return out


def _walkers(rng, net, a, b, frames, count, crossing: bool):
    """Pedestrians walking a->b, starting at random frames. They keep to one of two walking
    lines on their right, shared with those going the same way, so they queue, not overlap."""
    out = []
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    right = np.array([d[1], -d[0]]) / np.linalg.norm(d)
    for f in np.sort(rng.integers(0, max(frames - 60, 1), size=count)):
        slot = int(rng.integers(0, 2))
        key = (tuple(np.round(a, 2)), tuple(np.round(b, 2)), slot)
        if key not in net.walk_lanes:
            off = right * (0.5 + 0.9 * slot)
            net.walk_lanes[key] = net.add_lane(
                line(a + off, b + off), hidden=True, junction=crossing, width=1.0
            )
        length, width = _car(rng, AgentKind.PEDESTRIAN)
        drv = Driver.pedestrian(rng)
        out.append(
            AgentSpec(
                AgentKind.PEDESTRIAN,
                length,
                width,
                [net.walk_lanes[key]],
                drv,
                s0=0.4,
                v_init=drv.v0,
                start_frame=int(f),
            )
        )
    return out


# --- a 4-way intersection -------------------------------------------------------------

ARMS = 4  # arm k points along angle k * 90 deg: 0 east, 1 north, 2 west, 3 south


def _dir(k: int) -> np.ndarray:
    a = k * np.pi / 2
    return np.array([np.cos(a), np.sin(a)])


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def four_way(rng, arm_len: float, exit_len: float, stop: float = 12.0, crosswalks=True):
    """A 4-way, one lane each way. Returns the net and per-arm incoming / outgoing lane ids,
    the connectors {(arm_in, arm_out): lane} and the walking paths of the crossings."""
    net = RoadNet()
    inc, out = {}, {}
    for k in range(ARMS):
        u = _dir(k)
        # incoming travels -u on its right side; outgoing travels +u
        p_far = u * (stop + arm_len) + _right(-u) * W / 2
        p_stop = u * stop + _right(-u) * W / 2
        inc[k] = net.add_lane(line(p_far, p_stop))
        out[k] = net.add_lane(
            line(u * stop + _right(u) * W / 2, u * (stop + exit_len) + _right(u) * W / 2)
        )
        net.add_boundaries(inc[k])
        net.add_boundaries(out[k])
        net.add_stop_line(inc[k])
        for side in (1, -1):
            net.add_polyline(
                PolylineKind.ROAD_EDGE,
                line(u * stop + side * _right(u) * W, u * (stop + exit_len) + side * _right(u) * W),
            )
    conn = {}
    for a in range(ARMS):
        for b in range(ARMS):
            if a == b:
                continue
            turn = {2: "straight", 1: "right", 3: "left"}[(b - a) % 4]
            p0 = net.lanes[inc[a]].pts[-1]
            p1 = net.lanes[out[b]].pts[0]
            h0 = np.arctan2(-_dir(a)[1], -_dir(a)[0])
            h1 = np.arctan2(_dir(b)[1], _dir(b)[0])
            lane = net.add_lane(bezier(p0, h0, p1, h1), junction=True, turn=turn, arm=a)
            net.link(inc[a], lane)
            net.link(lane, out[b])
            conn[(a, b)] = lane
    box = stop - 1.0
    net.add_polyline(
        PolylineKind.INTERSECTION,
        np.array([[box, box], [-box, box], [-box, -box], [box, -box], [box, box]]),
    )
    walks = {}
    if crosswalks:
        for k in range(ARMS):
            u = _dir(k)
            c = u * (stop - 3.0)
            h = np.arctan2(u[1], u[0]) + np.pi / 2
            net.add_crosswalk(c, h, length=2 * W + 3.0)
            e = _right(u) * (W + 1.0)
            walks[k] = (c + e, c - e)
    return net, inc, out, conn, walks


def _intersection(rng, frames, signalised: bool) -> Layout:
    limit = rng.uniform(10.0, 14.0)
    approach = rng.uniform(35.0, 90.0)
    exit_len = max(limit * 1.15 * frames * 0.1, 150.0)
    net, inc, out, conn, walks = four_way(rng, arm_len=max(approach + 30, 120.0), exit_len=exit_len)
    net.left_yields = signalised
    sdv_arm = 3  # from the south, driving north
    sdv_exit = int(rng.choice([1, 0, 2], p=[0.5, 0.25, 0.25]))  # straight, right, left
    arm_len = net.lanes[inc[sdv_arm]].length
    lights = {}
    if signalised:
        g1, g2 = rng.uniform(8, 15), rng.uniform(8, 15)
        cycle = np.array([g1, 3.0, 1.5, g2, 3.0, 1.5])
        phase = rng.uniform(0, cycle.sum())
        t = (np.arange(frames) * 0.1 + phase) % cycle.sum()
        edges = np.cumsum(cycle)
        ph = np.searchsorted(edges, t, side="right")
        ns = np.select([ph == 0, ph == 1], [LightState.GREEN, LightState.YELLOW], LightState.RED)
        ew = np.select([ph == 3, ph == 4], [LightState.GREEN, LightState.YELLOW], LightState.RED)
        lights = {1: ns, 3: ns, 0: ew, 2: ew}
    light_idx = {k: i for i, k in enumerate(sorted(lights))}
    kw = lambda k: {"light": light_idx[k]} if signalised else {"stop_sign": True}  # noqa: E731
    sdv = _sdv(
        rng,
        [inc[sdv_arm], conn[(sdv_arm, sdv_exit)], out[sdv_exit]],
        limit,
        s0=arm_len - approach,
        **kw(sdv_arm),
    )
    agents = [sdv]
    density = rng.uniform(0.3, 1.0)
    for k in range(ARMS):
        for spec in _queue(
            rng,
            [inc[k]],
            limit,
            net.lanes[inc[k]].length - 2.0,
            int(rng.integers(0, 2 + 4 * density)),
            **kw(k),
        ):
            if k == sdv_arm and spec.s0 < sdv.s0 + 12:
                continue
            choices = [b for b in range(ARMS) if b != k]
            if k == 1 and sdv_exit == 2:  # oncoming traffic against the SDV's left turn
                b = 3 if rng.uniform() < 0.7 else int(rng.choice(choices))
            else:
                b = int(rng.choice(choices, p=[0.5 if (b - k) % 4 == 2 else 0.25 for b in choices]))
            spec.lanes = [inc[k], conn[(k, b)], out[b]]
            agents.append(spec)
        for spec in _spawn_later(
            rng, [inc[k]], limit, frames, int(rng.integers(0, 1 + 3 * density)), **kw(k)
        ):
            b = int(rng.choice([b for b in range(ARMS) if b != k]))
            spec.lanes = [inc[k], conn[(k, b)], out[b]]
            agents.append(spec)
    if not signalised:
        for k in (0, 2):  # cyclists on the cross street
            for spec in _spawn_later(
                rng,
                [inc[k]],
                5.0,
                frames,
                int(rng.integers(1, 3)),
                kind=AgentKind.CYCLIST,
                stop_sign=True,
            ):
                spec.lanes = [inc[k], conn[(k, (k + 2) % 4)], out[(k + 2) % 4]]
                spec.s0 = net.lanes[inc[k]].length - rng.uniform(20, 60)
                agents.append(spec)
    npeds = int(rng.integers(1 if not signalised else 0, 4 + 6 * density))
    for _ in range(npeds):
        k = int(rng.integers(0, ARMS))
        a, b = walks[k] if rng.uniform() < 0.5 else walks[k][::-1]
        agents += _walkers(rng, net, a, b, frames, 1, crossing=True)
    states = np.stack([lights[k] for k in sorted(lights)]).astype(np.int8) if lights else None
    return Layout(net, agents, light_lanes=[inc[k] for k in sorted(lights)], light_states=states)


def signalised_intersection(rng, frames):
    return _intersection(rng, frames, signalised=True)


def stop_intersection(rng, frames):
    return _intersection(rng, frames, signalised=False)


# --- straight and curved roads -----------------------------------------------------------


def _road(net: RoadNet, centre: np.ndarray, n_fwd: int, n_back: int):
    """Lanes along a road centre polyline: n_fwd in its direction (rightmost first) and
    n_back against it. Returns (forward lane ids, backward lane ids)."""
    fwd = [net.add_lane(offset_polyline(centre, -(k + 0.5) * W)) for k in range(n_fwd)]
    back = [net.add_lane(offset_polyline(centre, (k + 0.5) * W)[::-1]) for k in range(n_back)]
    for lane in fwd + back:
        net.add_boundaries(lane)
    net.add_road_edges(centre, n_back * W, n_fwd * W)
    return fwd, back


def _fill(rng, net, lane, limit, frames, density, keep_out=None, **kw):
    """Vehicles along one lane plus some entering later; `keep_out` = (s_lo, s_hi) left empty."""
    length = net.lanes[lane].length
    specs = _queue(rng, [lane], limit, length - 5.0, int(2 + 12 * density), **kw)
    if keep_out is not None:
        specs = [s for s in specs if not (keep_out[0] - 8 < s.s0 < keep_out[1] + 8)]
    specs += _spawn_later(rng, [lane], limit, frames, int(rng.integers(0, 1 + 3 * density)), **kw)
    return specs


def _straight_road(rng, frames, n_fwd, n_back, limit):
    length = max(limit * 1.2 * frames * 0.1 + 120.0, 260.0)
    net = RoadNet()
    fwd, back = _road(net, line([-60.0, 0.0], [length - 60.0, 0.0]), n_fwd, n_back)
    return net, fwd, back


def lead_vehicle_brakes(rng, frames):
    limit = rng.uniform(12.0, 17.0)
    n_fwd = int(rng.integers(2, 4))
    net, fwd, back = _straight_road(rng, frames, n_fwd, 2, limit)
    ego_lane = fwd[int(rng.integers(0, n_fwd))]
    sdv = _sdv(rng, [ego_lane], limit, s0=60.0)
    v = sdv.v_init
    gap = sdv.driver.s_min + v * sdv.driver.headway * rng.uniform(1.0, 1.8)
    ld = Driver.sample(rng, limit)
    lead = AgentSpec(
        AgentKind.VEHICLE,
        *_car(rng),
        [ego_lane],
        ld,
        s0=60.0 + gap + 5.0,
        v_init=v,
        brake=(
            int(rng.integers(25, 120)),
            rng.uniform(4.5, 7.5),
            rng.uniform(0.0, 4.0),
            int(rng.integers(15, 50)),
        ),
    )
    density = rng.uniform(0.2, 0.8)
    agents = [sdv, lead]
    for lane in fwd + back:
        keep = (40.0, 60.0 + gap + 40.0) if lane == ego_lane else None
        agents += _fill(rng, net, lane, limit, frames, density, keep_out=keep)
    return Layout(net, agents)


def cut_in(rng, frames):
    limit = rng.uniform(12.0, 17.0)
    length = max(limit * 1.2 * frames * 0.1 + 120.0, 260.0)
    x0 = rng.uniform(40.0, 90.0) + 60.0  # where the lane change starts
    span = rng.uniform(25.0, 40.0)
    net = RoadNet()
    centre = line([-60.0, 0.0], [length - 60.0, 0.0])
    ego_y, left_y = -0.5 * W, 0.5 * W  # two lanes in +x: ego right, left lane left
    e1 = net.add_lane(line([-60.0, ego_y], [x0 - 60.0 + span, ego_y]))
    e2 = net.add_lane(line([x0 - 60.0 + span, ego_y], [length - 60.0, ego_y]))
    l1 = net.add_lane(line([-60.0, left_y], [x0 - 60.0, left_y]))
    l2 = net.add_lane(line([x0 - 60.0, left_y], [length - 60.0, left_y]))
    cx = net.add_lane(bezier([x0 - 60.0, left_y], 0.0, [x0 - 60.0 + span, ego_y], 0.0))
    net.link(e1, e2), net.link(l1, l2), net.link(l1, cx), net.link(cx, e2)
    ob = [net.add_lane(line([length - 60.0, y], [-60.0, y])) for y in (1.5 * W, 2.5 * W)]
    for lane in (e1, e2, l1, l2, *ob):
        net.add_boundaries(lane)
    net.add_road_edges(offset_polyline(centre, W), 2 * W, 2 * W)
    sdv = _sdv(rng, [e1, e2], limit, s0=60.0)
    # the cutter reaches the lane change a little before the SDV would reach the merge
    lead_s = 60.0 + rng.uniform(3.0, 18.0)
    dcut = Driver.sample(rng, limit, z=rng.uniform(0.6, 1.0))
    cutter = AgentSpec(
        AgentKind.VEHICLE,
        *_car(rng),
        [l1, cx, e2],
        dcut,
        s0=lead_s,
        v_init=sdv.v_init * rng.uniform(1.0, 1.2),
    )
    density = rng.uniform(0.2, 0.7)
    agents = [sdv, cutter]
    agents += [a for a in _fill(rng, net, e1, limit, frames, density, keep_out=(40.0, 110.0))]
    for a in _fill(rng, net, l1, limit, frames, density, keep_out=(30.0, lead_s + 30)):
        a.lanes = [l1, l2]
        agents.append(a)
    for lane in ob:
        agents += _fill(rng, net, lane, limit, frames, density)
    return Layout(net, agents)


def parked_truck(rng, frames):
    limit = rng.uniform(9.0, 13.0)
    net, fwd, back = _straight_road(rng, frames, 1, 1, limit)
    lane = fwd[0]
    x_t = rng.uniform(60.0, 140.0)  # truck centre along the lane (s on the lane)
    lt, wt = rng.uniform(7.0, 11.0), 2.5
    occupy = rng.uniform(0.6, 1.3)  # how far the truck reaches into the lane from its right edge
    y_t = -W - wt / 2 + occupy
    p = net.lanes[lane].pts[0]
    truck = Parked(AgentKind.VEHICLE, p[0] + x_t, y_t, 0.0, lt, wt)
    for k in range(int(rng.integers(0, 3))):  # cones behind it
        net.obstacles.append((p[0] + x_t - lt / 2 - 2.0 - 1.5 * k, y_t + 0.4, 0.0, 0.4, 0.4))
    nudge = (x_t - lt / 2 - 6.0, x_t + lt / 2 + 4.0, occupy - 0.3 + rng.uniform(0.05, 0.2), 12.0)
    sdv = _sdv(rng, [lane], limit, s0=rng.uniform(10.0, max(x_t - 40.0, 11.0)), lateral=[nudge])
    density = rng.uniform(0.2, 0.8)
    agents = [sdv]
    for a in _fill(rng, net, lane, limit, frames, density, keep_out=(sdv.s0 - 15, sdv.s0 + 15)):
        if abs(a.s0 - x_t) > lt / 2 + 20:
            a.lateral = [nudge]
            agents.append(a)
    agents += _fill(rng, net, back[0], limit, frames, density)
    return Layout(net, agents, parked=[truck])


def crosswalk(rng, frames):
    limit = rng.uniform(9.0, 14.0)
    n = int(rng.integers(1, 3))
    net, fwd, back = _straight_road(rng, frames, n, n, limit)
    xc = rng.uniform(40.0, 110.0)  # crossing position relative to the SDV start
    sdv_s0 = 30.0
    x_cross = net.lanes[fwd[0]].pts[0][0] + sdv_s0 + xc
    half = n * W + 1.5
    net.add_crosswalk([x_cross, 0.0], np.pi / 2, length=2 * half, width=3.5)
    sdv = _sdv(rng, [fwd[int(rng.integers(0, n))]], limit, s0=sdv_s0)
    density = rng.uniform(0.2, 0.9)
    agents = [sdv]
    for lane in fwd + back:
        agents += _fill(
            rng,
            net,
            lane,
            limit,
            frames,
            density,
            keep_out=(sdv_s0 - 15, sdv_s0 + 15) if lane == sdv.lanes[0] else None,
        )
    for _ in range(int(rng.integers(2, 10))):
        a, b = np.array([x_cross, -half]), np.array([x_cross, half])
        if rng.uniform() < 0.5:
            a, b = b, a
        agents += _walkers(rng, net, a, b, frames, 1, crossing=True)
    for _ in range(int(rng.integers(0, 3))):  # jaywalkers away from the crossing
        xj = x_cross + rng.choice([-1, 1]) * rng.uniform(25.0, 60.0)
        a, b = np.array([xj, -half]), np.array([xj + rng.uniform(-6, 6), half])
        if rng.uniform() < 0.5:
            a, b = b, a
        agents += _walkers(rng, net, a, b, frames, 1, crossing=False)
    return Layout(net, agents)


def stop_and_go(rng, frames):
    limit = rng.uniform(8.0, 13.0)
    net, fwd, back = _straight_road(rng, frames, 2, 1, limit)
    ego = fwd[int(rng.integers(0, 2))]
    agents = []
    for lane in fwd:
        specs = _queue(rng, [lane], limit, net.lanes[lane].length * 0.6, 30)
        for sp in specs:
            sp.driver.headway = rng.uniform(0.9, 1.6)
            sp.v_init = sp.v_init * 0.4
        if specs:
            specs[0].oscillate = (rng.uniform(0.7, 0.95), rng.uniform(7.0, 14.0))
        if lane == ego:
            # the SDV takes the place of a vehicle in the middle of the queue
            pick = min(len(specs) - 1, int(rng.integers(3, 8)))
            old = specs.pop(pick)
            sdv = _sdv(rng, [lane], limit, s0=old.s0, v_init=old.v_init)
            sdv.driver.headway = min(sdv.driver.headway, 1.8)
            agents.insert(0, sdv)
        agents += specs
    agents += _fill(rng, net, back[0], limit, frames, rng.uniform(0.3, 0.9))
    return Layout(net, agents)


def curved_road(rng, frames):
    limit = rng.uniform(11.0, 16.0)
    total = max(limit * 1.2 * frames * 0.1 + 120.0, 280.0)
    n = int(total)
    kappa = np.zeros(n)
    s = int(rng.uniform(30, 70))
    sign = rng.choice([-1.0, 1.0])
    while s < n:
        r = rng.uniform(60.0, 200.0)
        seg = int(min(rng.uniform(0.3, 1.4) * r, n - s))
        kappa[s : s + seg] = sign / r
        s += seg + int(rng.uniform(10, 50))
        sign = -sign
    kappa = np.convolve(kappa, np.ones(15) / 15, mode="same")  # easements
    centre = integrate_curvature([-60.0, 0.0], 0.0, kappa)
    net = RoadNet()
    fwd, back = _road(net, centre, 1, 1)
    sdv = _sdv(rng, [fwd[0]], limit, s0=60.0)
    parked = []
    for lane in (fwd[0], back[0]):
        pts = net.lanes[lane].pts
        k = rng.uniform(5, 20)  # arc length (m, = index) of the next free kerb space
        while k < len(pts) - 20:
            if rng.uniform() < 0.6:
                length, width = _car(rng)
                c_i = int(k + length / 2)
                d = pts[c_i + 1] - pts[c_i]
                h = float(np.arctan2(d[1], d[0]))
                nrm = np.array([d[1], -d[0]]) / np.linalg.norm(d)  # right of the lane
                c = pts[c_i] + nrm * (W / 2 + width / 2 + rng.uniform(0.3, 0.6))
                parked.append(Parked(AgentKind.VEHICLE, c[0], c[1], h, length, width))
                k += length + rng.uniform(1.5, 4.0)
            else:
                k += rng.uniform(5.0, 30.0)
    density = rng.uniform(0.2, 0.8)
    agents = [sdv]
    agents += _fill(rng, net, fwd[0], limit, frames, density, keep_out=(45.0, 75.0))
    agents += _fill(rng, net, back[0], limit, frames, density)
    net.add_road_edges(centre, W + 2.8, W + 2.8)
    return Layout(net, agents, parked=parked)


def parking_lot(rng, frames):
    """Aisles between rows of cars parked nose-in or nose-out, as nuScenes 0916: no lane
    boundary or road edge; the SDV's aisle runs straight or turns 90 degrees into the next;
    slow two-way traffic; people walking across the aisle and along its edges."""
    limit = rng.uniform(3.5, 7.0)
    aisle = rng.uniform(6.4, 7.6)  # m between the two rows' car ends
    total = max(limit * 1.2 * frames * 0.1 + 120.0, 200.0)
    n = int(total / STEP)
    kappa = np.zeros(n)
    first = int(rng.uniform(50.0, 110.0) / STEP)  # the turn, 20-80 m ahead of the SDV's start
    turn = rng.choice([-1.0, 0.0, 1.0], p=[0.35, 0.3, 0.35])  # right, straight on, left
    radius = rng.uniform(8.0, 11.0)
    arc = int(np.pi / 2 * radius / STEP)
    kappa[first : first + arc] = turn / radius
    centre = integrate_curvature([-60.0, 0.0], 0.0, kappa)
    heading = np.unwrap(np.arctan2(*np.gradient(centre, axis=0).T[::-1]))
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)  # left of the aisle
    lane_y = aisle / 2 - 2.1  # two cars pass each other in the aisle's middle
    net = RoadNet()
    fwd = net.add_lane(offset_polyline(centre, -lane_y), width=aisle / 2)
    back = net.add_lane(offset_polyline(centre, lane_y)[::-1], width=aisle / 2)
    sdv = _sdv(rng, [fwd], limit, s0=rng.uniform(20.0, 40.0))
    # the rows, where the aisle is straight and the SDV may drive by in the scene
    s_lo, s_hi = sdv.s0 - 30.0, sdv.s0 + limit * 1.2 * frames * 0.1 + 40.0
    corner = (first * STEP - aisle / 2 - 6.0, (first + arc) * STEP + aisle / 2 + 6.0)
    parked = []
    stall = rng.uniform(2.5, 2.9)
    for side in (-1.0, 1.0):
        occupancy = rng.uniform(0.35, 0.9)
        s = max(s_lo, 0.0) + rng.uniform(0.0, stall)
        while s < min(s_hi, (n - 1) * STEP):
            if turn and corner[0] < s < corner[1]:
                s = corner[1]
                continue
            if rng.uniform() < 0.04:  # a gap where a cross aisle or a footpath meets this one
                s += rng.uniform(6.0, 9.0)
                continue
            if rng.uniform() < occupancy:
                i = int(round(s / STEP))
                length_c, width_c = rng.uniform(4.0, 5.2), rng.uniform(1.75, 2.0)
                c = centre[i] + normal[i] * side * (
                    aisle / 2 + rng.uniform(0.3, 0.9) + length_c / 2
                )
                yaw = heading[i] + side * np.pi / 2 + (np.pi if rng.uniform() < 0.3 else 0.0)
                yaw += rng.normal(0.0, 0.04)
                parked.append(Parked(AgentKind.VEHICLE, c[0], c[1], yaw, length_c, width_c))
            s += stall
    density = rng.uniform(0.1, 0.5)
    agents = [sdv]
    agents += _fill(rng, net, fwd, limit, frames, density, keep_out=(sdv.s0 - 15, sdv.s0 + 15))
    agents += _fill(rng, net, back, limit, frames, density)
    edge = aisle / 2 - 0.45

    def straight_s(lo: float, hi: float) -> float:  # an arc length off the turn
        for _ in range(20):
            s = rng.uniform(lo, hi)
            if not (turn and corner[0] - 5.0 < s < corner[1] + 5.0):
                return s
        return lo

    for _ in range(int(rng.integers(3, 12))):  # across the aisle, between two parked cars
        i = int(straight_s(sdv.s0 + 10.0, min(s_hi, (n - 1) * STEP)) / STEP)
        a, b = centre[i] - normal[i] * edge, centre[i] + normal[i] * edge
        b = b + rng.uniform(-3.0, 3.0) * np.array([np.cos(heading[i]), np.sin(heading[i])])
        if rng.uniform() < 0.5:
            a, b = b, a
        agents += _walkers(rng, net, a, b, frames, 1, crossing=False)
    for _ in range(int(rng.integers(1, 5))):  # along its edges, alone or in groups
        sa = straight_s(max(s_lo, 0.0), s_hi)
        ia = int(sa / STEP)
        ib = min(ia + int(rng.uniform(20.0, 50.0) / STEP), n - 1)
        if turn and ia < corner[1] / STEP and ib > corner[0] / STEP:  # stop before the turn
            ib = max(ia + 1, int(corner[0] / STEP))
        side = rng.choice([-1.0, 1.0])
        a, b = centre[ia] + normal[ia] * side * edge, centre[ib] + normal[ib] * side * edge
        if rng.uniform() < 0.5:
            a, b = b, a
        agents += _walkers(rng, net, a, b, frames, int(rng.integers(1, 4)), crossing=False)
    return Layout(net, agents, parked=parked)


FAMILIES: dict[str, Callable[[np.random.Generator, int], Layout]] = {
    "signalised_intersection": signalised_intersection,
    "stop_intersection": stop_intersection,
    "lead_vehicle_brakes": lead_vehicle_brakes,
    "cut_in": cut_in,
    "parked_truck": parked_truck,
    "crosswalk": crosswalk,
    "stop_and_go": stop_and_go,
    "curved_road": curved_road,
}
"""Family name -> layout builder, in the order `synth:SEED` cycles through them."""

EXTRA_FAMILIES: dict[str, Callable[[np.random.Generator, int], Layout]] = {
    "parking_lot": parking_lot,
}
"""Families outside the cycle (`synth:SEED?family=NAME` only), so that every `synth:SEED`
stays the scene it was when they were added."""

DESCRIPTIONS: dict[str, str] = {
    "signalised_intersection": "4-way with light cycles; the SDV goes straight or turns, oncoming traffic on left turns",
    "stop_intersection": "all-way stop with cyclists and pedestrians crossing; the SDV must yield",
    "lead_vehicle_brakes": "multi-lane arterial where the vehicle ahead brakes hard",
    "cut_in": "a vehicle merges into the SDV's lane close ahead",
    "parked_truck": "a parked, unloading truck partly in the SDV's lane that it nudges around",
    "crosswalk": "mid-block crosswalk with pedestrians; some jaywalk",
    "stop_and_go": "dense stop-and-go traffic",
    "curved_road": "curved road with cars parked on the shoulder",
    "parking_lot": "an aisle between rows of parked cars, no lane markings; people walking across",
}
