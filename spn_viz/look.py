"""How a run looks: one description shared by every front end (viser, rerun, Foxglove).

Pure numpy, no front-end imports. Each emitter only translates these drawables into its
own primitives, so a plan's colour, its opacity by probability, the collision marker and
the boxes the collision check used are decided once, here.

Conventions: positions are world metres (emitters subtract their own origin), yaw in
radians, colours uint8 RGB, alpha in [0, 1].
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import numpy as np

from core.policy import checked_boxes, plan_boxes
from core.prediction import FramePrediction
from core.scene import AgentKind, LightState, PolylineKind, Scene

# --- palette ---------------------------------------------------------------------------------

EXPERT_RGB = np.array(
    # Tableau 10 without its red (red means a collision) and grey (the log's ghost), with a
    # sky blue for its brown (the brown's dots read as red beside a red light's bar: 18.9 from
    # it in CIEDE2000, and 2.7:1 on the dark background); its green, its olive and the mint
    # there before read as a green or yellow light past a stop line (13.9, 12.6 and 11.8 from
    # those), as did the ochre that followed (yellow's own hue): a lavender, a dark green, a
    # salmon and a dark teal in their places. Each replacement was searched for to lie
    # furthest from the other plans, the roles' colours (white, red, yellow, cyan, magenta,
    # violet, grey), the lights', the map's and the agents', at a contrast of 3:1 or more on
    # the dark background, and away from the lights' hues where there was room (there was
    # not for a tenth: the dark green keeps green's hue, 25.8 from the green light). Every
    # plan is 23.6 or more from the red, yellow and green lights (Tableau's orange the
    # closest, to red)
    [
        (31, 119, 180),
        (255, 127, 14),
        (220, 200, 250),  # lavender
        (148, 103, 189),
        (136, 187, 255),  # sky
        (227, 119, 194),
        (72, 126, 0),  # dark green
        (23, 190, 207),
        (255, 177, 169),  # salmon
        (0, 126, 114),  # dark teal
    ],
    np.uint8,
)
KIND_RGB = {
    AgentKind.UNKNOWN: (150, 150, 150),
    AgentKind.VEHICLE: (70, 110, 170),
    AgentKind.PEDESTRIAN: (230, 160, 60),
    AgentKind.CYCLIST: (90, 180, 120),
    AgentKind.STATIC: (120, 100, 90),
}
MAP_RGB = {
    PolylineKind.LANE_CENTER: (60, 60, 78),
    PolylineKind.LANE_BOUNDARY: (125, 125, 125),
    PolylineKind.ROAD_EDGE: (205, 205, 205),
    # a pale cyan-white, paint on the road: its pale yellow before (225, 225, 120) drew,
    # thinned by the 1.5 px line, as an olive 15 from a yellow light's bar in CIEDE2000 and
    # 11 from the selected agent's yellow; this is 31 or more from every light's
    PolylineKind.CROSSWALK: (185, 230, 235),
    PolylineKind.STOP_LINE: (200, 200, 200),
    PolylineKind.INTERSECTION: (100, 80, 130),
}
LIGHT_RGB = {
    LightState.UNKNOWN: (110, 110, 110),
    LightState.RED: (235, 45, 45),
    LightState.YELLOW: (245, 200, 40),
    LightState.GREEN: (40, 210, 90),
}
ROLE_RGB = {
    "sdv": (255, 255, 255),
    "selected_plan": (255, 255, 255),
    "log_ghost": (160, 160, 160),
    "compare_ghost": (255, 0, 255),
    "prediction": (150, 120, 255),
    "collision": (255, 30, 30),
    "inspect_sdv": (0, 255, 255),
    "inspect_agent": (255, 30, 30),
    "selected_agent": (255, 230, 0),
    "measure": (120, 255, 120),
}
LEGEND = (  # (role colour, what it marks): the debugger's legend
    ("selected_plan", "selected plan: a white underlay under its expert's colour"),
    ("collision", "a plan's first predicted collision (red dot and ring)"),
    ("prediction", "agent predictions, opacity by probability"),
    ("log_ghost", "the SDV as logged (translucent)"),
    ("compare_ghost", "the compare ghost: another policy's SDV"),
    ("inspect_sdv", "inspector: the SDV's box at the chosen plan step"),
    ("inspect_agent", "inspector: the agent's box as the check saw it"),
    ("selected_agent", "the selected agent"),
    ("measure", "a distance measured with Measure (two clicks in the scene)"),
)
HEIGHT = {
    AgentKind.VEHICLE: 1.6,
    AgentKind.PEDESTRIAN: 1.75,
    AgentKind.CYCLIST: 1.7,
    AgentKind.STATIC: 1.0,
    AgentKind.UNKNOWN: 1.5,
}
DOT_EVERY_S = 1.0


INFLUENCE_RAMP = np.array([(70, 70, 80), (55, 125, 135), (40, 180, 190)], np.float64)
"""Removal influence, none to most: grey to teal (no red, the collisions'; no yellow, the
selected agent's), every step within what the browser's tone curve can show."""
INFLUENCE_FLOOR = 0.02  # the influence that is full colour where no element has more
CUT_RGB = (95, 95, 95)  # an agent cut from the network's input


def influence_rgb(values: np.ndarray, top: float | None = None) -> np.ndarray:
    """(K, 3) uint8 colours of influences (K,) >= 0 on `INFLUENCE_RAMP`, full at `top`
    (default: the largest, at least `INFLUENCE_FLOOR`); nan gets the ramp's start."""
    v = np.nan_to_num(np.asarray(values, np.float64), nan=0.0)
    top = max(float(v.max(initial=0.0)), INFLUENCE_FLOOR) if top is None else top
    x = np.clip(v / top, 0.0, 1.0) * (len(INFLUENCE_RAMP) - 1)
    lo = np.minimum(x.astype(int), len(INFLUENCE_RAMP) - 2)
    w = (x - lo)[:, None]
    return np.round(INFLUENCE_RAMP[lo] * (1 - w) + INFLUENCE_RAMP[lo + 1] * w).astype(np.uint8)


def hex_rgb(rgb) -> str:
    r, g, b = (int(c) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


def expert_rgb(n: int) -> np.ndarray:
    """(n, 3) uint8: expert k's colour everywhere (scene, its row, plots, legend)."""
    if n <= len(EXPERT_RGB):
        return EXPERT_RGB[:n].copy()
    import colorsys

    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb(i / n, 0.7, 0.95)] for i in range(n)], np.uint8
    )


