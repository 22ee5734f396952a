"""Closed-loop metrics (Sec. 4): one contract for all, a registry by name, rates per 1,000 miles.

Every metric is `fn(run) -> MetricResult(events, value)`. An event counts once per episode
(a run of one scene): each event metric reports at most its first occurrence, with the
frames it spans and the agent involved, so the front ends can jump to it.

Definitions (thresholds are the module constants):
- estimated_contacts: the SDV's box within 5 cm of an agent's box (1 cm of a static
  obstacle). Contacts from behind are not the planner's (a log-replayed agent running
  into a slower or stopped SDV) and are not counted: decided once per agent, from the
  geometry at its first contact frame (the overlap's centre in the SDV's rear quarter, and
  the agent closing in along the SDV's heading); every later frame with that agent goes
  with it, so an agent that drives on through the SDV is not counted later either.
- close_calls: the agent ahead in the SDV's path (centre ahead of the SDV's front, lateral
  overlap of the two widths) at a time-to-collision < 1.5 s or a time headway < 1 s (the
  SDV faster than 2 m/s), without a contact.
- discomfort_brakes: SDV deceleration beyond 4 m/s^2.
- passiveness: slower than the log by >= 5 m/s while behind the logged position.
- aggressiveness: faster than the log by >= 5 m/s while ahead of the logged position.
- red_light_violations: the SDV's front crossing the stop line of a light that is red at
  that frame, heading along the lane the light controls (within 45 degrees), within 2.5 m
  of its centre (`core.rules`); creeping over the line on red counts as well. Yellow does
  not: entering on yellow is lawful where a stop is no longer possible.
- progress (value): distance along the logged path reached, as a fraction of the log's
  over the same frames; not capped (the path continues straight past its logged end), so
  a planner faster than the log reads above 1.
- sdv_min_ade_3s / agent_min_ade_3s (values): min over plans (modes) of the average
  displacement over the next 3 s against the log, averaged over frames (and agents).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.collision import boxes_overlap
from core.scene import AgentKind, Tracks
from core.sim import Run

CONTACT_AGENT_M = 0.05
CONTACT_STATIC_M = 0.01
TTC_S = 1.5
HEADWAY_S = 1.0
HEADWAY_MIN_SPEED = 2.0  # m/s
DISCOMFORT_DECEL = 4.0  # m/s^2
SPEED_GAP = 5.0  # m/s, passive / aggressive
METERS_PER_MILE = 1609.344


@dataclass(frozen=True)
class Event:
    """One metric event of a run: its kind, scene frames [start, end], the agent id (-1: none)."""

    kind: str
    start: int
    end: int
    agent: int
    severity: str  # "error", "warning", "info"
    value: float


@dataclass(frozen=True)
class MetricResult:
    events: tuple[Event, ...] = ()
    value: float | None = None  # a scalar for value metrics
    valid: bool = True


def _episode(
    kind: str,
    mask: np.ndarray,
    frames: np.ndarray,
    agent: np.ndarray,
    value: np.ndarray,
    severity: str,
) -> tuple[Event, ...]:
    """The first contiguous stretch where `mask` (F,) holds, as one event."""
    if not mask.any():
        return ()
    i = int(np.argmax(mask))
    j = i
    while j + 1 < len(mask) and mask[j + 1]:
        j += 1
    return (Event(kind, int(frames[i]), int(frames[j]), int(agent[i]), severity, float(value[i])),)


def _sdv_boxes(run: Run, margin: float = 0.0) -> np.ndarray:
    size = run.scene.sdv.size[0] + 2 * margin
    f = len(run.frames)
    return np.concatenate([run.sdv[:, :3], np.broadcast_to(size, (f, 2))], -1)  # (F, 5)


def _local(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """Agents' centres in the SDV's frame per frame: (A, F) x, y."""
    d = run.agents_xy - run.sdv[None, :, :2]
    c, s = np.cos(run.sdv[:, 2]), np.sin(run.sdv[:, 2])
    return c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]


def agent_velocity(run: Run) -> np.ndarray:
    """(A, F, 2) m/s the agents' velocities in the run, from their own observed frames only
    (`core.kinematics.track_velocity`): an agent's first and last observed frames get a
    one-sided difference, a one-frame track its logged velocity; never a difference with
    the (0, 0) stored where it is not observed."""
    from core.kinematics import track_velocity

    logged = run.scene.agents.velocity[:, run.frames]
    return track_velocity(run.agents_xy, run.agents_valid, run.scene.dt, logged)


REAR_QUARTER = 0.25  # of the SDV's length from its rear: where a contact from behind lands


def _from_behind(
    run: Run, a: int, i: int, sdv_box: np.ndarray, agent_box: np.ndarray, vel: np.ndarray
) -> bool:
    """Whether agent a's contact at run frame index i comes from behind: the centre of the
    boxes' overlap lies in the SDV's rear quarter and the agent moves faster than the SDV
    along the SDV's heading (it runs into the SDV, not the SDV into it); `vel` (A, F, 2)
    the agents' velocities (`agent_velocity`)."""
    from shapely.geometry import Polygon

    from core.collision import box_corners

    inter = Polygon(box_corners(sdv_box)).intersection(Polygon(box_corners(agent_box)))
    c = np.array(inter.centroid.coords[0]) if not inter.is_empty else agent_box[:2]
    h = run.sdv[i, 2]
    d = c - run.sdv[i, :2]
    lx = d[0] * np.cos(h) + d[1] * np.sin(h)
    length = run.scene.sdv.size[0, 0]
    if lx > -length / 2 + REAR_QUARTER * length:
        return False
    v_long = vel[a, i, 0] * np.cos(h) + vel[a, i, 1] * np.sin(h)
    return bool(v_long > run.sdv[i, 3])


