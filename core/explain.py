"""Why, at the level of the scene: what the network was shown at a frame, which of its
inputs a decision depends on, and how far the scene is from another choice.

- `input_view`: the agents and map pieces the input holds (`core.features.featurize`'s own
  selection) and those its caps cut, beyond the radius or beyond the nearest N, with the
  cut agents the chosen plan would meet on their logged futures.
- `attribute`: removal attribution. Each input element in turn (an agent; a map group: a
  lane with the boundaries and edges beside it, a crosswalk, a stop line, an intersection;
  the route; a static obstacle; a traffic light) is taken out and every plan re-predicted
  and re-decided, all in one batch. The
  input without an element is exactly the input of the scene without it (`core.edits`):
  the input is cut from a wider selection, so an agent or piece the caps had cut moves up
  as the scene's own input would have it.
- `plan_attention`: the decoder's last cross-attention of each plan query to the input
  tokens (heads averaged), a cheaper and weaker view; `attention_agreement` measures its
  rank correlation with removal.
- `decision_margin`: for one agent, the smallest shift along its heading, sideways, or
  change of speed that changes the chosen plan (a batched search, then bisection).

Every function works on any planner (`core.planning`). For SafePathNet the input is its
own capped, vectorised one and the variants are one batch; for a planner whose input is not
known (a plug-in, the IDM baseline) the input is the scene within the scope radii around
the SDV (`SCOPE`) and each variant is the scene edited (`core.edits`), predicted in turn.
Attention needs SafePathNet's decoder (`ATTENTION` in the planner's capabilities).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from core.collision import boxes_overlap
from core.edits import (
    Edit,
    RemoveAgent,
    RemoveLight,
    RemoveObstacle,
    RemovePolylines,
    RemoveRoute,
    ShiftAgent,
    edit_scene,
)
from core.features import (
    NUM_POLY_KINDS,
    OBSTACLE,
    ROUTE,
    FeatureConfig,
    Features,
    featurize,
    route_light_rows,
    to_frame,
)
from core.planning import ATTENTION, NETWORK_INPUT
from core.policy import WALL_ID0, FixedExpert, apply_policy, plan_boxes
from core.prediction import FramePrediction
from core.scene import AgentKind, LightState, PolylineKind, Scene
from core.sim import FrameInput

_LIGHT_COL = 6 + NUM_POLY_KINDS  # first column of a map point's light-state one-hot
# a planner whose input is not known is attributed over the scene within these radii (and
# no cap): SafePathNet's default radii, so that the two compare
SCOPE = FeatureConfig(max_agents=10**6, max_map=10**6)


def _network_input(planner) -> bool:
    return NETWORK_INPUT in getattr(planner, "capabilities", ())


# --- what the network saw -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class InputView:
    """The input at one frame and what its caps cut.

    agent_ids:      (A,) ids of the agents in the input, nearest first.
    agent_history:  (A,) steps of history each carries (0..`FeatureConfig.agent_history`).
    cut_far:        (C1,) ids of agents observed now but beyond `agent_radius`.
    cut_cap:        (C2,) ids within the radius but beyond the `max_agents` nearest.
    pieces:         (E,) rows of the scene's `MapPieces` in the input, nearest first.
    pieces_far:     how many map pieces lie beyond `map_radius`.
    pieces_cap:     (C3,) rows within the radius but beyond the `max_map` nearest;
                    capped_xy (C3, P, 2) their world points.
    cut_in_path:    ids of cut agents the chosen plan would meet on their logged futures
                    (boxes overlapping, SAT): what the network could not have seen coming.
    config:         the `FeatureConfig` the caps are from (`SCOPE` for a planner whose
                    input is not known).
    network:        whether this is the planner's own input (SafePathNet) or the scene
                    within `SCOPE`'s radii (any other planner: nothing is cut).
    """

    agent_ids: np.ndarray
    agent_history: np.ndarray
    cut_far: np.ndarray
    cut_cap: np.ndarray
    pieces: np.ndarray
    pieces_far: int
    pieces_cap: np.ndarray
    capped_xy: np.ndarray
    cut_in_path: np.ndarray
    config: FeatureConfig
    network: bool = True

    def summary(self) -> str:
        """e.g. `5 agents in, 7 beyond the 32 nearest, 2 beyond 60 m; 96 map pieces in,
        12 beyond the 96 nearest, 300 beyond 70 m`."""
        c = self.config
        n = len(self.agent_ids)
        if not self.network:
            return (
                f"this planner's own input is not known; the scene within "
                f"{c.agent_radius:g} m: {n} agent{'' if n == 1 else 's'}, within "
                f"{c.map_radius:g} m: {len(self.pieces)} polylines"
            )
        parts = [f"{n} agent{'' if n == 1 else 's'} in"]
        if len(self.cut_cap):
            parts.append(f"{len(self.cut_cap)} beyond the {c.max_agents} nearest")
        if len(self.cut_far):
            parts.append(f"{len(self.cut_far)} beyond {c.agent_radius:g} m")
        text = ", ".join(parts) + f"; {len(self.pieces)} map pieces in"
        if len(self.pieces_cap):
            text += f", {len(self.pieces_cap)} beyond the {c.max_map} nearest"
        if self.pieces_far:
            text += f", {self.pieces_far} beyond {c.map_radius:g} m"
        return text


def input_view(planner, inp: FrameInput, pred: FramePrediction | None = None) -> InputView:
    """What `planner` is shown at `inp` (the rows `featurize` keeps) and what is cut; with
    `pred` (decided), the cut agents its chosen plan meets on their logged futures."""
    if not _network_input(planner):
        return _scope_view(inp)
    cfg = planner.features
    feats = _featurize(planner, inp, cfg)
    scene, f = inp.observed, inp.frame
    ag = scene.agents
    now = ag.valid[:, f] if ag.num_objects else np.zeros(0, bool)
    d = np.linalg.norm(ag.xy[:, f] - feats.pose[:2], axis=-1) if ag.num_objects else now
    kept = np.zeros(ag.num_objects, bool)
    kept[feats.agent_index] = True
    far = np.flatnonzero(now & (d >= cfg.agent_radius))
    cap = np.flatnonzero(now & (d < cfg.agent_radius) & ~kept)
    cap = cap[np.argsort(d[cap], kind="stable")]
    pieces = planner._pieces(scene)
    local = np.linalg.norm(_local(pieces.xy, feats.pose), axis=-1).min(axis=1)
    in_map = np.zeros(len(local), bool)
    in_map[feats.map_index] = True
    p_cap = np.flatnonzero((local < cfg.map_radius) & ~in_map)
    p_cap = p_cap[np.argsort(local[p_cap], kind="stable")]
    cut = np.r_[cap, far].astype(np.int64)
    in_path = np.zeros(0, np.int64)
    if pred is not None and pred.decision is not None and len(cut):
        in_path = ag.ids[cut[_met_on_log(scene, f, pred, cut)]]
    return InputView(
        agent_ids=ag.ids[feats.agent_index].astype(np.int64),
        agent_history=feats.agents_mask[:, 1:].sum(1).astype(np.int64),
        cut_far=ag.ids[far].astype(np.int64),
        cut_cap=ag.ids[cap].astype(np.int64),
        pieces=feats.map_index.astype(np.int64),
        pieces_far=int((local >= cfg.map_radius).sum()),
        pieces_cap=p_cap.astype(np.int64),
        capped_xy=pieces.xy[p_cap],
        cut_in_path=np.asarray(in_path, np.int64),
        config=cfg,
    )


def _scope(inp: FrameInput) -> tuple[np.ndarray, np.ndarray]:
    """The rows of the agents within `SCOPE`'s radius of the SDV, nearest first, and the
    polylines with a point within its map radius."""
    scene, f, c = inp.observed, inp.frame, SCOPE
    ag = scene.agents
    if ag.num_objects:
        d = np.linalg.norm(ag.xy[:, f] - inp.sdv[:2], axis=-1)
        rows = np.flatnonzero(ag.valid[:, f] & (d < c.agent_radius))
        rows = rows[np.argsort(d[rows], kind="stable")]
    else:
        rows = np.zeros(0, np.int64)
    mp = scene.map
    if mp.num_polylines:
        dm = np.minimum.reduceat(np.linalg.norm(mp.points - inp.sdv[:2], axis=-1), mp.starts[:-1])
        polys = np.flatnonzero(dm < c.map_radius)
        polys = polys[np.argsort(dm[polys], kind="stable")]
    else:
        polys = np.zeros(0, np.int64)
    return rows, polys


def _scope_view(inp: FrameInput) -> InputView:
    """The input view of a planner whose input is not known: the scene within `SCOPE`."""
    rows, polys = _scope(inp)
    ag, f, hist = inp.observed.agents, inp.frame, SCOPE.agent_history
    past = ag.valid[rows][:, max(0, f - hist) : f] if len(rows) else np.zeros((0, 0), bool)
    empty = np.zeros(0, np.int64)
    return InputView(
        agent_ids=ag.ids[rows].astype(np.int64),
        agent_history=past.sum(1).astype(np.int64),
        cut_far=empty,
        cut_cap=empty,
        pieces=polys.astype(np.int64),
        pieces_far=0,
        pieces_cap=empty,
        capped_xy=np.zeros((0, 1, 2)),
        cut_in_path=empty,
        config=SCOPE,
        network=False,
    )


def _local(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return to_frame(xy, pose) if len(xy) else np.zeros((0, 1, 2))


def _met_on_log(scene: Scene, frame: int, pred: FramePrediction, rows: np.ndarray) -> np.ndarray:
    """(len(rows),) bool: whether the chosen plan's box meets each agent's logged box over
    the plan's horizon."""
    plan = plan_boxes(scene, pred)[pred.selected]  # (T, 5)
    t = plan.shape[0]
    steps = frame + 1 + np.arange(t)
    fut = np.clip(steps, 0, scene.num_frames - 1)
    ag = scene.agents
    logged = ag.boxes()[rows][:, fut]  # (K, T, 5)
    valid = ag.valid[rows][:, fut] & (steps < scene.num_frames)[None]
    return (boxes_overlap(plan[None], logged) & valid).any(axis=1)