def plan_alpha(probs: np.ndarray) -> np.ndarray:
    """(N,) opacity of each plan: 0.35 for a plan with no weight, 1 for the most probable."""
    p = np.asarray(probs, np.float64)
    return 0.35 + 0.65 * p / max(float(p.max(initial=0.0)), 1e-9)


def quat_wxyz(yaw) -> np.ndarray:
    """(..., 4) float32 unit quaternions w, x, y, z of rotations by `yaw` about +z."""
    h = np.asarray(yaw, np.float64) / 2
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], -1).astype(np.float32)


def quat_xyzw(yaw) -> np.ndarray:
    """The same rotations as x, y, z, w (rerun's order)."""
    return quat_wxyz(yaw)[..., [1, 2, 3, 0]]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) boxes (x, y, yaw, length, width) -> (..., 4, 2) corners, counter-clockwise."""
    b = np.asarray(boxes, np.float64)
    c, s = np.cos(b[..., 2]), np.sin(b[..., 2])
    hl, hw = b[..., 3] / 2, b[..., 4] / 2
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64)
    dx = local[:, 0] * hl[..., None]
    dy = local[:, 1] * hw[..., None]
    x = b[..., 0, None] + c[..., None] * dx - s[..., None] * dy
    y = b[..., 1, None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([x, y], -1)


def heading_cue(boxes: np.ndarray) -> np.ndarray:
    """(K, 5) boxes -> (K, 3, 2) a chevron on each box's front half: which way it faces."""
    b = np.asarray(boxes, np.float64).reshape(-1, 5)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    hl, hw = b[:, 3] / 2, b[:, 4] / 2
    local = np.stack(
        [
            np.stack([0.1 * hl, 0.7 * hw], -1),
            np.stack([0.9 * hl, 0 * hw], -1),
            np.stack([0.1 * hl, -0.7 * hw], -1),
        ],
        1,
    )  # (K, 3, 2)
    x = b[:, 0, None] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = b[:, 1, None] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    return np.stack([x, y], -1)