def estimated_contacts(run: Run) -> MetricResult:
    ag = run.scene.agents
    a, f = run.agents_xy.shape[:2]
    static = ag.kind == AgentKind.STATIC
    margin = np.where(static, CONTACT_STATIC_M, CONTACT_AGENT_M)  # (A,)
    boxes = np.concatenate(
        [run.agents_xy, run.agents_yaw[..., None], np.broadcast_to(ag.size[:, None], (a, f, 2))], -1
    )
    sdv = _sdv_boxes(run)
    grown = np.broadcast_to(sdv[None], (a, f, 5)).copy()
    grown[..., 3:] += 2 * margin[:, None, None]
    hit = boxes_overlap(grown, boxes) & run.agents_valid  # (A, F)
    struck = np.flatnonzero(hit.any(1))
    vel = agent_velocity(run) if len(struck) else None  # once, for every agent struck
    for k in struck:  # struck from behind: not the planner's
        i = int(np.argmax(hit[k]))
        if _from_behind(run, int(k), i, grown[k, i], boxes[k, i], vel):
            hit[k] = False
    obs = run.scene.map.obstacles
    hit_obs = np.zeros(f, bool)
    if len(obs):
        g = sdv.copy()
        g[:, 3:] += 2 * CONTACT_STATIC_M
        hit_obs = boxes_overlap(g[:, None], obs[None]).any(1)
    any_hit = hit.any(0) | hit_obs
    who = np.where(hit.any(0), ag.ids[np.argmax(hit, 0)] if a else -1, -1)
    return MetricResult(
        _episode("estimated_contacts", any_hit, run.frames, who, any_hit.astype(float), "error")
    )


def _lead(run: Run):
    """Per frame: the agent ahead in the SDV's path, its gap (m) and closing speed (m/s)."""
    ag = run.scene.agents
    a, f = run.agents_xy.shape[:2]
    lx, ly = _local(run)
    L, W = run.scene.sdv.size[0]
    in_path = run.agents_valid & (lx > L / 2) & (np.abs(ly) < (W + ag.size[:, 1:2]) / 2 + 0.2)
    gap = np.where(in_path, lx - L / 2 - ag.size[:, 0:1] / 2, np.inf)  # (A, F)
    vel = agent_velocity(run)
    v_long = vel[..., 0] * np.cos(run.sdv[:, 2]) + vel[..., 1] * np.sin(run.sdv[:, 2])  # (A, F)
    lead = np.argmin(gap, 0) if a else np.zeros(f, int)
    g = gap[lead, np.arange(f)] if a else np.full(f, np.inf)
    closing = run.sdv[:, 3] - (v_long[lead, np.arange(f)] if a else 0.0)
    ids = np.where(np.isfinite(g), ag.ids[lead] if a else -1, -1)
    return g, closing, ids


def close_calls(run: Run) -> MetricResult:
    g, closing, ids = _lead(run)
    v = run.sdv[:, 3]
    ttc = np.where(
        (closing > 0) & np.isfinite(g), np.maximum(g, 0) / np.maximum(closing, 1e-6), np.inf
    )
    thw = np.where(
        (v > HEADWAY_MIN_SPEED) & np.isfinite(g), np.maximum(g, 0) / np.maximum(v, 1e-6), np.inf
    )
    contact = np.zeros(len(g), bool)
    for e in estimated_contacts(run).events:
        contact[(run.frames >= e.start) & (run.frames <= e.end)] = True
    mask = ((ttc < TTC_S) | (thw < HEADWAY_S)) & ~contact
    return MetricResult(
        _episode("close_calls", mask, run.frames, ids, np.minimum(ttc, thw), "warning")
    )


