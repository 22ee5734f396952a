"""Synthetic scenes made to look like real logs: pure functions of (scene, rng), used by
training's domain randomisation (`TrainConfig.realism`).

Each transform answers one measured difference between the real samples and the
generated scenes (`benchmarks/real_vs_synth.py`, the model card's "Real against
synthetic inputs"):
- `time_warp`:     real SDVs drive at half the synthetic speed, in slow traffic.
- `tracker_noise`: real tracks jitter (moving vehicles' positions 3-5x, standing agents'
                   headings 40-100x the synthetic ones), and tracks start and end mid-scene.
- `clutter`:       a fifth of real tracks are other kinds (static cones and barriers,
                   unknown objects), and real scenes hold 3x the agents, most of them
                   standing off the road.
- `bystanders`:    real logs hold pedestrians standing or milling a few metres beside the
                   SDV's path (nuScenes 0061 seven within 8 m, 0916 ten), the synthetic
                   scenes none: everyone on foot there walks a crossing.
The SDV's own logged drive (the imitation target) is never noised: a transform changes
what the planner observes of the world, and time-warps the whole scene together.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core.geometry import wrap_angle
from core.scene import AgentKind, Scene, Tracks


@dataclass(frozen=True)
class RealismConfig:
    """How strongly each transform is drawn (each sample draws its own levels).

    warp_probability: of slowing the scene down by a factor from `warp_range`.
    noise_probability: of tracker noise; its position jitter's standard deviation (m) is
        drawn up to `position_noise`, the heading's (rad) up to `heading_noise` (standing
        agents get `standing_heading_factor` times more: a tracker cannot tell a parked
        car's heading from a few noisy points).
    dropout: the fraction of tracks that start late or end early.
    clutter_probability: of adding standing objects off the route: `clutter_max` at most,
        static / unknown kinds and standing pedestrians.
    bystander_probability: of adding groups of pedestrians who stand and sway beside the
        SDV's path and never cross it (`bystanders`): up to `bystander_groups` groups of one
        to four, `bystander_offset` (m) from the route's centreline, at least
        `bystander_gap` (m) from every logged road user's box at every frame. Off (0) in
        the default config, so `--realism` draws what it drew before.
    """

    warp_probability: float = 0.5
    warp_range: tuple[float, float] = (0.35, 0.9)
    noise_probability: float = 0.7
    position_noise: float = 0.06
    heading_noise: float = 0.01
    standing_heading_factor: float = 2.0
    dropout: float = 0.3
    clutter_probability: float = 0.6
    clutter_max: int = 60
    bystander_probability: float = 0.0
    bystander_groups: int = 6
    bystander_offset: tuple[float, float] = (2.0, 8.0)
    bystander_gap: float = 1.0

    def __post_init__(self):
        for name in ("warp", "noise", "clutter", "bystander"):
            p = getattr(self, f"{name}_probability")
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}_probability must be in [0, 1], not {p}")
        lo, hi = self.bystander_offset
        if not 0.0 < lo <= hi or self.bystander_gap < 0 or self.bystander_groups < 1:
            raise ValueError(
                f"bystanders: offset {self.bystander_offset} (0 < lo <= hi), gap "
                f"{self.bystander_gap} (>= 0) and groups {self.bystander_groups} (>= 1)"
            )


def _interp(a: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`a` (A, T, ...) sampled at fractional frames `t` (T',), linearly."""
    i0 = np.clip(np.floor(t).astype(int), 0, a.shape[1] - 1)
    i1 = np.clip(i0 + 1, 0, a.shape[1] - 1)
    w = (t - i0).reshape((1, -1) + (1,) * (a.ndim - 2))
    return a[:, i0] * (1 - w) + a[:, i1] * w


def _warp_tracks(tr: Tracks, t: np.ndarray, k: float) -> Tracks:
    if not tr.num_objects:
        return replace(
            tr,
            xy=np.zeros((0, len(t), 2)),
            yaw=np.zeros((0, len(t))),
            velocity=np.zeros((0, len(t), 2)),
            valid=np.zeros((0, len(t)), bool),
        )
    i0 = np.clip(np.floor(t).astype(int), 0, tr.num_frames - 1)
    i1 = np.clip(i0 + 1, 0, tr.num_frames - 1)
    valid = tr.valid[:, i0] & tr.valid[:, i1]
    yaw = wrap_angle(_interp(np.unwrap(tr.yaw, axis=1), t))
    xy = _interp(tr.xy, t)
    vel = _interp(tr.velocity, t) * k
    return replace(
        tr,
        xy=np.where(valid[..., None], xy, 0.0),
        yaw=np.where(valid, yaw, 0.0),
        velocity=np.where(valid[..., None], vel, 0.0),
        valid=valid,
    )