# --- plans and their collisions -------------------------------------------------------------


@dataclass(frozen=True)
class Collision:
    """Plan `plan`'s first predicted collision: the step index into its 45 steps, the agent
    (or a static obstacle's `core.policy.obstacle_id`), and the two boxes (x, y, yaw,
    length, width) that the check found overlapping."""

    plan: int
    step: int
    agent_id: int
    sdv_box: np.ndarray
    agent_box: np.ndarray

    @functools.cached_property
    def contact(self) -> np.ndarray:
        """(2,) where the two boxes meet (`contact_point`), so that a marker there leaves
        both boxes in view."""
        return contact_point(self.sdv_box, self.agent_box)


def contact_side(sdv_box: np.ndarray, contact: np.ndarray) -> str:
    """Where on the SDV's box a contact point lies: "front", "rear", "left side" or
    "right side" (by which edge it is nearest, relative to the box's half sizes)."""
    x, y, yaw, length, width = np.asarray(sdv_box, np.float64)
    d = np.asarray(contact, np.float64) - (x, y)
    lon = d[0] * np.cos(yaw) + d[1] * np.sin(yaw)
    lat = -d[0] * np.sin(yaw) + d[1] * np.cos(yaw)
    if abs(lon) / (length / 2) >= abs(lat) / (width / 2):
        return "front" if lon >= 0 else "rear"
    return "left side" if lat > 0 else "right side"


def collision_text(scene: Scene, c: Collision, dt: float) -> str:
    """`agent 32 (vehicle) at 4.2 s, front`: what the plan's first collision hits, when,
    and where on the SDV."""
    from core.policy import collision_name

    who = collision_name(c.agent_id)
    j = np.flatnonzero(scene.agents.ids == c.agent_id)
    if j.size:
        who += f" ({AgentKind(int(scene.agents.kind[j[0]])).name.lower()})"
    return f"{who} at {(c.step + 1) * dt:.1f} s, {contact_side(c.sdv_box, c.contact)}"


def contact_points(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 2) where boxes `a[k]` and `b[k]` meet ((K, 5) each: x, y, yaw, length, width):
    the mean of the vertices of their overlap (the corners of each inside the other and
    the crossings of their edges), which lies inside both, as the overlap is convex; the
    midpoint of their centres where they do not overlap. Vectorised over the pairs."""
    a, b = np.asarray(a, np.float64).reshape(-1, 5), np.asarray(b, np.float64).reshape(-1, 5)
    ca, cb = box_corners(a), box_corners(b)  # (K, 4, 2)

    def inside(pts, box):  # (K, P, 2) points in (K, 5) boxes
        d = pts - box[:, None, :2]
        c, s = np.cos(box[:, 2])[:, None], np.sin(box[:, 2])[:, None]
        lon, lat = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
        eps = 1e-9
        return (np.abs(lon) <= box[:, 3:4] / 2 + eps) & (np.abs(lat) <= box[:, 4:5] / 2 + eps)

    # edges: p + t r (a's) and q + u s (b's), each of a's 4 against each of b's 4
    p, r = ca[:, :, None], (np.roll(ca, -1, 1) - ca)[:, :, None]  # (K, 4, 1, 2)
    q, sv = cb[:, None], (np.roll(cb, -1, 1) - cb)[:, None]  # (K, 1, 4, 2)
    cross = r[..., 0] * sv[..., 1] - r[..., 1] * sv[..., 0]  # (K, 4, 4)
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * sv[..., 1] - qp[..., 1] * sv[..., 0]) / cross
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / cross
    ok = (np.abs(cross) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, 0.0)  # parallel edges' t is not a number: never used
    xs = np.where(ok[..., None], p + t[..., None] * r, 0.0).reshape(len(a), -1, 2)
    pts = np.concatenate([ca, cb, xs], 1)  # (K, 24, 2)
    use = np.concatenate([inside(ca, b), inside(cb, a), ok.reshape(len(a), -1)], 1)
    n = use.sum(1)
    mean = (pts * use[..., None]).sum(1) / np.maximum(n, 1)[:, None]
    return np.where((n > 0)[:, None], mean, (a[:, :2] + b[:, :2]) / 2)


def contact_point(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(2,) where boxes `a` and `b` meet (`contact_points` of one pair)."""
    return contact_points(a, b)[0]


