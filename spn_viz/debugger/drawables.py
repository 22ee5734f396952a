"""What one frame of the debugger draws: a pure function of the tab's state, the frame's
prediction and the view options (`frame_drawables`), with no browser and no panel.

Everything is in scene coordinates (world metres minus `origin`, the scene's first SDV
position) with its height, batched per layer as the viser sink sends it. Colours are the
ones a person should see (`spn_viz.look`'s); `line_colour` turns each line colour into what
a sink must send for it to show so (the viser sink passes `spn_viz.display.line_rgb`; tests
keep the identity and read the colours as seen).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.policy import checked_boxes, collision_name, plan_boxes
from core.prediction import FramePrediction
from core.scene import AgentKind, Scene
from spn_viz import look
from spn_viz.cache import BoundedCache
from spn_viz.debugger.geometry import (
    Colour,
    blend,
    circle,
    identity,
    outline,
    paint,
    segments,
    thin_dots,
)
from spn_viz.debugger.state import State, ViewOptions

KIND_TABLE = np.array([look.KIND_RGB[k] for k in sorted(AgentKind)], np.uint8)
HEIGHT_TABLE = np.array([look.HEIGHT[k] for k in sorted(AgentKind)], np.float64)
CUE_RGB = np.array([20, 20, 20], np.uint8)  # the heading chevrons on box tops
MARK_Z = 2.2  # collision markers, above every box (the tallest is 1.6 m)
OUTLINE_Z, PLAN_Z, SELECTED_Z, DOT_Z, PRED_Z, LIGHT_Z = 2.2, 0.15, 0.2, 0.3, 0.1, 0.05
LABEL_Z = 2.5


@dataclass(frozen=True)
class Lines:
    """One batch of line segments: (S, 2, 3) float32 ends, (S, 2, 3) uint8 colours."""

    points: np.ndarray
    colors: np.ndarray

    @staticmethod
    def empty() -> Lines:
        return Lines(np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8))

    @staticmethod
    def join(*parts: Lines) -> Lines:
        return Lines(
            np.concatenate([p.points for p in parts]), np.concatenate([p.colors for p in parts])
        )


@dataclass(frozen=True)
class Label:
    """A label in the scene: its text, the world point it belongs to, the agent it names
    (-1: the chosen plan's label, at the plan's end), and which side of the point the text
    lies on: below it (`"top-left"`, the text's corner at the point) for the plan, above
    (`"bottom-left"`) for an agent, so that a plan ending at an agent's box does not print
    its label over the agent's (viser's anchor names)."""

    text: str
    world_xy: np.ndarray
    agent: int
    anchor: str = "bottom-left"


@dataclass(frozen=True)
class Outline:
    """A box the collision inspector outlines: `role` (`inspect_sdv` or `inspect_agent`)
    and the world box (x, y, yaw, length, width) exactly as the check saw it."""

    role: str
    box: np.ndarray


@dataclass(frozen=True)
class FrameDrawables:
    """Everything one frame draws, in scene coordinates.

    box_positions (K, 3), box_scales (K, 3), box_wxyzs (K, 4), box_rgb (K, 3) uint8,
    box_opacity (K,): the agents, then the SDV, the logged SDV and the compare ghost (and,
    for a re-simulation of an edited scene, the agents its edits added, in the ghost's colour).
    agent_boxes (A, 5) world and agent_ids (A,): the agents drawn (what a click picks).
    plans, selected_under, selected, predictions, lights, overlays (collision rings, the
    inspector's outlines, heading cues, the ghost's plan): line layers.
    dots (D, 3) / dot_rgb (D, 3): a dot every second along each shown plan.
    hits (C, 3) / hit_rgb (C, 3): where the shown plans' first collisions touch.
    outlined: the inspector's boxes; collisions: the shown plans' first collisions;
    every_collision: every plan's, shown or not (what the plans table lists).
    labels: the chosen plan's and the named agents' labels.
    follow: (centre world xy, heading, metres top to bottom) of the follow camera.
    """

    box_positions: np.ndarray
    box_scales: np.ndarray
    box_wxyzs: np.ndarray
    box_rgb: np.ndarray
    box_opacity: np.ndarray
    agent_boxes: np.ndarray
    agent_ids: np.ndarray
    plans: Lines
    selected_under: Lines
    selected: Lines
    predictions: Lines
    lights: Lines
    overlays: Lines
    dots: np.ndarray
    dot_rgb: np.ndarray
    hits: np.ndarray
    hit_rgb: np.ndarray
    outlined: tuple[Outline, ...]
    collisions: tuple[look.Collision, ...]
    every_collision: tuple[look.Collision, ...]
    labels: tuple[Label, ...]
    follow: tuple[np.ndarray, float, float]


def plan_layers(
    scene: Scene,
    pred: FramePrediction,
    sdv: np.ndarray,
    origin: np.ndarray,
    line_colour: Colour = identity,
    memo: BoundedCache | None = None,
):
    """(PlansLook, the SDV's boxes along each plan, the agents' boxes as checked, the plans'
    segments and colours) of one prediction: 0.5 ms, so computed once per prediction,
    origin and colour transform (in `memo`, shared by every tab showing the prediction)."""
    key = ("plans", id(pred), *np.asarray(origin, np.float64).tolist(), id(line_colour))
    hit = memo.get(key) if memo is not None else None
    if hit is None or hit[0] is not pred:
        pl = look.plans_look(scene, pred, sdv[:2])
        t1 = pl.xy.shape[1] - 1
        xy = pl.xy - origin
        d = pl.dots.shape[1]
        drawn = {
            "plan_seg": segments(xy, PLAN_Z),
            "plan_col": paint(line_colour(blend(pl.rgb, pl.alpha)), t1),
            "sel_seg": segments(xy, SELECTED_Z),
            "sel_col": paint(line_colour(pl.rgb), t1),
            "dots": np.concatenate([pl.dots - origin, np.full((*pl.dots.shape[:2], 1), DOT_Z)], -1),
            "dot_col": np.repeat(pl.rgb[:, None], d, 1),
            "by_shown": {},  # what the shown plans draw, by the shown set (`_shown_plans`)
        }
        _shown_plans(pl, pred, np.ones(pred.num_plans, bool), drawn, origin, line_colour)
        hit = (pred, pl, plan_boxes(scene, pred), checked_boxes(scene, pred), drawn)
        if memo is not None:
            memo.put(key, hit)
    return hit[1:]


def prediction_layer(
    pred: FramePrediction,
    view: ViewOptions,
    origin: np.ndarray,
    line_colour: Colour = identity,
    memo: BoundedCache | None = None,
) -> Lines:
    """The agent predictions that pass the view's filter (violet, opacity by probability):
    every mode's segments are made once per prediction (in `memo`), a filter selects."""
    if not view.predictions or pred.agent_probs.size == 0:
        return Lines.empty()
    seg, col, t1 = prediction_segments(pred, origin, line_colour, memo)
    keep = np.repeat(look.prediction_mask(pred, view.modes, view.floor).reshape(-1), t1)
    return Lines(seg[keep], col[keep])


def prediction_segments(
    pred: FramePrediction,
    origin: np.ndarray,
    line_colour: Colour = identity,
    memo: BoundedCache | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(segments, colours, segments per mode) of every agent mode, agent by agent, mode by
    mode: made once per prediction and origin (in `memo`)."""
    key = ("pred", id(pred), *np.asarray(origin, np.float64).tolist(), id(line_colour))
    hit = memo.get(key) if memo is not None else None
    if hit is None or hit[0] is not pred:
        pr = look.predictions_look(pred, "all", -np.inf)  # every mode, agent by agent
        rgb = blend(np.tile(look.ROLE_RGB["prediction"], (len(pr.prob), 1)), pr.alpha)
        t1 = pr.xy.shape[1] - 1
        hit = (pred, segments(pr.xy - origin, PRED_Z), paint(line_colour(rgb), t1), t1)
        if memo is not None:
            memo.put(key, hit)
    return hit[1:]


def _labels(
    scene: Scene, pred: FramePrediction, important: dict, boxes: np.ndarray, ids: np.ndarray
) -> tuple[Label, ...]:
    """The chosen plan at its end (which plan, its probability, its first predicted
    collision, the light it holds at), then each agent in `important` ({id: why}) at its
    own box."""
    out = []
    k = pred.selected
    if k >= 0:
        t = pred.plans_xy.shape[1]
        step = int(pred.first_collision_step[k])
        hit = f", collides at {(step + 1) * scene.dt:.1f} s" if step < t else ", clear"
        text = f"chosen: plan {k}, p {pred.plan_probs[k]:.2f}{hit}{look.hold_text(scene, pred, k)}"
        out.append(Label(text, pred.plans_xy[k, -1].copy(), -1, "top-left"))
    for aid, why in important.items():
        j = np.flatnonzero(ids == aid)
        if j.size:
            who = str(aid) if aid >= 0 else collision_name(int(aid))
            out.append(Label(f"{who} {why}", boxes[int(j[0]), :2].copy(), int(aid)))
    return tuple(out)


@dataclass(frozen=True)
class ShownPlans:
    """What the shown plans of one prediction draw: their lines, the chosen one's (and its
    underlay), the dots (one per place), their first collisions marked (a ring and a dot
    where the boxes meet)."""

    plans: Lines
    selected_under: Lines
    selected: Lines
    dots: np.ndarray
    dot_rgb: np.ndarray
    collisions: tuple[look.Collision, ...]
    hits: np.ndarray
    hit_rgb: np.ndarray
    rings: Lines


def _shown_plans(
    pl: look.PlansLook,
    pred: FramePrediction,
    shown: np.ndarray,
    drawn: dict,
    origin: np.ndarray,
    line_colour: Colour,
) -> ShownPlans:
    """`ShownPlans` of the (N,) shown plans, kept in the prediction's `drawn` by the shown
    set: with every plan shown it is computed ahead (`plan_layers`), a scrub looks it up.
    A hidden expert draws nothing, chosen or not (no line, underlay, dots, marker)."""
    memo, key = drawn["by_shown"], shown.tobytes()
    hit = memo.get(key)
    if hit is not None:
        return hit
    vis = np.flatnonzero(shown)
    t1 = pl.xy.shape[1] - 1
    seg_idx = (vis[:, None] * t1 + np.arange(t1)[None]).reshape(-1)
    sel = pl.selected
    sel_idx = sel * t1 + np.arange(t1 if sel >= 0 and shown[sel] else 0)
    selected = Lines(drawn["sel_seg"][sel_idx], drawn["sel_col"][sel_idx])
    under = Lines(
        selected.points, paint(line_colour(np.array(look.ROLE_RGB["selected_plan"])), len(sel_idx))
    )
    # dots: the chosen plan's all; another's only where no plan before it (the chosen, then
    # by probability) has a dot and clear of the chosen path: where plans run together, one
    order = sorted(vis.tolist(), key=lambda k: (k != sel, -float(pred.plan_probs[k])))
    path = pl.xy[sel] if sel >= 0 and shown[sel] else None
    keep = thin_dots(pl.dots, order, path)[vis]
    hits = tuple(c for c in pl.collisions if shown[c.plan])
    # first collisions marked where the boxes meet, above the boxes: a ring and a dot
    contact = np.array([c.contact for c in hits]).reshape(-1, 2) - origin
    rings = circle(contact, 0.6, MARK_Z)
    out = ShownPlans(
        plans=Lines(drawn["plan_seg"][seg_idx], drawn["plan_col"][seg_idx]),
        selected_under=under,
        selected=selected,
        dots=drawn["dots"][vis][keep].reshape(-1, 3).astype(np.float32),
        dot_rgb=drawn["dot_col"][vis][keep].reshape(-1, 3).astype(np.uint8),
        collisions=hits,
        hits=np.c_[contact, np.full(len(hits), MARK_Z)].astype(np.float32),
        hit_rgb=np.tile(np.array(look.ROLE_RGB["collision"], np.uint8), (len(hits), 1)),
        rings=Lines(rings, paint(line_colour(np.array(look.ROLE_RGB["collision"])), len(rings))),
    )
    if len(memo) > 8:  # a few shown sets a prediction (the presets, a box ticked)
        memo.clear()
    memo[key] = out
    return out


CUT_OPACITY = 0.35  # an agent cut from the network's input
TOP_LABELS = 3  # the most influential agents labelled with their influence
WHY_Z = 0.25
WHY_RGB = {  # the input's radii, the map pieces the cap cut, the element picked in the list
    "radius": (110, 110, 130),
    "capped": (170, 120, 60),
    # the selection's yellow: its teal before was plan 7's cyan (3.5 apart)
    "highlight": look.ROLE_RGB["selected_agent"],
}


def ghost_index(st: State) -> int | None:
    """The compare ghost's index at the frame shown (it may start later than the run, a
    re-simulation from a frame does), None where it draws nothing: no ghost, a what-if
    shown, or a frame before the ghost's first."""
    g = st.compare
    if g is None or st.editing or st.frame < int(g.frames[0]):
        return None
    return int(min(st.frame - int(g.frames[0]), len(g.frames) - 1))