def _featurize(planner, inp: FrameInput, cfg: FeatureConfig) -> Features:
    return featurize(
        inp.observed, inp.frame, cfg, planner._pieces(inp.observed), inp.sdv, inp.speeds
    )


# --- what mattered: removal attribution -------------------------------------------------


@dataclass(frozen=True)
class Element:
    """One input element that removal attribution takes out.

    kind:      "agent", "route", "obstacle", "light" or a map group's kind ("lane", "lane
               boundary", "road edge", "crosswalk", "stop line", "intersection").
    ref:       the agent's id; a map group's polyline index in the map (a lane's: its
               centreline's, `map_groups`); the obstacle's or light's row.
    label:     what a person reads, e.g. `agent 12 (vehicle)`, `lane 3`, `crosswalk 17`.
    polylines: a map group's polylines (`map_groups`).
    """

    kind: str
    ref: int
    label: str
    polylines: tuple[int, ...] = ()

    def edit(self) -> Edit:
        """The scene edit that takes this element out."""
        if self.kind == "agent":
            return RemoveAgent(self.ref)
        if self.kind == "obstacle":
            return RemoveObstacle(self.ref)
        if self.kind == "light":
            return RemoveLight(self.ref)
        if self.kind == "route":
            return RemoveRoute()
        return RemovePolylines(self.polylines)