def collisions(scene: Scene, pred: FramePrediction) -> tuple[Collision, ...]:
    """One `Collision` per plan that has one, with exactly the boxes the policy checked
    (agents past their 30 predicted steps extended at constant velocity; static obstacles)."""
    steps, agents = pred.first_collision_step, pred.colliding_agent
    if steps is None or agents is None:
        return ()
    t = pred.plans_xy.shape[1]
    hit = np.flatnonzero((steps < t) & (agents != -1))
    if not hit.size:
        return ()
    sdv = plan_boxes(scene, pred)
    boxes, ids = checked_boxes(scene, pred, obstacles=True)
    out = []
    for k in hit:
        s = int(steps[k])
        j = int(np.flatnonzero(ids == agents[k])[0])
        out.append(Collision(int(k), s, int(agents[k]), sdv[k, s].copy(), boxes[j, s].copy()))
    # every contact point at once (vectorised), stored where `Collision.contact` caches it
    contacts = contact_points(
        np.array([c.sdv_box for c in out]), np.array([c.agent_box for c in out])
    )
    for c, xy in zip(out, contacts):
        c.__dict__["contact"] = xy
    return tuple(out)


@dataclass(frozen=True)
class PlansLook:
    """The N plans of one frame as drawn.

    xy:       (N, T + 1, 2) each plan from the SDV's current position.
    rgb:      (N, 3) expert colours; alpha (N,) by probability.
    selected: the chosen plan's index (-1: none).
    dots:     (N, D, 2) a dot every `DOT_EVERY_S` along each plan (speed shows as spacing).
    labels:   (N,) `k: p=0.31 t̄=17` (t̄ the first collision step, 1-based; — when none).
    collisions: the plans' first collisions, see `Collision`.
    """

    xy: np.ndarray
    rgb: np.ndarray
    alpha: np.ndarray
    selected: int
    dots: np.ndarray
    labels: tuple[str, ...]
    collisions: tuple[Collision, ...]


def plans_look(scene: Scene, pred: FramePrediction, start_xy: np.ndarray) -> PlansLook:
    n, t = pred.plans_xy.shape[:2]
    start = np.broadcast_to(np.asarray(start_xy, np.float64)[:2], (n, 1, 2))
    xy = np.concatenate([start, pred.plans_xy], 1)
    every = max(1, int(round(DOT_EVERY_S / scene.dt)))
    dots = pred.plans_xy[:, every - 1 :: every]
    steps = pred.first_collision_step
    labels = tuple(
        f"{k}: p={pred.plan_probs[k]:.2f} t̄="
        + (str(int(steps[k]) + 1) if steps is not None and steps[k] < t else "—")
        for k in range(n)
    )
    return PlansLook(
        xy=xy,
        rgb=expert_rgb(n),
        alpha=plan_alpha(pred.plan_probs),
        selected=int(pred.selected),
        dots=dots,
        labels=labels,
        collisions=collisions(scene, pred),
    )


@dataclass(frozen=True)
class PredictionsLook:
    """Agent predictions that pass the filter: xy (K, T, 2), prob (K,), agent_id (K,),
    mode (K,); alpha (K,) by probability."""

    xy: np.ndarray
    prob: np.ndarray
    agent_id: np.ndarray
    mode: np.ndarray
    alpha: np.ndarray