def time_warp(scene: Scene, k: float) -> Scene:
    """The scene played `k` times as fast (k < 1: slower), over as many frames as it had:
    frame j shows the original's time k j dt. Every road user moves along the same path in
    the same order, so a log without collisions stays without; speeds scale by k,
    accelerations by k^2, and the lights change k times as often."""
    if not 0 < k <= 1:
        raise ValueError(f"time_warp: k must be in (0, 1], not {k}")
    t = np.arange(scene.num_frames) * k
    lights = scene.lights
    if lights.state.shape[0]:
        lights = replace(lights, state=lights.state[:, np.round(t).astype(int)])
    return scene.replace(
        sdv=_warp_tracks(scene.sdv, t, k),
        agents=_warp_tracks(scene.agents, t, k),
        lights=lights,
    )


def _smooth_noise(rng: np.random.Generator, shape: tuple, sigma: float, corr: int = 3):
    """Noise of standard deviation `sigma` along axis 1, correlated over about `corr`
    frames (a tracker's error wanders; white noise would overstate the jitter)."""
    from scipy.ndimage import convolve1d

    n = rng.normal(0.0, 1.0, shape)
    if corr > 1 and shape[1] > corr:
        n = convolve1d(n, np.ones(corr) / np.sqrt(corr), axis=1, mode="constant")
    return n * sigma