POLYLINE_NAMES = {
    PolylineKind.LANE_CENTER: "lane",
    PolylineKind.LANE_BOUNDARY: "lane boundary",
    PolylineKind.ROAD_EDGE: "road edge",
    PolylineKind.CROSSWALK: "crosswalk",
    PolylineKind.STOP_LINE: "stop line",
    PolylineKind.INTERSECTION: "intersection",
}


LANE_SIDE_M = 4.0  # a boundary or road edge this near a lane centreline (mean) is the lane's


def map_groups(scene: Scene) -> np.ndarray:
    """(E,) the map group of each polyline, as the index of the polyline that names the
    group (a lane's centreline, else the polyline itself): a lane is its centreline with the lane boundaries and road edges that run beside it (the
    centreline nearest, by the mean distance of their points, within `LANE_SIDE_M`); every
    other polyline (a crosswalk, a stop line, an intersection, a boundary far from any
    lane) is a group of its own."""
    m = scene.map
    hit = _GROUPS.get(id(m))
    if hit is not None and hit[0] is m:
        return hit[1]
    group = np.arange(m.num_polylines)
    lanes = np.flatnonzero(m.kind == PolylineKind.LANE_CENTER)
    sides = np.flatnonzero(np.isin(m.kind, (PolylineKind.LANE_BOUNDARY, PolylineKind.ROAD_EDGE)))
    if len(lanes) and len(sides):
        for e in sides:
            pts = m.polyline(int(e))
            best, owner = LANE_SIDE_M, -1
            for lane in lanes:
                d = _mean_distance(pts, m.polyline(int(lane)))
                if d < best:
                    best, owner = d, int(lane)
            if owner >= 0:
                group[e] = owner
    if len(_GROUPS) > 16:
        _GROUPS.clear()
    _GROUPS[id(m)] = (m, group)
    return group


_GROUPS: dict[int, tuple] = {}