def prediction_mask(pred: FramePrediction, which: str = "all", floor: float = 0.0) -> np.ndarray:
    """(A, M) which agent modes pass the filter: `which` "all" modes or the "most probable"
    per agent; modes below `floor` dropped."""
    probs = pred.agent_probs
    keep = probs >= floor
    if which == "most probable" and probs.size:
        keep &= probs == probs.max(1, keepdims=True)
    return keep


def predictions_look(
    pred: FramePrediction, which: str = "all", floor: float = 0.0
) -> PredictionsLook:
    """`which`: "all" modes or the "most probable" per agent; modes below `floor` dropped."""
    probs = pred.agent_probs
    if probs.size == 0:
        z = np.zeros(0)
        return PredictionsLook(np.zeros((0, 0, 2)), z, z.astype(np.int64), z.astype(np.int64), z)
    ai, mi = np.nonzero(prediction_mask(pred, which, floor))
    prob = probs[ai, mi]
    return PredictionsLook(
        xy=pred.agent_xy[ai, mi],
        prob=prob,
        agent_id=pred.agent_ids[ai],
        mode=mi,
        alpha=0.2 + 0.8 * prob,
    )


# --- scene pieces -----------------------------------------------------------------------------


def light_geometry(scene: Scene, width: float = 3.2) -> tuple[np.ndarray, np.ndarray]:
    """(L, 2, 2) a bar across the end of each light-controlled lane that is in the map, and
    (L,) its row in `scene.lights`."""
    m, lights = scene.map, scene.lights
    bars, rows = [], []
    for row, lane in enumerate(lights.lane_ids):
        e = np.flatnonzero((m.lane_id == lane) & (m.kind == PolylineKind.LANE_CENTER))
        if not e.size:
            continue
        pts = m.polyline(int(e[0]))
        end, prev = pts[-1], pts[-2]
        d = (end - prev) / max(np.linalg.norm(end - prev), 1e-9)
        n = np.array([-d[1], d[0]]) * width / 2
        bars.append([end - n, end + n])
        rows.append(row)
    return np.array(bars).reshape(-1, 2, 2), np.array(rows, np.int64)


@functools.lru_cache(maxsize=4)
def _stop_lines(scene: Scene):
    """`core.rules.stop_lines` of a scene (frozen, hashed by identity), made once for the
    frames and plans that ask."""
    from core.rules import stop_lines

    return stop_lines(scene)


def has_stop_lines(scene: Scene) -> bool:
    """Whether `scene`'s map has a light's stop line (a plan can hold at or run one)."""
    return len(_stop_lines(scene)) > 0


HOLD_REACH_M = 8.0
"""A plan that comes to rest with the SDV's front this close behind a stop line holds at it."""
HOLD_SPEED = 0.5  # m/s: a plan's last step this slow is at rest
HOLD_LANE_M = 2.0  # m: an agent this close to the line's lane centre stands in the way


HOLD_LIGHT = {
    LightState.RED: "the red light",
    LightState.YELLOW: "the yellow light",
    LightState.GREEN: "the green light",
    LightState.UNKNOWN: "a light of unknown state",
}


def hold(scene: Scene, pred: FramePrediction, k: int) -> tuple[float, LightState] | None:
    """Where plan `k` comes to rest before a stop line, the SDV's front within HOLD_REACH_M
    of it (`core.rules`), with nobody standing between: (metres from the front to the
    line, its light's state at the frame predicted from); None otherwise (a plan still
    moving at its end, no line ahead, an agent between the SDV's front and the line)."""
    from core.rules import line_ahead

    if k < 0 or pred.plans_speed[k, -1] >= HOLD_SPEED:
        return None
    lines = _stop_lines(scene)
    j, gap = line_ahead(
        lines, pred.plans_xy[k, -1], float(pred.plans_yaw[k, -1]), scene.sdv.size[0, 0] / 2
    )
    if j < 0 or gap > HOLD_REACH_M:
        return None
    ag, f = scene.agents, min(pred.frame, scene.num_frames - 1)
    d = ag.xy[:, f] - lines.points[j]
    u = lines.directions[j]
    lon, lat = d @ u, np.abs(d[:, 0] * u[1] - d[:, 1] * u[0])
    if (ag.valid[:, f] & (lon < 0) & (lon > -gap) & (lat < HOLD_LANE_M)).any():
        return None  # it holds behind someone waiting there, not at the line
    return gap, LightState(int(scene.lights.state[lines.rows[j], f]))