def why_layer(why, origin: np.ndarray, line_colour: Colour = identity) -> Lines:
    """The Why tab's lines: the input's two radii around the SDV, the map pieces the cap
    cut (dashed), the map element picked in the list."""
    parts = []
    if why.centre is not None:
        for r in why.radii:
            if r > 0:
                ring = circle(np.asarray(why.centre)[None] - origin, r, WHY_Z, n=96)
                parts.append(
                    Lines(ring, paint(line_colour(np.array(WHY_RGB["radius"])), len(ring)))
                )
    if why.capped is not None and len(why.capped):
        seg = segments(np.asarray(why.capped) - origin, WHY_Z)  # (C * (P-1), 2, 3)
        seg = seg[::2]  # every other segment: dashed
        parts.append(Lines(seg, paint(line_colour(np.array(WHY_RGB["capped"])), len(seg))))
    if why.highlight is not None and len(why.highlight) >= 2:
        seg = segments((np.asarray(why.highlight) - origin)[None], WHY_Z + 0.05)
        parts.append(Lines(seg, paint(line_colour(np.array(WHY_RGB["highlight"])), len(seg))))
    return Lines.join(Lines.empty(), *parts)


def frame_drawables(
    st: State,
    pred: FramePrediction,
    view: ViewOptions,
    origin: np.ndarray,
    lights: tuple[np.ndarray, np.ndarray] | None = None,
    line_colour: Colour = identity,
    memo: BoundedCache | None = None,
) -> FrameDrawables:
    """What scene frame `st.frame` of the tab's run (or its what-if) draws under `view`.
    `lights` is `look.light_geometry` of the run's scene (computed once per scene)."""
    run, idx, f = st.run, st.index(), st.frame
    origin = np.asarray(origin, np.float64)
    whatif = st.editing
    scene, sdv = st.shown_scene(), st.shown_sdv()
    ag = scene.agents
    if whatif:
        a_xy, a_yaw, a_ok = ag.xy[:, f], ag.yaw[:, f], ag.valid[:, f]
    else:
        a_xy, a_yaw, a_ok = run.agents_xy[:, idx], run.agents_yaw[:, idx], run.agents_valid[:, idx]
    size = run.scene.sdv.size[0]
    ids = ag.ids[a_ok]
    agent_boxes = np.c_[a_xy[a_ok], a_yaw[a_ok], ag.size[a_ok]]
    kinds = ag.kind[a_ok]
    # boxes: agents, SDV, logged SDV, compare ghost
    rgb = KIND_TABLE[kinds].copy()
    alpha = np.ones(len(ids))
    why = view.why
    if why is not None:  # the Why tab: agents by removal influence, those cut greyed
        if why.influence is not None:
            has = np.array([int(a) in why.influence for a in ids], bool)
            vals = np.array([why.influence.get(int(a), 0.0) for a in ids])
            if has.any():
                rgb[has] = look.influence_rgb(vals[has])
        cut = np.isin(ids, np.asarray(why.cut, np.int64))
        rgb[cut], alpha[cut] = look.CUT_RGB, CUT_OPACITY
    rgb[ids == st.selected_agent] = look.ROLE_RGB["selected_agent"]
    boxes, cols, alphas, hs = [agent_boxes], [rgb], [alpha], [HEIGHT_TABLE[kinds]]
    log_xy, log_yaw = run.scene.sdv.xy[0, f], run.scene.sdv.yaw[0, f]
    extra = [((sdv[0], sdv[1], sdv[2]), look.ROLE_RGB["sdv"], 1.0, 1.6)]
    extra.append(((log_xy[0], log_xy[1], log_yaw), look.ROLE_RGB["log_ghost"], 0.3, 1.5))
    gi = ghost_index(st)
    if gi is not None:
        g = st.compare
        c = g.sdv[gi]
        extra.append(((c[0], c[1], c[2]), look.ROLE_RGB["compare_ghost"], 0.45, 1.55))
        # a re-simulation of an edited scene: the agents its edits added, in its colour
        gag = g.scene.agents
        added = np.flatnonzero(~np.isin(gag.ids, ag.ids) & g.agents_valid[:, gi])
        ghost_added = [
            (np.r_[g.agents_xy[r, gi], g.agents_yaw[r, gi], gag.size[r]], HEIGHT_TABLE[int(gag.kind[r])],
             int(gag.ids[r]))
            for r in added
        ]  # fmt: skip
    else:
        ghost_added = []
    for (x, y, yaw), c, a, h in extra:
        boxes.append(np.array([[x, y, yaw, size[0], size[1]]]))
        cols.append(np.array([c], np.uint8))
        alphas.append(np.array([a]))
        hs.append(np.array([h]))
    for box, h, _ in ghost_added:
        boxes.append(box[None])
        cols.append(np.array([look.ROLE_RGB["compare_ghost"]], np.uint8))
        alphas.append(np.array([0.45]))
        hs.append(np.array([h]))
    bx, hz = np.concatenate(boxes), np.concatenate(hs)
    bx_scene = bx.copy()
    bx_scene[:, :2] -= origin
    # plans: a hidden expert draws nothing, chosen or not (no line, underlay, dots, marker)
    pl, sdv_boxes, (checked, checked_ids), drawn = plan_layers(
        scene, pred, sdv, origin, line_colour, memo
    )
    n = pred.num_plans
    shown = np.array([view.shown[k] if k < len(view.shown) else True for k in range(n)])
    sp = _shown_plans(pl, pred, shown, drawn, origin, line_colour)
    hits = sp.collisions
    # inspector (its tab open): the SDV on plan k at step s, and the colliding agent's box
    # as checked
    k, s_ = min(view.inspect_plan, n - 1), view.inspect_step
    outlined: list[Outline] = []
    if view.inspecting and shown[k]:
        outlined.append(Outline("inspect_sdv", sdv_boxes[k, s_].copy()))
        if pred.colliding_agent[k] != -1:
            j = int(np.flatnonzero(checked_ids == pred.colliding_agent[k])[0])
            outlined.append(Outline("inspect_agent", checked[j, s_].copy()))
    ob = np.array([o.box for o in outlined]).reshape(-1, 5)
    ob[:, :2] -= origin
    out_rgb = np.array([look.ROLE_RGB[o.role] for o in outlined], np.uint8).reshape(-1, 3)
    out_lines = Lines(outline(ob, OUTLINE_Z), paint(line_colour(out_rgb), 4))
    # traffic lights: a bar across each controlled lane's end in its light's colour
    bars, rows = lights if lights is not None else look.light_geometry(run.scene)
    if len(bars):
        bar_lines = Lines(
            segments(bars - origin, LIGHT_Z),
            paint(line_colour(look.light_colours(scene, rows, f)), 1),
        )
    else:
        bar_lines = Lines.empty()
    # heading cues on each box's top
    cues = look.heading_cue(bx_scene)
    if len(cues):
        cue_seg = np.concatenate([segments(cues[:, :2], 0), segments(cues[:, 1:], 0)], 0)
        cue_seg[..., 2] = np.tile(hz + 0.02, 2)[:, None]
    else:
        cue_seg = np.zeros((0, 2, 3), np.float32)
    cue_lines = Lines(cue_seg, paint(line_colour(CUE_RGB), len(cue_seg)))
    # the compare ghost's chosen plan at this frame (magenta), beside this run's
    ghost = Lines.empty()
    if gi is not None and st.compare.predictions:
        gp = st.compare.predictions[gi]
        line = np.r_[st.compare.sdv[gi][None, :2], gp.plans_xy[gp.selected]]
        seg = segments((line - origin)[None], 0.1)
        ghost = Lines(seg, paint(line_colour(np.array(look.ROLE_RGB["compare_ghost"])), len(seg)))
    why_lines = why_layer(why, origin, line_colour) if why is not None else Lines.empty()
    # labels: colliding agents, the selected agent, this frame's event agents
    important = {c.agent_id: "collides" for c in hits}
    if st.selected_agent >= 0:
        important.setdefault(st.selected_agent, "selected")
    if why is not None:  # cut from the input, yet in the chosen plan's way: said
        for aid in why.in_path:
            important[int(aid)] = "cut from the input, in the plan's way"
    if why is not None and why.influence:  # the most influential agents, by their number
        top = sorted(why.influence.items(), key=lambda kv: -kv[1])[:TOP_LABELS]
        for aid, v in top:
            if v > 0:
                important.setdefault(aid, f"influence {v:.3f}")
    for e in run.events:
        if e.agent >= 0 and e.start <= f <= e.end:
            important.setdefault(e.agent, e.kind.replace("_", " "))
    return FrameDrawables(
        box_positions=np.c_[bx_scene[:, :2], hz / 2].astype(np.float32),
        box_scales=np.c_[bx[:, 3:5], hz].astype(np.float32),
        box_wxyzs=look.quat_wxyz(bx[:, 2]).astype(np.float32),
        box_rgb=np.concatenate(cols).astype(np.uint8),
        box_opacity=np.concatenate(alphas).astype(np.float32),
        agent_boxes=agent_boxes,
        agent_ids=ids,
        plans=sp.plans,
        selected_under=sp.selected_under,
        selected=sp.selected,
        predictions=prediction_layer(pred, view, origin, line_colour, memo),
        lights=bar_lines,
        overlays=Lines.join(sp.rings, out_lines, cue_lines, ghost, why_lines),
        dots=sp.dots,
        dot_rgb=sp.dot_rgb,
        hits=sp.hits,
        hit_rgb=sp.hit_rgb,
        outlined=tuple(outlined),
        collisions=hits,
        every_collision=pl.collisions,
        labels=_labels(scene, pred, important, agent_boxes, ids)
        + tuple(Label(f"{aid} added (ghost)", box[:2].copy(), aid) for box, _, aid in ghost_added),
        follow=look.follow_view(sdv, pl.xy),
    )