def _mean_distance(pts: np.ndarray, line: np.ndarray) -> float:
    """Mean over `pts` (K, 2) of the distance to the polyline `line` (L, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(
        np.einsum("kld,ld->kl", pts[:, None] - a[None], ab) / np.maximum((ab**2).sum(-1), 1e-12),
        0.0,
        1.0,
    )
    near = a[None] + t[..., None] * ab[None]
    return float(np.linalg.norm(pts[:, None] - near, axis=-1).min(1).mean())


@dataclass(frozen=True, eq=False)
class Attribution:
    """Removal attribution at one frame: K elements, each taken out in turn.

    elements:    K `Element`s (agents nearest first, then map elements nearest first).
    probs:       (K, N) each plan's probability without element k; base_probs (N,) with all.
    steps:       (K, N) each plan's first predicted collision step (T where none);
                 base_steps (N,).
    colliders:   (K, N) the collision id of that collision (`core.policy`), -1 none;
                 base_colliders (N,).
    costs:       (K, N) each plan's cost under the decision's policy; base_costs (N,).
    selected:    (K,) the plan chosen without element k; base_selected the plan chosen.
    policy:      the decision's policy name.
    moved_m:     (K, N) m, the mean distance plan n moves over its horizon without element
                 k (a planner whose probabilities do not change, such as a rule-based one
                 with a fixed prior, shows what it depends on in the plans' shapes).
    """

    elements: tuple[Element, ...]
    probs: np.ndarray
    steps: np.ndarray
    colliders: np.ndarray
    costs: np.ndarray
    selected: np.ndarray
    base_probs: np.ndarray
    base_steps: np.ndarray
    base_colliders: np.ndarray
    base_costs: np.ndarray
    base_selected: int
    policy: str
    moved_m: np.ndarray | None = None

    @property
    def flips(self) -> np.ndarray:
        """(K,) bool: taking element k out changes the chosen plan."""
        return self.selected != self.base_selected

    def influence(self, plan: int | None = None) -> np.ndarray:
        """(K,) how much plan `plan` (the chosen one by default) depends on each element:
        the change of its cost under the policy (for a fixed expert, of its probability)."""
        k = self.base_selected if plan is None else plan
        if isinstance(self.policy, str) and self.policy.startswith("fixed"):
            return np.abs(self.probs[:, k] - self.base_probs[k])
        return np.abs(self.costs[:, k] - self.base_costs[k])

    def ranked(self, plan: int | None = None) -> np.ndarray:
        """(K,) element indices, what the decision depends on most first: those whose
        removal changes the choice, then by influence on `plan`."""
        inf = self.influence(plan)
        k = self.base_selected if plan is None else plan
        moved = np.zeros(len(inf)) if self.moved_m is None else self.moved_m[:, k]
        return np.lexsort((np.arange(len(inf)), -moved, -inf, ~self.flips))

    def agent_influence(self, plan: int | None = None) -> dict[int, float]:
        """{agent id: influence} for the agents in the input."""
        inf = self.influence(plan)
        return {e.ref: float(inf[k]) for k, e in enumerate(self.elements) if e.kind == "agent"}


def attribute(planner, inp: FrameInput) -> Attribution:
    """Removal attribution of every input element at `inp`, in one batch (see the module)."""
    if not _network_input(planner):
        return _attribute_scenes(planner, inp)
    cfg = planner.features
    scene, f = inp.observed, inp.frame
    pieces = planner._pieces(scene)
    # one selection wider than the input: one more agent, every map piece in the radius
    wide_cfg = dataclasses.replace(
        cfg, max_agents=cfg.max_agents + 1, max_map=max(1, pieces.xy.shape[0])
    )
    wide = featurize(scene, f, wide_cfg, pieces, inp.sdv, inp.speeds)
    na, ne = min(cfg.max_agents, len(wide.agent_index)), min(cfg.max_map, len(wide.map_index))
    all_a, all_e = np.arange(len(wide.agent_index)), np.arange(len(wide.map_index))
    base = _take(wide, all_a[:na], all_e[:ne])
    variants: list[Features] = [base]
    elements: list[Element] = []
    scenes: list[Scene] = [scene]
    ag = scene.agents
    for r in range(na):  # agents
        row = wide.agent_index[r]
        keep = np.delete(all_a, r)[: cfg.max_agents]
        variants.append(_take(wide, keep, all_e[:ne]))
        kind = AgentKind(int(ag.kind[row])).name.lower()
        aid = int(ag.ids[row])
        elements.append(Element("agent", aid, f"agent {aid} ({kind})"))
        scenes.append(scene)
    kinds, sources = pieces.kind[wide.map_index], pieces.source[wide.map_index]
    groups = map_groups(scene)
    members: dict[int, list[int]] = {}
    for e in range(scene.map.num_polylines):
        members.setdefault(int(groups[e]), []).append(e)
    seen: set[tuple[int, int]] = set()
    for r in range(ne):  # map elements, by their nearest piece in the input
        src = int(sources[r])
        if kinds[r] == ROUTE:
            e, key = Element("route", 0, "route"), (ROUTE, 0)
        elif kinds[r] == OBSTACLE:
            e, key = Element("obstacle", src, f"static obstacle {src}"), (OBSTACLE, src)
        else:
            g = int(groups[src])
            name = POLYLINE_NAMES[PolylineKind(int(scene.map.kind[g]))]
            e, key = Element(name, g, f"{name} {g}", tuple(members[g])), (0, g)
        if key in seen:
            continue
        seen.add(key)
        out = _group(e, kinds, sources)
        rows = all_e[~out][:ne]
        variant = _take(wide, all_a[:na], rows)
        lit_lane = np.isin(scene.map.lane_id[list(e.polylines)], scene.lights.lane_ids).any()
        if cfg.route_lights and e.polylines and lit_lane:
            variant = _route_lights_without(variant, scene, f, e, pieces, wide.map_index[rows])
        variants.append(variant)
        elements.append(e)
        scenes.append(edit_scene(scene, f, e.edit()) if e.kind == "obstacle" else scene)
    rows_light = pieces.light_row[wide.map_index[:ne]]
    for light in dict.fromkeys(int(x) for x in rows_light if x >= 0):  # lights seen
        mp = base.map.copy()
        lit = rows_light == light
        mp[lit, :, _LIGHT_COL : _LIGHT_COL + len(LightState)] = 0.0
        mp[lit, :, _LIGHT_COL + LightState.UNKNOWN] = 1.0
        variant = dataclasses.replace(base, map=mp)
        if cfg.route_lights:  # the route may pass another light's line instead
            e = Element("light", light, "")
            variant = _route_lights_without(variant, scene, f, e, pieces, wide.map_index[:ne])
        variants.append(variant)
        lane = int(scene.lights.lane_ids[light])
        state = LightState(int(scene.lights.state[light, f])).name.lower()
        elements.append(Element("light", light, f"light of lane {lane} ({state})"))
        scenes.append(scene)
    preds = planner.predict_features(scene, [f] * len(variants), variants)
    decided = [apply_policy(planner.policy, s, p) for s, p in zip(scenes, preds)]
    return _attribution(elements, decided)


def _attribute_scenes(planner, inp: FrameInput) -> Attribution:
    """`attribute` for a planner whose input is not known: each element of the scene within
    `SCOPE` (agents nearest first, then map groups, the route, static obstacles and lights
    of lanes in scope) taken out of the scene (`core.edits`), each variant predicted."""
    scene, f = inp.observed, inp.frame
    rows, polys = _scope(inp)
    ag = scene.agents
    elements = [
        Element(
            "agent",
            int(ag.ids[r]),
            f"agent {int(ag.ids[r])} ({AgentKind(int(ag.kind[r])).name.lower()})",
        )
        for r in rows
    ]
    groups = map_groups(scene)
    members: dict[int, list[int]] = {}
    for e in range(scene.map.num_polylines):
        members.setdefault(int(groups[e]), []).append(e)
    for g in dict.fromkeys(int(groups[e]) for e in polys):
        name = POLYLINE_NAMES[PolylineKind(int(scene.map.kind[g]))]
        elements.append(Element(name, g, f"{name} {g}", tuple(members[g])))
    if len(scene.route):
        elements.append(Element("route", 0, "route"))
    obs = scene.map.obstacles
    near = np.linalg.norm(obs[:, :2] - inp.sdv[:2], axis=-1) < SCOPE.map_radius
    elements += [
        Element("obstacle", int(o), f"static obstacle {int(o)}") for o in np.flatnonzero(near)
    ]
    lanes = set(int(x) for x in scene.map.lane_id[polys])
    for light, lane in enumerate(scene.lights.lane_ids):
        if int(lane) in lanes:
            state = LightState(int(scene.lights.state[light, f])).name.lower()
            elements.append(Element("light", light, f"light of lane {int(lane)} ({state})"))
    scenes = [scene] + [edit_scene(scene, f, e.edit()) for e in elements]
    return _attribution(elements, _decide_scenes(planner, inp, scenes))


def _decide_scenes(planner, inp: FrameInput, scenes: list[Scene]) -> list[FramePrediction]:
    """Each scene (`inp`'s, edited) predicted at `inp`'s frame and SDV state, and decided."""
    kw = {"sdv_states": [inp.sdv], "sdv_speeds": [inp.speeds]}
    return [planner.decide(s, planner.predict(s, [inp.frame], **kw)[0]) for s in scenes]


def _attribution(elements: list[Element], decided: list[FramePrediction]) -> Attribution:
    """The attribution from the decided predictions of the input (first) and of each
    element taken out."""
    b, rest = decided[0], decided[1:]
    n = b.num_plans
    colliders = [p.colliding_agent.copy() for p in rest]
    for k, e in enumerate(elements):  # ids of the obstacles after a removed one, as before
        if e.kind == "obstacle":
            c = colliders[k]
            later = (c <= -2 - e.ref) & (c > WALL_ID0)
            c[later] -= 1

    def stack(rows: list, dtype=np.float64) -> np.ndarray:  # (K, N), also for K = 0
        return np.stack(rows).astype(dtype) if rows else np.zeros((0, n), dtype)

    return Attribution(
        elements=tuple(elements),
        probs=stack([p.plan_probs for p in rest]),
        steps=stack([p.first_collision_step for p in rest], np.int64),
        colliders=stack(colliders, np.int64),
        costs=stack([p.costs for p in rest]),
        selected=np.array([p.selected for p in rest], np.int64),
        base_probs=b.plan_probs,
        base_steps=b.first_collision_step,
        base_colliders=b.colliding_agent,
        base_costs=b.costs,
        base_selected=b.selected,
        policy=b.policy,
        moved_m=stack([np.linalg.norm(p.plans_xy - b.plans_xy, axis=-1).mean(-1) for p in rest]),
    )


def _route_lights_without(
    feats: Features, scene: Scene, frame: int, e: Element, pieces, selected: np.ndarray
) -> Features:
    """`feats` (whose map rows are `selected` of `pieces`) with the route's light states as
    the scene without element `e` gives them (`FeatureConfig.route_lights`: the route's
    pieces carry the light of the stop line they pass, and taking out a lit lane or a light
    takes out a stop line, so a route piece then carries another light's or none)."""
    route = np.flatnonzero(pieces.kind == ROUTE)
    if not len(route):
        return feats
    edited = edit_scene(scene, frame, e.edit())
    rows = route_light_rows(edited, list(pieces.xy[route]))
    state = np.where(rows >= 0, edited.lights.state[np.maximum(rows, 0), frame], 0)
    at = {int(p): k for k, p in enumerate(route)}
    mp = feats.map.copy()
    for r, piece in enumerate(selected):
        if int(piece) in at:
            mp[r, :, _LIGHT_COL : _LIGHT_COL + len(LightState)] = 0.0
            mp[r, :, _LIGHT_COL + int(state[at[int(piece)]])] = 1.0
    return dataclasses.replace(feats, map=mp)


def _take(wide: Features, agent_rows: np.ndarray, map_rows: np.ndarray) -> Features:
    """The input holding rows `agent_rows` of `wide`'s agents and `map_rows` of its map."""
    return dataclasses.replace(
        wide,
        agents=wide.agents[agent_rows],
        agents_mask=wide.agents_mask[agent_rows],
        agent_index=wide.agent_index[agent_rows],
        map=wide.map[map_rows],
        map_mask=wide.map_mask[map_rows],
        map_index=wide.map_index[map_rows],
    )


# --- attention --------------------------------------------------------------------------


@torch.no_grad()
def plan_attention(planner, inp: FrameInput) -> tuple[np.ndarray, Features]:
    """(N, 1 + A + E) the last decoder layer's cross-attention of each plan query to the
    input tokens (the SDV, the agents, the map pieces; heads averaged; rows sum to 1), and
    the input they are over. Runs the torch model (attention weights are not exported)."""
    from core.errors import PlannerError
    from core.features import collate

    if ATTENTION not in getattr(planner, "capabilities", ()):
        raise PlannerError(f"{planner.name} has no attention to read (SafePathNet's decoder has)")
    feats = _featurize(planner, inp, planner.features)
    batch = collate([feats])
    layer = planner.model.decoder.layers[-1].multihead_attn
    seen: list[torch.Tensor] = []

    def pre(_mod, args, kwargs):
        kwargs["need_weights"] = True
        kwargs["average_attn_weights"] = True
        return args, kwargs

    def post(_mod, _args, out):
        seen.append(out[1])

    h1 = layer.register_forward_pre_hook(pre, with_kwargs=True)
    h2 = layer.register_forward_hook(post)
    try:
        planner.model.heads(batch)
    finally:
        h1.remove()
        h2.remove()
    n = planner.model.cfg.num_plans
    tokens = 1 + len(feats.agent_index) + len(feats.map_index)
    return seen[0][0, :n, :tokens].double().numpy(), feats


def element_attention(planner, inp: FrameInput, att: Attribution, plan: int) -> np.ndarray:
    """(K,) the attention plan `plan`'s query pays each element of `att` (a map element's:
    the sum over its pieces; a light's: nan, a light is no token of its own)."""
    w, feats = plan_attention(planner, inp)
    w = w[plan]
    a = len(feats.agent_index)
    ids = inp.observed.agents.ids[feats.agent_index]
    pieces = planner._pieces(inp.observed)
    kind, source = pieces.kind[feats.map_index], pieces.source[feats.map_index]
    out = np.full(len(att.elements), np.nan)
    for k, e in enumerate(att.elements):
        if e.kind == "agent":
            out[k] = w[1 + int(np.flatnonzero(ids == e.ref)[0])]
        elif e.kind != "light":
            out[k] = w[1 + a + np.flatnonzero(_group(e, kind, source))].sum()
    return out


def _group(e: Element, kind: np.ndarray, source: np.ndarray) -> np.ndarray:
    """(E,) bool: the pieces (of kinds `kind`, cut from `source`) of map element `e`."""
    if e.kind == "route":
        return kind == ROUTE
    if e.kind == "obstacle":
        return (kind == OBSTACLE) & (source == e.ref)
    return (kind >= 0) & np.isin(source, np.asarray(e.polylines, np.int64))


def attention_agreement(planner, inp: FrameInput, att: Attribution, plan: int | None = None):
    """Spearman's rank correlation between attention and removal influence over the
    elements that are tokens (lights left out), or nan where fewer than 3 elements vary."""
    from scipy.stats import spearmanr

    k = att.base_selected if plan is None else plan
    w = element_attention(planner, inp, att, k)
    inf = att.influence(k)
    ok = np.isfinite(w)
    if ok.sum() < 3 or np.ptp(inf[ok]) == 0 or np.ptp(w[ok]) == 0:
        return float("nan")
    return float(spearmanr(w[ok], inf[ok]).statistic)


# --- how far from another choice --------------------------------------------------------


@dataclass(frozen=True)
class Margin:
    """The smallest change of one agent, of one kind, that changes the chosen plan.

    kind:    "ahead" (a shift along its heading, m; negative: back), "left" (sideways, m;
             negative: right) or "speed" (m/s).
    amount:  the change that changes the choice (signed); None if none within the search.
    below:   the largest change found not to change it (same sign), so the boundary lies
             in (below, amount].
    plan:    the plan chosen at `amount`; chosen the plan chosen unchanged.
    """

    agent_id: int
    kind: str
    amount: float | None
    below: float
    plan: int
    chosen: int

    def text(self) -> str:
        if self.amount is None:
            return (
                f"no {self.kind} change of agent {self.agent_id} in the search changes the choice"
            )
        a = self.amount
        what = {
            "ahead": f"{abs(a):.1f} m further {'ahead' if a > 0 else 'back'}",
            "left": f"{abs(a):.1f} m further {'left' if a > 0 else 'right'}",
            "speed": f"{abs(a):.1f} m/s {'faster' if a > 0 else 'slower'}",
        }[self.kind]
        return f"the choice changes to plan {self.plan} if agent {self.agent_id} were {what}"


MARGIN_RANGE = {"ahead": 10.0, "left": 4.0, "speed": 8.0}  # m, m, m/s searched each way
MARGIN_GRID = 16  # grid points each way
MARGIN_TOL = {"ahead": 0.05, "left": 0.05, "speed": 0.05}  # the bisection's end


def _shift(kind: str, agent_id: int, x: float) -> ShiftAgent:
    return ShiftAgent(
        agent_id,
        ahead=x if kind == "ahead" else 0.0,
        left=x if kind == "left" else 0.0,
        speed=x if kind == "speed" else 0.0,
    )


def choices_with(planner, inp: FrameInput, edits: list[Edit]) -> list[FramePrediction]:
    """The decided prediction of `inp` with each edit of `edits` made alone, one batch."""
    scene, f = inp.observed, inp.frame
    scenes = [edit_scene(scene, f, e) for e in edits]
    if not _network_input(planner):
        return _decide_scenes(planner, inp, scenes)
    cfg = planner.features
    feats = [featurize(s, f, cfg, planner._pieces(s), inp.sdv, inp.speeds) for s in scenes]
    preds = planner.predict_features(scene, [f] * len(feats), feats)
    return [apply_policy(planner.policy, s, p) for s, p in zip(scenes, preds)]


def decision_margin(planner, inp: FrameInput, agent_id: int, chosen: int) -> list[Margin]:
    """For agent `agent_id`: per kind of change (ahead, left, speed) the smallest one, in
    either direction, that changes the chosen plan `chosen`: a grid of changes each way in
    one batch, then bisection between the last grid change that keeps the choice and the
    first that changes it, both directions of every kind together."""
    if isinstance(planner.policy, FixedExpert):
        return []  # a fixed expert's choice depends on nothing in the scene
    row = int(np.flatnonzero(inp.observed.agents.ids == agent_id)[0])
    v_now = float(inp.observed.agents.speed[row, inp.frame])
    searches = []  # (kind, sign, grid)
    for kind, hi in MARGIN_RANGE.items():
        for sign in (1.0, -1.0):
            top = min(hi, v_now) if kind == "speed" and sign < 0 else hi
            if top > 0:
                searches.append(
                    (kind, sign, sign * np.linspace(top / MARGIN_GRID, top, MARGIN_GRID))
                )
    edits = [_shift(k, agent_id, float(x)) for k, _, grid in searches for x in grid]
    got = choices_with(planner, inp, edits) if edits else []
    # per search: the interval (lo, hi] where the choice first changes
    brackets, j = [], 0
    for kind, sign, grid in searches:
        sel = [p.selected for p in got[j : j + len(grid)]]
        j += len(grid)
        first = next((i for i, s in enumerate(sel) if s != chosen), None)
        if first is None:
            brackets.append([kind, sign, None, None, chosen])
        else:
            brackets.append([kind, sign, 0.0 if first == 0 else float(grid[first - 1]),
                             float(grid[first]), sel[first]])  # fmt: skip
    while True:
        open_ = [b for b in brackets if b[3] is not None and abs(b[3] - b[2]) > MARGIN_TOL[b[0]]]
        if not open_:
            break
        mids = [(b[2] + b[3]) / 2 for b in open_]
        res = choices_with(planner, inp, [_shift(b[0], agent_id, m) for b, m in zip(open_, mids)])
        for b, m, p in zip(open_, mids, res):
            if p.selected != chosen:
                b[3], b[4] = m, p.selected
            else:
                b[2] = m
    best: dict[str, Margin] = {}
    for kind, _sign, lo, hi, plan in brackets:
        m = Margin(agent_id, kind, hi, 0.0 if lo is None else lo, plan, chosen)
        old = best.get(kind)
        if old is None or (hi is not None and (old.amount is None or abs(hi) < abs(old.amount))):
            best[kind] = m
    return [best[k] for k in MARGIN_RANGE if k in best]


# --- a whole run ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RunExplanation:
    """Per frame of a run: the chosen plan's removal attribution per agent and the input's
    cut (what `spn-viz record --explain` logs).

    influence:   (A, F) float64 each scene agent's influence on the chosen plan (`Attribution.
                 influence`), nan where it is not in the input.
    flips:       (A, F) bool, taking the agent out changes the choice.
    cut:         (A, F) bool, the agent is observed but cut from the input.
    agents_in, agents_cut, pieces_in, pieces_cut: (F,) int counts (cut: by the caps or
                 beyond the radii).
    why:         F lines: the three elements the choice depends on most, e.g.
                 `agent 12 (vehicle) 0.081 flips; lane 3 0.020; route 0.011`.
    summary:     F lines, `InputView.summary`.
    """

    influence: np.ndarray
    flips: np.ndarray
    cut: np.ndarray
    agents_in: np.ndarray
    agents_cut: np.ndarray
    pieces_in: np.ndarray
    pieces_cut: np.ndarray
    why: tuple[str, ...]
    summary: tuple[str, ...]


def why_line(att: Attribution, top: int = 3, plan: int | None = None) -> str:
    """The `top` elements plan `plan` (the chosen) depends on most, with their influence."""
    inf = att.influence(plan)
    parts = [
        f"{att.elements[k].label} {inf[k]:.3f}" + (" flips" if att.flips[k] else "")
        for k in att.ranked(plan)[:top]
    ]
    return "; ".join(parts) or "no input element"


def explain_run(planner, run, progress=None) -> RunExplanation:
    """`attribute` and `input_view` at every frame of `run` (`planner` the one that ran it,
    its policy deciding). `progress` is called with 1 a frame."""
    from core.sim import run_input

    ids = run.scene.agents.ids
    a, f = len(ids), len(run.frames)
    influence, flips, cut = np.full((a, f), np.nan), np.zeros((a, f), bool), np.zeros((a, f), bool)
    counts = np.zeros((4, f), np.int64)
    why, summary = [], []
    row = {int(x): r for r, x in enumerate(ids)}
    for i, pred in enumerate(run.predictions):
        inp = run_input(run, i, planner.sdv_history)
        att = attribute(planner, inp)
        view = input_view(planner, inp, pred)
        inf = att.influence()
        for k, e in enumerate(att.elements):
            if e.kind == "agent":
                influence[row[e.ref], i] = inf[k]
                flips[row[e.ref], i] = att.flips[k]
        for x in (*view.cut_cap, *view.cut_far):
            cut[row[int(x)], i] = True
        counts[:, i] = (
            len(view.agent_ids),
            len(view.cut_cap) + len(view.cut_far),
            len(view.pieces),
            len(view.pieces_cap) + view.pieces_far,
        )
        why.append(why_line(att))
        summary.append(view.summary())
        if progress is not None:
            progress(1)
    return RunExplanation(influence, flips, cut, *counts, tuple(why), tuple(summary))