def hold_text(scene: Scene, pred: FramePrediction, k: int) -> str:
    """`hold` in words, to follow a plan's label: ", holds 2.3 m before the red light" (on
    green, a wait the light does not ask for); "" where it does not hold."""
    h = hold(scene, pred, k)
    return "" if h is None else f", holds {h[0]:.1f} m before {HOLD_LIGHT[h[1]]}"


def red_crossing_s(scene: Scene, pred: FramePrediction, k: int) -> float | None:
    """When plan `k` would run a red light: the time (s from the frame predicted from) its
    front first crosses a stop line whose light is red at that frame, heading along the
    lane (`core.metrics.red_light_violations`' definition, on the plan); None if never."""
    from core.rules import ALONG_RAD, crossings

    lines = _stop_lines(scene)
    yaw = pred.plans_yaw[k]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    front = pred.plans_xy[k] + scene.sdv.size[0, 0] / 2 * heading
    steps, j = crossings(lines, front)
    f = min(pred.frame, scene.num_frames - 1)
    red = scene.lights.state[lines.rows[j], f] == LightState.RED
    along = (heading[steps + 1] * lines.directions[j]).sum(-1) > np.cos(ALONG_RAD)
    hit = np.flatnonzero(red & along)
    return None if not hit.size else float((steps[hit[0]] + 2) * scene.dt)


_LIGHT_TABLE = np.array([LIGHT_RGB[s] for s in sorted(LightState)], np.uint8)


def light_colours(scene: Scene, rows: np.ndarray, frame: int) -> np.ndarray:
    """(L, 3) the colour of each bar's light at `frame`."""
    st = scene.lights.state
    if not len(rows):
        return np.zeros((0, 3), np.uint8)
    return _LIGHT_TABLE[st[rows, min(frame, st.shape[1] - 1)]]


def light_bars(scene: Scene, frame: int, width: float = 3.2) -> tuple[np.ndarray, np.ndarray]:
    """(L, 2, 2) a bar across the end of each light-controlled lane, and (L, 3) its colour
    for the light's state at `frame`."""
    bars, rows = light_geometry(scene, width)
    return bars, light_colours(scene, rows, frame)


def map_polylines(scene: Scene) -> tuple[list[np.ndarray], np.ndarray]:
    """The map's polylines and (E, 3) their colours by kind."""
    m = scene.map
    lines = [m.polyline(e) for e in range(m.num_polylines)]
    cols = np.array([MAP_RGB[PolylineKind(int(k))] for k in m.kind], np.uint8).reshape(-1, 3)
    return lines, cols


# --- why this plan ------------------------------------------------------------------------------


def cost_split(pred: FramePrediction, alpha: float) -> np.ndarray:
    """(N, 2) the two terms of MinCostCC's cost per plan: −p_i and −α·t̄_i (t̄ in steps,
    the full horizon when there is no collision)."""
    t = pred.first_collision_step if pred.first_collision_step is not None else np.zeros(0)
    return np.stack([-pred.plan_probs, -alpha * t.astype(np.float64)], -1)


def alpha_window(pred: FramePrediction, alpha: float) -> tuple[float, float, int, int]:
    """Over which α MinCostCC keeps today's choice: (lo, hi, plan chosen just below lo, plan
    chosen just above hi); lo = 0 / hi = inf (and -1) where nothing changes."""
    p = pred.plan_probs
    t = pred.first_collision_step.astype(np.float64)

    def choice(a: float) -> int:
        return int(np.argmin(-p - a * t))

    now = choice(alpha)
    cross = []
    for j in range(len(p)):
        if j != now and t[j] != t[now]:
            a = (p[j] - p[now]) / (t[now] - t[j])
            if a >= 0:
                cross.append(a)
    lo = max([a for a in cross if a < alpha], default=0.0)
    hi = min([a for a in cross if a > alpha], default=float("inf"))
    below = choice(max(lo - 1e-9, 0.0)) if lo > 0 else -1
    above = choice(hi + 1e-9) if np.isfinite(hi) else -1
    return lo, hi, below, above