def tracker_noise(
    scene: Scene, rng: np.random.Generator, cfg: RealismConfig, frames: int | None = None
) -> Scene:
    """Agents as a tracker reports them: positions and headings jittered (standing agents'
    headings more), velocities differentiated from the noisy positions, and a fraction of
    the tracks starting late or ending early (occlusion at the edge of the sensors' view)."""
    ag = scene.agents
    a, t = ag.valid.shape
    if not a:
        return scene
    pos_sigma = rng.uniform(0.0, cfg.position_noise)
    yaw_sigma = rng.uniform(0.0, cfg.heading_noise)
    standing = ag.speed < 0.3
    noise = _smooth_noise(rng, (a, t, 2), pos_sigma)
    xy = ag.xy + noise
    yaw_n = _smooth_noise(rng, (a, t), yaw_sigma)
    yaw = wrap_angle(ag.yaw + np.where(standing, cfg.standing_heading_factor, 1.0) * yaw_n)
    # the velocity differentiated from the noisy positions (the noise's derivative on top
    # of the true one, so a track's edges stay clean); a standing agent's stays near zero,
    # as trackers report it
    dv = np.gradient(noise, scene.dt, axis=1) if t > 1 else np.zeros_like(noise)
    vel = ag.velocity + np.where(standing[..., None], 0.1, 1.0) * dv
    valid = ag.valid.copy()
    drop = rng.uniform(size=a) < cfg.dropout
    for i in np.flatnonzero(drop):
        on = np.flatnonzero(valid[i])
        if len(on) < 20:
            continue
        cut = int(rng.integers(5, len(on) // 2))
        if rng.uniform() < 0.5:
            valid[i, on[:cut]] = False  # appears late
        else:
            valid[i, on[-cut:]] = False  # vanishes early
    return scene.replace(
        agents=replace(
            ag,
            xy=np.where(valid[..., None], xy, 0.0),
            yaw=np.where(valid, yaw, 0.0),
            velocity=np.where(valid[..., None], vel, 0.0),
            valid=valid,
        )
    )


# sizes (length, width, m) of the standing clutter, by kind
_CLUTTER = (
    (AgentKind.STATIC, (0.4, 0.6), (0.4, 0.6)),  # cones
    (AgentKind.STATIC, (0.8, 2.5), (0.3, 0.6)),  # barriers
    (AgentKind.UNKNOWN, (0.5, 3.0), (0.5, 2.0)),  # unclassified objects
    (AgentKind.PEDESTRIAN, (0.5, 0.8), (0.5, 0.8)),  # people standing at the roadside
    (AgentKind.VEHICLE, (4.0, 5.0), (1.8, 2.0)),  # parked cars, further out
)


def clutter(scene: Scene, rng: np.random.Generator, cfg: RealismConfig) -> Scene:
    """Standing objects of every kind added beside the SDV's route, never on it: at
    3.5-15 m from the route's centreline (cones and barriers nearer, parked cars further
    out) and from every logged road user's path, valid for the whole scene."""
    route = scene.route
    if len(route) < 2:
        return scene
    n = int(rng.integers(1, cfg.clutter_max + 1))
    seg = np.diff(route, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = rng.uniform(0.0, cum[-1], n)
    j = np.clip(np.searchsorted(cum, s) - 1, 0, len(seg) - 1)
    u = seg[j] / np.maximum(seg_len[j], 1e-9)[:, None]
    base = route[j] + u * (s - cum[j])[:, None]
    normal = np.stack([-u[:, 1], u[:, 0]], -1)
    kinds = rng.integers(0, len(_CLUTTER), n)
    lo = np.where(kinds == 4, 6.0, 3.5)
    off = rng.uniform(lo, 15.0) * rng.choice([-1.0, 1.0], n)
    xy = base + normal * off[:, None]
    heading = np.arctan2(u[:, 1], u[:, 0]) + rng.normal(0.0, 0.3, n)
    size = np.array([[rng.uniform(*_CLUTTER[k][1]), rng.uniform(*_CLUTTER[k][2])] for k in kinds])
    size[:, 0] = np.maximum(size[:, 0], size[:, 1])
    # keep off every logged road user's path (the SDV's included), boxes by their circles
    # with half a metre to spare
    pts = np.concatenate([tr.xy[tr.valid] for tr in (scene.sdv, scene.agents)])  # (P, 2)
    radius = np.concatenate(
        [
            np.broadcast_to(0.5 * np.hypot(*tr.size.T)[:, None], tr.valid.shape)[tr.valid]
            for tr in (scene.sdv, scene.agents)
        ]
    )
    own = 0.5 * np.hypot(size[:, 0], size[:, 1])
    gap = (np.linalg.norm(pts[None] - xy[:, None], axis=-1) - radius).min(1) - own  # (n,)
    keep = gap > 0.5
    if not keep.any():
        return scene
    xy, heading, kinds, size = xy[keep], heading[keep], kinds[keep], size[keep]
    m, t = len(xy), scene.num_frames
    return _with_agents(
        scene,
        np.array([_CLUTTER[k][0] for k in kinds]),
        np.broadcast_to(xy[:, None], (m, t, 2)).copy(),
        np.broadcast_to(wrap_angle(heading)[:, None], (m, t)).copy(),
        np.zeros((m, t, 2)),
        size,
    )


def _with_agents(scene: Scene, kind, xy, yaw, velocity, size) -> Scene:
    """`scene` with M agents added after its own, valid at every frame, new ids: kind (M,),
    xy (M, T, 2) m, yaw (M, T) rad, velocity (M, T, 2) m/s, size (M, 2) m."""
    ag = scene.agents
    m, t = len(kind), scene.num_frames
    start = int(ag.ids.max()) + 1 if ag.num_objects else 1
    return scene.replace(
        agents=Tracks(
            ids=np.concatenate([ag.ids, np.arange(start, start + m, dtype=np.int64)]),
            kind=np.concatenate([ag.kind, np.asarray(kind, ag.kind.dtype)]),
            xy=np.concatenate([ag.xy, xy]),
            yaw=np.concatenate([ag.yaw, yaw]),
            velocity=np.concatenate([ag.velocity, velocity]),
            size=np.concatenate([ag.size, np.round(size, 2)]),
            valid=np.concatenate([ag.valid, np.ones((m, t), bool)]),
        )
    )


def _box_distance(pts: np.ndarray, tracks: Tracks) -> np.ndarray:
    """(P,) m: each point's least distance to any of `tracks`' oriented boxes over all
    their valid frames (0 inside one)."""
    if not tracks.valid.any():
        return np.full(len(pts), np.inf)
    b = tracks.boxes()[tracks.valid]  # (B, 5)
    d = pts[:, None] - b[None, :, :2]  # (P, B, 2)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    u = np.abs(d[..., 0] * c + d[..., 1] * s) - b[:, 3] / 2
    v = np.abs(-d[..., 0] * s + d[..., 1] * c) - b[:, 4] / 2
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0)).min(1)


# how far a bystander sways about where it stands (m, a standard deviation drawn up to
# this, smoothed over about a second): the real samples' standing pedestrians move
# 0.03-0.16 m about their mean (median 0.1), at a median 0.03-0.11 m/s
SWAY_M = 0.15
SWAY_FRAMES = 10.0  # the smoothing's standard deviation, frames


def _sway(rng: np.random.Generator, shape: tuple) -> np.ndarray:
    """Slow wander of unit standard deviation along axis 1, clipped at 3."""
    from scipy.ndimage import gaussian_filter1d

    n = gaussian_filter1d(rng.normal(0.0, 1.0, shape), SWAY_FRAMES, axis=1, mode="nearest")
    n /= np.sqrt(1.0 / (2.0 * np.sqrt(np.pi) * SWAY_FRAMES))  # a Gaussian filter's gain
    return np.clip(n, -3.0, 3.0)


def bystanders(scene: Scene, rng: np.random.Generator, cfg: RealismConfig) -> Scene:
    """Groups of pedestrians standing beside the SDV's path and swaying where they stand,
    never crossing it: each group `cfg.bystander_offset` from the route's centreline, along
    the stretch the SDV drives in the log (10 m before it to 40 m beyond), one to four
    people within 1.5 m of each other. A person is kept only where the box distance from
    it (its sway included) to every logged road user, the SDV's log too, at every frame,
    and to the map's obstacles, is at least `cfg.bystander_gap`: the log drives past them
    as it drove before, so its future stays the label."""
    route = scene.route
    if len(route) < 2:
        return scene
    seg = np.diff(route, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    on = scene.sdv.xy[0][scene.sdv.valid[0]]
    near = np.linalg.norm(route[None] - on[[0, -1], None], axis=-1).argmin(1)
    s_lo, s_hi = max(cum[near[0]] - 10.0, 0.0), min(cum[near[1]] + 40.0, cum[-1])
    groups = int(rng.integers(1, cfg.bystander_groups + 1))
    s = rng.uniform(s_lo, max(s_hi, s_lo), groups)
    j = np.clip(np.searchsorted(cum, s) - 1, 0, len(seg) - 1)
    u = seg[j] / np.maximum(seg_len[j], 1e-9)[:, None]
    normal = np.stack([-u[:, 1], u[:, 0]], -1)
    off = rng.uniform(*cfg.bystander_offset, groups) * rng.choice([-1.0, 1.0], groups)
    anchor = route[j] + u * (s - cum[j])[:, None] + normal * off[:, None]
    members = rng.integers(1, 5, groups)
    xy0 = np.concatenate(
        [a + rng.uniform(-1.5, 1.5, (k, 2)) * (k > 1) for a, k in zip(anchor, members)]
    )
    size = rng.uniform(0.5, 0.8, (len(xy0), 2))
    size[:, 0] = np.maximum(size[:, 0], size[:, 1])
    sway = rng.uniform(0.02, SWAY_M, len(xy0))
    reach = 0.5 * np.hypot(*size.T) + 3.0 * sway  # the sway is clipped at 3 sigma
    gap = np.minimum(_box_distance(xy0, scene.sdv), _box_distance(xy0, scene.agents)) - reach
    obst = scene.map.obstacles
    if len(obst):
        to_obst = np.linalg.norm(xy0[:, None] - obst[None, :, :2], axis=-1)
        gap = np.minimum(gap, (to_obst - 0.5 * np.hypot(obst[:, 3], obst[:, 4])).min(1) - reach)
    keep = gap >= cfg.bystander_gap
    for i in range(len(xy0)):  # and 0.2 m apart from each other, greedily in order
        before = np.flatnonzero(keep[:i])
        apart = np.linalg.norm(xy0[before] - xy0[i], axis=1) - reach[before] - reach[i]
        keep[i] &= bool((apart >= 0.2).all())
    if not keep.any():
        return scene
    xy0, size, sway = xy0[keep], size[keep], sway[keep]
    m, t = len(xy0), scene.num_frames
    wander = _sway(rng, (m, t, 2)) * sway[:, None, None]
    xy = xy0[:, None] + wander
    vel = np.gradient(wander, scene.dt, axis=1) if t > 1 else np.zeros_like(wander)
    facing = rng.uniform(-np.pi, np.pi, m)[:, None] + 0.1 * _sway(rng, (m, t))
    return _with_agents(scene, np.full(m, AgentKind.PEDESTRIAN), xy, wrap_angle(facing), vel, size)


def realistic(scene: Scene, rng: np.random.Generator, cfg: RealismConfig) -> Scene:
    """`scene` with each transform drawn by its probability: warp, clutter, bystanders,
    then noise."""
    if rng.uniform() < cfg.warp_probability:
        scene = time_warp(scene, float(rng.uniform(*cfg.warp_range)))
    if rng.uniform() < cfg.clutter_probability:
        scene = clutter(scene, rng, cfg)
    if cfg.bystander_probability and rng.uniform() < cfg.bystander_probability:
        scene = bystanders(scene, rng, cfg)
    if rng.uniform() < cfg.noise_probability:
        scene = tracker_noise(scene, rng, cfg)
    return scene