def discomfort_brakes(run: Run) -> MetricResult:
    a = run.sdv[:, 4]
    none = np.full(len(a), -1)
    return MetricResult(
        _episode("discomfort_brakes", a < -DISCOMFORT_DECEL, run.frames, none, a, "warning")
    )


def along_log(tracks: Tracks, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where points are along the SDV's logged path: (P,) arc length (m) of each of `xy`
    (P, 2) projected onto the logged polyline (its nearest segment), and (T,) the log's own
    arc length at each of its frames. The path goes on straight for a kilometre past its
    logged end, so a point ahead of the log's end still measures its distance."""
    log = tracks.xy[0]
    step = log[-1] - log[-2] if len(log) >= 2 else np.zeros(2)
    n = np.linalg.norm(step)
    yaw = tracks.yaw[0, -1]
    ahead = step / n if n > 1e-6 else np.array([np.cos(yaw), np.sin(yaw)])
    log = np.concatenate([log, log[-1:] + 1000.0 * ahead[None]])
    seg = np.linalg.norm(np.diff(log, axis=0), axis=-1)
    s_log_all = np.concatenate([[0.0], np.cumsum(seg)])
    p = np.asarray(xy, float)
    a, b = log[:-1], log[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / denom[None], 0, 1)  # (P, S)
    proj = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(p[:, None] - proj, axis=-1)
    k = d.argmin(1)
    return s_log_all[k] + t[np.arange(len(p)), k] * seg[k], s_log_all[:-1]


def _progress_vs_log(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """SDV arc length along the logged path (`along_log`): simulated (F,) and logged (F,)."""
    s_sim, s_log = along_log(run.scene.sdv, run.sdv[:, :2])
    return s_sim, s_log[run.frames]


def _speed_vs_log(run: Run, kind: str, sign: int) -> MetricResult:
    s_sim, s_log = _progress_vs_log(run)
    dv = run.sdv[:, 3] - run.scene.sdv.speed[0, run.frames]
    if sign < 0:
        mask = (dv <= -SPEED_GAP) & (s_sim < s_log)
    else:
        mask = (dv >= SPEED_GAP) & (s_sim > s_log)
    return MetricResult(_episode(kind, mask, run.frames, np.full(len(dv), -1), dv, "info"))


def passiveness(run: Run) -> MetricResult:
    return _speed_vs_log(run, "passiveness", -1)


def aggressiveness(run: Run) -> MetricResult:
    return _speed_vs_log(run, "aggressiveness", +1)


def red_light_violations(run: Run) -> MetricResult:
    """The first frame the SDV's front crosses a red light's stop line (the module's
    definition); the event's value is the SDV's speed then (m/s)."""
    from core.rules import ALONG_RAD, crossings, stop_lines
    from core.scene import LightState

    lines = stop_lines(run.scene)
    yaw = run.sdv[:, 2]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    front = run.sdv[:, :2] + run.scene.sdv.size[0, 0] / 2 * heading
    k, j = crossings(lines, front)
    at = k + 1  # the run's frame index where the front is on or past the line
    red = run.scene.lights.state[lines.rows[j], run.frames[at]] == LightState.RED
    along = (heading[at] * lines.directions[j]).sum(-1) > np.cos(ALONG_RAD)
    mask = np.zeros(len(run.frames), bool)
    mask[at[red & along]] = True
    none = np.full(len(mask), -1)
    return MetricResult(
        _episode("red_light_violations", mask, run.frames, none, run.sdv[:, 3], "error")
    )


def progress(run: Run) -> MetricResult:
    s_sim, s_log = _progress_vs_log(run)
    done = s_log[-1] - s_log[0]
    return MetricResult(value=float((s_sim[-1] - s_sim[0]) / done) if done > 1.0 else 1.0)


def _min_ade(run: Run, sdv: bool) -> MetricResult:
    sc, h = run.scene, 30
    vals = []
    for p in run.predictions:
        f = p.frame
        if f + h >= sc.num_frames:
            continue
        if sdv:
            gt = sc.sdv.xy[0, f + 1 : f + 1 + h]
            vals.append(np.linalg.norm(p.plans_xy[:, :h] - gt, axis=-1).mean(-1).min())
        else:
            idx = np.searchsorted(sc.agents.ids, p.agent_ids, sorter=np.argsort(sc.agents.ids))
            idx = np.argsort(sc.agents.ids)[idx]
            ok = sc.agents.valid[idx, f + 1 : f + 1 + h].all(1)
            if ok.any():
                gt = sc.agents.xy[idx[ok], f + 1 : f + 1 + h]  # (A, h, 2)
                d = np.linalg.norm(p.agent_xy[ok][:, :, :h] - gt[:, None], axis=-1).mean(-1).min(-1)
                vals.extend(d.tolist())
    return MetricResult(value=float(np.mean(vals)) if vals else None, valid=bool(vals))


def sdv_min_ade_3s(run: Run) -> MetricResult:
    return _min_ade(run, sdv=True)


def agent_min_ade_3s(run: Run) -> MetricResult:
    return _min_ade(run, sdv=False)


EVENT_METRICS: dict[str, Callable[[Run], MetricResult]] = {
    "estimated_contacts": estimated_contacts,
    "close_calls": close_calls,
    "discomfort_brakes": discomfort_brakes,
    "passiveness": passiveness,
    "aggressiveness": aggressiveness,
    "red_light_violations": red_light_violations,
}
VALUE_METRICS: dict[str, Callable[[Run], MetricResult]] = {
    "progress": progress,
    "sdv_min_ade_3s": sdv_min_ade_3s,
    "agent_min_ade_3s": agent_min_ade_3s,
}


def miles(run: Run) -> float:
    return float(np.linalg.norm(np.diff(run.sdv[:, :2], axis=0), axis=-1).sum() / METERS_PER_MILE)


@dataclass(frozen=True)
class RunMetrics:
    miles: float
    events: tuple[Event, ...]
    values: dict = field(default_factory=dict)
    scene: str = ""  # the scene's id
    family: str = ""  # its family (synthetic) or source
    # per event, the SDV's (x, y, yaw) at the event's first frame, as simulated
    event_poses: tuple[tuple[float, float, float], ...] = ()
    # frames each expert was chosen (a planner's run; empty for log replay)
    chosen: tuple[int, ...] = ()
    # per event, where it happened (`event_context`): the agent's kind, where it was
    # relative to the SDV, the SDV's speed
    event_context: tuple[dict, ...] = ()


def event_context(run: Run, e: Event) -> dict:
    """Where an event happened, for grouping failures: the agent's kind (`none` without an
    agent), where its centre was relative to the SDV at the event's first frame (`ahead` of
    the SDV's front, `behind` its rear, else `side`; `none`) and the SDV's speed (m/s)."""
    i = int(np.flatnonzero(run.frames == e.start)[0])
    out = {"agent_kind": "none", "where": "none", "sdv_speed": float(run.sdv[i, 3])}
    hit = np.flatnonzero(run.scene.agents.ids == e.agent) if e.agent >= 0 else []
    if len(hit):
        a = int(hit[0])
        out["agent_kind"] = AgentKind(int(run.scene.agents.kind[a])).name.lower()
        h = run.sdv[i, 2]
        d = run.agents_xy[a, i] - run.sdv[i, :2]
        lx = d[0] * np.cos(h) + d[1] * np.sin(h)
        half = run.scene.sdv.size[0, 0] / 2
        out["where"] = "ahead" if lx > half else "behind" if lx < -half else "side"
    return out


def evaluate_run(run: Run) -> RunMetrics:
    events = tuple(e for fn in EVENT_METRICS.values() for e in fn(run).events)
    values = {k: fn(run).value for k, fn in VALUE_METRICS.items()}
    idx = {int(f): i for i, f in enumerate(run.frames)}
    poses = tuple(tuple(float(v) for v in run.sdv[idx[e.start], :3]) for e in events)
    chosen = ()
    if run.predictions and run.predictions[0].decision is not None:
        n = run.predictions[0].num_plans
        chosen = tuple(np.bincount(run.selected, minlength=n).tolist())
    context = tuple(event_context(run, e) for e in events)
    return RunMetrics(
        miles(run), events, values, event_poses=poses, chosen=chosen, event_context=context
    )


def poisson_ci(k: int, conf: float = 0.95) -> tuple[float, float]:
    """Exact (Garwood) confidence interval for a Poisson count k: the quantiles of the gamma
    distributions of k and k + 1 events (constant time for any k)."""
    from scipy.special import gammaincinv

    alpha = 1 - conf
    k = int(k)
    low = 0.0 if k == 0 else float(gammaincinv(k, alpha / 2))
    high = float(gammaincinv(k + 1, 1 - alpha / 2))
    return low, high