def st_curves(pred: FramePrediction, start_xy: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Apollo's ST graph of one frame: each plan's distance travelled (m) against time (s),
    and the predicted agents that cross the selected plan's path (their most probable
    trajectory within 2 m of it): for each, the along-path distance at each time it is on
    the path (NaN when it is not)."""
    n, t = pred.plans_xy.shape[:2]
    start = np.broadcast_to(np.asarray(start_xy, np.float64)[:2], (n, 1, 2))
    xy = np.concatenate([start, pred.plans_xy], 1)
    s = np.concatenate(
        [np.zeros((n, 1)), np.cumsum(np.linalg.norm(np.diff(xy, axis=1), axis=-1), 1)], 1
    )
    time = np.arange(t + 1) * dt
    out = {"t": time, "s": s, "agents": np.zeros((0, t + 1)), "agent_ids": np.zeros(0, np.int64)}
    sel = int(pred.selected) if pred.selected >= 0 else int(np.argmax(pred.plan_probs))
    path, ps = xy[sel], s[sel]
    if len(pred.agent_ids) == 0 or ps[-1] < 1.0:
        return out
    best = pred.agent_probs.argmax(-1)
    rows, ids = [], []
    for a in range(len(pred.agent_ids)):
        traj = pred.agent_xy[a, best[a]]  # (30, 2)
        d = np.linalg.norm(traj[:, None] - path[None], axis=-1)  # (30, T + 1)
        near = d.min(1) < 2.0
        if not near.any():
            continue
        row = np.full(t + 1, np.nan)
        k = np.arange(1, len(traj) + 1)
        row[k[near]] = ps[d.argmin(1)[near]]
        rows.append(row)
        ids.append(int(pred.agent_ids[a]))
    if rows:
        out["agents"], out["agent_ids"] = np.array(rows), np.array(ids, np.int64)
    return out


def ghost_offset(sdv: np.ndarray, ghost: np.ndarray) -> tuple[float, float, float]:
    """Where the compare ghost is, seen from the SDV: (ahead, left) metres of the ghost's
    centre in the SDV's frame and the ghost's speed minus the SDV's (m/s). `sdv`, `ghost`:
    (5,) x, y, yaw, v, a as in `Run.sdv`."""
    d = np.asarray(ghost[:2], float) - np.asarray(sdv[:2], float)
    c, s = np.cos(sdv[2]), np.sin(sdv[2])
    return float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1]), float(ghost[3] - sdv[3])


_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|~>])")


def md_text(x) -> str:
    """`x` (a URI, a file name, a scene label: anything a user or a file chose) as inert text
    in viser's markdown, which renders raw HTML: no tag, entity or markdown syntax survives,
    and it reads as it was written."""
    s = " ".join(str(x).split())
    s = s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return _MD_SPECIAL.sub(r"\\\1", s)


def md_code(x) -> str:
    """`x` as an inline code span in viser's markdown (a span's content is never parsed as
    HTML; a backtick in `x`, which would close it, becomes a quote)."""
    return "`" + " ".join(str(x).replace("`", "'").split()) + "`"


def follow_view(sdv: np.ndarray, plans_xy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Top-down, heading up, the SDV in the lower third, zoomed to the plans' reach:
    (centre world xy, heading, metres shown top to bottom)."""
    reach = float(np.linalg.norm(plans_xy[:, -1] - sdv[:2], axis=-1).max())
    visible = 1.15 * float(np.clip(reach, 20.0, 120.0)) / 0.75  # 3/4 of it ahead
    d = np.array([np.cos(sdv[2]), np.sin(sdv[2])])
    return sdv[:2] + d * visible / 4, float(sdv[2]), visible
