"""Rerun recordings of simulated runs: one `log_*` function per stream, logged column-wise.

Entity layout (all positions relative to the scene origin: the SDV's first simulated
position, so coordinates stay small):
- /world/map/<kind>        static line strips per polyline kind; /world/map/obstacles boxes;
  /world/map/lights        per frame, a point per controlled lane coloured by its state
- /world/agents            agent boxes (class ids per kind, labels "id kind")
- /world/sdv               the simulated SDV (a transform per frame, its box below it)
- /world/sdv_log           the logged SDV as a ghost box
- /world/plans             the N plans per frame, a colour per expert, width and alpha by
                           probability, labels "k: p=0.31 t=17"; /world/plans/selected
- /world/predictions       every agent's M trajectories, alpha by probability
- /world/collisions/markers  per plan with a predicted collision, a point at its first
                           collision step; /world/collisions/agents the colliding agent's
                           predicted box at that step
- /metrics/plan_prob, /metrics/plan_cost  one series per expert; /metrics/selected;
  /metrics/sdv/{speed,accel,jerk}
- /events                  a text-log entry per metric event
- /runs/<name>/...         further runs (e.g. every fixed expert): SDV box and selected plan
- with an explanation (`record --explain`, `core.explain.explain_run`):
  /world/influence         the input's agents coloured by their removal influence on the
                           chosen plan (grey none, teal most), labels "id: influence";
  /world/cut               the agents observed but cut from the input (grey);
  /explain/influence/agent_<id>  each agent's influence series; /explain/input/* the
                           input's counts; /explain/why the elements the choice depends on
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from core.fileio import atomic_path
from core.metrics import Event
from core.policy import collision_name
from core.scene import AgentKind, LightState, PolylineKind
from core.sim import Run
from spn_viz import look
from spn_viz.look import HEIGHT, KIND_RGB, LIGHT_RGB, MAP_RGB, ROLE_RGB, expert_rgb

FRAME, SIM_TIME = "frame", "sim_time"
LIGHT_COLOURS = LIGHT_RGB
EVENT_LEVEL = {
    "error": rr.TextLogLevel.ERROR,
    "warning": rr.TextLogLevel.WARN,
    "info": rr.TextLogLevel.INFO,
}


def entity_name(policy: str) -> str:
    return policy.replace(":", "_").replace(".", "_")


@dataclass(frozen=True)
class Frames:
    """The time indexes of one run."""

    frames: np.ndarray
    dt: float

    def indexes(self):
        return [
            rr.TimeColumn(FRAME, sequence=self.frames),
            rr.TimeColumn(SIM_TIME, duration=self.frames * self.dt),
        ]


def _xyz(xy: np.ndarray, z: float, origin: np.ndarray) -> np.ndarray:
    return np.concatenate([xy - origin, np.full((*xy.shape[:-1], 1), z)], -1)


_quat_z = look.quat_xyzw


def log_map(rec: rr.RecordingStream, run: Run, origin: np.ndarray) -> None:
    m = run.scene.map
    for kind in PolylineKind:
        idx = np.flatnonzero(m.kind == kind)
        if idx.size == 0:
            continue
        strips = [_xyz(m.polyline(e), 0.0, origin) for e in idx]
        radius = 0.15 if kind in (PolylineKind.STOP_LINE, PolylineKind.CROSSWALK) else 0.06
        rec.log(
            f"/world/map/{kind.name.lower()}",
            rr.LineStrips3D(strips, colors=MAP_RGB[kind], radii=radius),
            static=True,
        )
    if len(run.scene.route) >= 2:
        rec.log(
            "/world/map/route",
            rr.LineStrips3D(
                [_xyz(run.scene.route, 0.02, origin)], colors=(60, 160, 255, 120), radii=0.5
            ),
            static=True,
        )
    obs = m.obstacles
    if len(obs):
        rec.log(
            "/world/map/obstacles",
            rr.Boxes3D(
                centers=_xyz(obs[:, :2], 0.5, origin),
                half_sizes=np.c_[obs[:, 3:5] / 2, np.full(len(obs), 0.5)],
                quaternions=_quat_z(obs[:, 2]),
                colors=(255, 120, 0),
            ),
            static=True,
        )


def log_lights(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    sc = run.scene
    if not sc.lights.lane_ids.size:
        return
    ends = {}
    for e in np.flatnonzero(sc.map.kind == PolylineKind.LANE_CENTER):
        ends[int(sc.map.lane_id[e])] = sc.map.polyline(e)[-1]
    rows = [k for k, lane in enumerate(sc.lights.lane_ids) if int(lane) in ends]
    if not rows:
        return
    pos = np.stack([ends[int(sc.lights.lane_ids[k])] for k in rows])
    states = sc.lights.state[rows][:, run.frames].T  # (F, L)
    f = len(run.frames)
    colours = np.array([LIGHT_COLOURS[LightState(int(s))] for s in states.reshape(-1)], np.uint8)
    rec.send_columns(
        "/world/map/lights",
        indexes=fr.indexes(),
        columns=rr.Points3D.columns(
            positions=np.tile(_xyz(pos, 3.0, origin), (f, 1)),
            colors=colours,
            radii=np.full(f * len(rows), 0.8),
        ).partition(np.full(f, len(rows))),
    )


def log_agents(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    ag = run.scene.agents
    valid = run.agents_valid.T  # (F, A)
    fi, ai = np.nonzero(valid)
    kinds = ag.kind[ai]
    h = np.array([HEIGHT[AgentKind(int(k))] for k in kinds]) if len(kinds) else np.zeros(0)
    centers = np.c_[run.agents_xy[ai, fi] - origin, h / 2]
    half = np.c_[ag.size[ai] / 2, h / 2]
    labels = [f"{int(i)} {AgentKind(int(k)).name.lower()}" for i, k in zip(ag.ids[ai], kinds)]
    rec.send_columns(
        "/world/agents",
        indexes=fr.indexes(),
        columns=rr.Boxes3D.columns(
            centers=centers,
            half_sizes=half,
            quaternions=_quat_z(run.agents_yaw[ai, fi]),
            class_ids=kinds.astype(np.uint16),
            labels=labels,
        ).partition(valid.sum(1)),
    )


def log_sdv(
    rec,
    run: Run,
    fr: Frames,
    origin: np.ndarray,
    path: str = "/world/sdv",
    colour=ROLE_RGB["sdv"],
    label: str = "SDV",
) -> None:
    size = run.scene.sdv.size[0]
    rec.log(
        path,
        rr.Boxes3D(
            half_sizes=[[size[0] / 2, size[1] / 2, 0.8]],
            centers=[[0, 0, 0.8]],
            colors=[colour],
            labels=[label],
        ),
        static=True,
    )
    rec.send_columns(
        path,
        indexes=fr.indexes(),
        columns=rr.Transform3D.columns(
            translation=_xyz(run.sdv[:, :2], 0.0, origin), quaternion=_quat_z(run.sdv[:, 2])
        ),
    )


def log_sdv_log(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    sdv = run.scene.sdv
    f = run.frames
    size = sdv.size[0]
    rec.send_columns(
        "/world/sdv_log",
        indexes=fr.indexes(),
        columns=rr.Boxes3D.columns(
            centers=_xyz(sdv.xy[0, f], 0.8, origin),
            half_sizes=np.tile([size[0] / 2, size[1] / 2, 0.8], (len(f), 1)),
            quaternions=_quat_z(sdv.yaw[0, f]),
            colors=np.tile([200, 200, 200, 60], (len(f), 1)).astype(np.uint8),
        ).partition(np.ones(len(f), int)),
    )


def log_plans(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    preds = run.predictions
    n = preds[0].num_plans
    t = preds[0].plans_xy.shape[1]
    cols = expert_rgb(n)
    xy = np.stack([p.plans_xy for p in preds])  # (F, N, T, 2)
    prob = np.stack([p.plan_probs for p in preds])  # (F, N)
    step = np.stack([p.first_collision_step for p in preds])  # (F, N)
    rel = np.stack([look.plan_alpha(pr) for pr in prob])  # (F, N) in [0.35, 1]
    alpha = (255 * rel).astype(np.uint8)
    colours = np.concatenate(
        [np.broadcast_to(cols, (len(preds), n, 3)), alpha[..., None]], -1
    ).reshape(-1, 4)
    strips = list(_xyz(xy, 0.15, origin).reshape(-1, t, 3))
    sel_now = run.selected
    # one label per frame (on the selected plan), so labels never pile up
    labels = [
        (f"{k}: p={p:.2f} t̄={s + 1 if s < t else '—'}" if k == sel_now[i] else "")
        for i, (pr, st) in enumerate(zip(prob, step))
        for k, (p, s) in enumerate(zip(pr, st))
    ]
    rec.send_columns(
        "/world/plans",
        indexes=fr.indexes(),
        columns=rr.LineStrips3D.columns(
            strips=strips,
            colors=colours,
            radii=(0.05 + 0.2 * rel).reshape(-1),
            labels=labels,
        ).partition(np.full(len(preds), n)),
    )
    sel = run.selected
    rec.send_columns(
        "/world/plans/selected",
        indexes=fr.indexes(),
        columns=rr.LineStrips3D.columns(
            strips=list(_xyz(xy[np.arange(len(preds)), sel], 0.2, origin)),
            colors=np.tile([*ROLE_RGB["selected_plan"], 200], (len(sel), 1)).astype(np.uint8),
            radii=np.full(len(sel), 0.45),
        ).partition(np.ones(len(preds), int)),
    )


def log_predictions(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    preds = run.predictions
    counts = np.array([p.agent_xy.shape[0] * p.agent_xy.shape[1] for p in preds])
    if counts.sum() == 0:
        return
    xy = np.concatenate(
        [p.agent_xy.reshape(-1, *p.agent_xy.shape[2:]) for p in preds]
    )  # (S, 30, 2)
    prob = np.concatenate([p.agent_probs.reshape(-1) for p in preds])
    alpha = (255 * (0.2 + 0.8 * prob)).astype(np.uint8)
    colours = np.c_[np.tile(ROLE_RGB["prediction"], (len(prob), 1)), alpha].astype(np.uint8)
    rec.send_columns(
        "/world/predictions",
        indexes=fr.indexes(),
        columns=rr.LineStrips3D.columns(
            strips=list(_xyz(xy, 0.1, origin)),
            colors=colours,
            radii=np.full(len(prob), 0.08),
        ).partition(counts),
    )


def log_collisions(rec, run: Run, fr: Frames, origin: np.ndarray) -> None:
    """A marker at each colliding plan's first collision step, and the agent's predicted box."""
    sc = run.scene
    pos, box_c, box_h, box_q, labels, counts = [], [], [], [], [], []
    for p in run.predictions:
        hits = look.collisions(sc, p)  # exactly the boxes the check used
        counts.append(len(hits))
        for c in hits:
            pos.append(c.contact)  # where the boxes meet
            labels.append(
                f"plan {c.plan}: t̄={c.step + 1} ({(c.step + 1) * sc.dt:.1f} s) {collision_name(c.agent_id)}"
            )
            box_c.append(c.agent_box[:2])
            box_h.append(c.agent_box[3:5] / 2)
            box_q.append(c.agent_box[2])
    counts = np.array(counts)
    if counts.sum() == 0:
        # still log empty rows so every frame has its (zero) markers
        rec.send_columns(
            "/world/collisions/markers",
            indexes=fr.indexes(),
            columns=rr.Points3D.columns(positions=np.zeros((0, 3))).partition(counts),
        )
        return
    rec.send_columns(
        "/world/collisions/markers",
        indexes=fr.indexes(),
        columns=rr.Points3D.columns(
            positions=_xyz(np.array(pos), 2.2, origin),
            radii=np.full(len(pos), 0.25),
            colors=np.tile(ROLE_RGB["collision"], (len(pos), 1)).astype(np.uint8),
            labels=labels,
        ).partition(counts),
    )
    rec.send_columns(
        "/world/collisions/agents",
        indexes=fr.indexes(),
        columns=rr.Boxes3D.columns(
            centers=_xyz(np.array(box_c), 0.8, origin),
            half_sizes=np.c_[np.array(box_h), np.full(len(box_h), 0.8)],
            quaternions=_quat_z(np.array(box_q)),
            colors=np.tile([*ROLE_RGB["collision"], 120], (len(box_c), 1)).astype(np.uint8),
        ).partition(counts),
    )


def log_metrics(rec, run: Run, fr: Frames) -> None:
    preds = run.predictions
    n = preds[0].num_plans
    names = [f"expert {k}" for k in range(n)]
    cols = expert_rgb(n)
    for ent, key in (("/metrics/plan_prob", "plan_probs"), ("/metrics/plan_cost", "costs")):
        values = np.stack([getattr(p, key) for p in preds])  # (F, N)
        for k in range(n):  # an entity per expert: the legend lists each by name and colour
            rec.log(
                f"{ent}/expert_{k}", rr.SeriesLines(names=names[k], colors=cols[k]), static=True
            )
            rec.send_columns(
                f"{ent}/expert_{k}",
                indexes=fr.indexes(),
                columns=rr.Scalars.columns(scalars=values[:, k]),
            )
    rec.send_columns(
        "/metrics/selected",
        indexes=fr.indexes(),
        columns=rr.Scalars.columns(scalars=run.selected.astype(np.float64)),
    )
    v, a = run.sdv[:, 3], run.sdv[:, 4]
    jerk = np.concatenate([[0.0], np.diff(a) / run.scene.dt])
    for name, x in (("speed", v), ("accel", a), ("jerk", jerk)):
        rec.send_columns(
            f"/metrics/sdv/{name}", indexes=fr.indexes(), columns=rr.Scalars.columns(scalars=x)
        )


def log_events(rec, events: tuple[Event, ...], dt: float) -> None:
    for e in sorted(events, key=lambda e: e.start):
        rec.set_time(FRAME, sequence=e.start)
        rec.set_time(SIM_TIME, duration=e.start * dt)
        who = f" agent {e.agent}" if e.agent >= 0 else ""
        rec.log(
            "/events",
            rr.TextLog(
                f"{e.kind}{who} frames {e.start}-{e.end} (value {e.value:.2f})",
                level=EVENT_LEVEL.get(e.severity, rr.TextLogLevel.INFO),
            ),
        )


def log_extra_run(rec, name: str, run: Run, origin: np.ndarray, colour) -> None:
    fr = Frames(run.frames, run.scene.dt)
    ent = f"/runs/{entity_name(name)}"
    log_sdv(rec, run, fr, origin, path=f"{ent}/sdv", colour=colour, label=name)
    sel = run.selected
    xy = np.stack([p.plans_xy[s] for p, s in zip(run.predictions, sel)])
    rec.send_columns(
        f"{ent}/selected_plan",
        indexes=fr.indexes(),
        columns=rr.LineStrips3D.columns(
            strips=list(_xyz(xy, 0.2, origin)),
            colors=np.tile(colour, (len(sel), 1)).astype(np.uint8),
            radii=np.full(len(sel), 0.3),
        ).partition(np.ones(len(sel), int)),
    )
    rec.send_columns(
        f"/metrics/runs/{entity_name(name)}/speed",
        indexes=fr.indexes(),
        columns=rr.Scalars.columns(scalars=run.sdv[:, 3]),
    )


def log_explanation(rec, run: Run, ex, fr: Frames, origin: np.ndarray) -> None:
    """The run's `RunExplanation`: influence-coloured and cut agents per frame, each agent's
    influence series, the input's counts and the why line."""
    ag = run.scene.agents
    for path, mask in (("/world/influence", np.isfinite(ex.influence)), ("/world/cut", ex.cut)):
        fi, ai = np.nonzero(mask.T)  # frame-major
        h = np.array([HEIGHT[AgentKind(int(k))] for k in ag.kind[ai]]) if len(ai) else np.zeros(0)
        if path == "/world/influence":
            colours = np.zeros((len(ai), 3), np.uint8)
            for f in np.unique(fi):  # full colour for the frame's most influential agent
                at = fi == f
                colours[at] = look.influence_rgb(ex.influence[ai[at], f])
            labels = [f"{int(ag.ids[a])}: {ex.influence[a, f]:.3f}" for a, f in zip(ai, fi)]
        else:
            colours = np.tile(look.CUT_RGB, (len(ai), 1)).astype(np.uint8)
            labels = [f"{int(ag.ids[a])} cut" for a in ai]
        rec.send_columns(
            path,
            indexes=fr.indexes(),
            columns=rr.Boxes3D.columns(
                centers=np.c_[run.agents_xy[ai, fi] - origin, h / 2 + 0.05],
                half_sizes=np.c_[ag.size[ai] / 2 + 0.1, h / 2 + 0.05],
                quaternions=_quat_z(run.agents_yaw[ai, fi]),
                colors=colours,
                labels=labels,
            ).partition(mask.sum(0)),
        )
    for a in np.flatnonzero(np.isfinite(ex.influence).any(1)):
        f = np.flatnonzero(np.isfinite(ex.influence[a]))
        sub = Frames(run.frames[f], run.scene.dt)
        ent = f"/explain/influence/agent_{int(ag.ids[a])}"
        rec.log(ent, rr.SeriesLines(names=f"agent {int(ag.ids[a])}"), static=True)
        rec.send_columns(
            ent, indexes=sub.indexes(), columns=rr.Scalars.columns(scalars=ex.influence[a, f])
        )
    for name in ("agents_in", "agents_cut", "pieces_in", "pieces_cut"):
        rec.send_columns(
            f"/explain/input/{name}",
            indexes=fr.indexes(),
            columns=rr.Scalars.columns(scalars=getattr(ex, name).astype(np.float64)),
        )
    for k, f in enumerate(run.frames):
        rec.set_time(FRAME, sequence=int(f))
        rec.set_time(SIM_TIME, duration=float(f) * run.scene.dt)
        rec.log(
            "/explain/why",
            rr.TextDocument(
                f"frame {int(f)}: the choice (plan {run.predictions[k].selected}) depends most "
                f"on {ex.why[k]}\n\ninput: {ex.summary[k]}"
            ),
        )


VIEWER_FOV_Y = np.radians(55.0)
"""The vertical field of view of rerun's 3D eye (its default)."""


def sdv_up_eye(run: Run) -> tuple[list[float], list[float], list[float]]:
    """The top-down eye in the SDV's frame (x ahead, y left): (position, look target, up),
    straight down, heading up the screen, the SDV in the lower part, zoomed to the plans'
    reach over the run (the debugger's follow view, `look.follow_view`)."""
    reach = [
        look.follow_view(np.r_[0.0, 0.0, 0.0], p.plans_xy - sdv[:2])[2]
        for p, sdv in zip(run.predictions, run.sdv, strict=True)
    ] or [60.0]
    visible = float(np.median(reach))  # m, top to bottom of the view
    ahead = visible / 4  # the centre ahead of the SDV: the SDV a quarter from the bottom
    height = visible / (2 * np.tan(VIEWER_FOV_Y / 2))
    return [ahead, 0.0, height], [ahead, 0.0, 0.0], [1.0, 0.0, 0.0]


def blueprint(extra: list[str], run: Run | None = None, explained: bool = False) -> rrb.Blueprint:
    """The recording's layout: the top-down view in the SDV's own frame (`/world/sdv`, a
    transform per frame: the world turns and slides under the SDV, heading up), zoomed to
    the plans' reach; beside it the probabilities, the speed and the events."""
    position, target, up = (
        sdv_up_eye(run) if run is not None else ([15.0, 0, 60.0], [15.0, 0, 0], [1.0, 0, 0])
    )
    spatial = rrb.Spatial3DView(
        name="top-down, SDV up",
        origin="/world/sdv",
        contents=["/world/**", "/runs/**"],
        eye_controls=rrb.EyeControls3D(position=position, look_target=target, eye_up=up),
    )
    side = [
        rrb.TimeSeriesView(name="plan probability per expert", origin="/metrics/plan_prob"),
        rrb.TimeSeriesView(name="SDV speed (m/s)", origin="/metrics/sdv/speed"),
        rrb.TextLogView(name="events", origin="/events"),
    ]
    if extra:
        side.insert(2, rrb.TimeSeriesView(name="speed per run (m/s)", origin="/metrics/runs"))
    if explained:
        side += [
            rrb.TimeSeriesView(
                name="removal influence per agent (chosen plan)", origin="/explain/influence"
            ),
            rrb.TextDocumentView(name="why", origin="/explain/why"),
        ]
    return rrb.Blueprint(
        rrb.Horizontal(spatial, rrb.Vertical(*side), column_shares=[3, 2]),
        rrb.TimePanel(timeline=FRAME, play_state="paused", loop_mode="off"),
        collapse_panels=False,
    )


def record(
    run: Run,
    path: str | Path,
    extra_runs: dict[str, Run] | None = None,
    application_id: str = "spn_viz",
    checkpoint: dict[str, str] | None = None,
    explanation=None,
) -> Path:
    """Write `run` (and `extra_runs` under /runs/<name>) to a .rrd file at `path`, atomically.
    `checkpoint` (`core.checkpoint.provenance`) names the weights in the recording's
    properties (the viewer's recording panel), beside the scene, mode and policy;
    `explanation` (`core.explain.RunExplanation` of `run`) the why per frame."""
    extra_runs = extra_runs or {}
    path = Path(path)
    origin = run.sdv[0, :2].copy()
    fr = Frames(run.frames, run.scene.dt)
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(
            application_id, recording_id=f"{run.scene.id}-{run.mode}-{run.policy}"
        )
        rec.save(
            str(tmp), default_blueprint=blueprint(list(extra_runs), run, explanation is not None)
        )
        rec.send_recording_name(f"{run.scene.id} {run.mode} {run.policy}")
        props = {"scene": run.scene.id, "source": run.scene.source, "mode": run.mode,
                 "policy": run.policy, **(checkpoint or {})}  # fmt: skip
        rec.send_property("spn_viz", rr.AnyValues(**props))
        rec.log(
            "/world",
            rr.AnnotationContext(
                [
                    rr.AnnotationInfo(id=int(k), label=k.name.lower(), color=KIND_RGB[k])
                    for k in AgentKind
                ]
            ),
            static=True,
        )
        rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(
            "/scene",
            rr.TextDocument(
                f"scene {run.scene.id} ({run.scene.source}), mode {run.mode}, policy {run.policy}, "
                f"frames {int(run.frames[0])}-{int(run.frames[-1])}; positions relative to "
                f"({origin[0]:.2f}, {origin[1]:.2f}) m"
                + (
                    f"; checkpoint {checkpoint['checkpoint']} (config {checkpoint['config']}, "
                    f"sha256 {checkpoint['sha256'][:12]})"
                    if checkpoint and "planner" not in checkpoint
                    else f"; planner {checkpoint['planner']} ({checkpoint['checkpoint']})"
                    if checkpoint
                    else ""
                )
            ),
            static=True,
        )
        log_map(rec, run, origin)
        log_lights(rec, run, fr, origin)
        log_agents(rec, run, fr, origin)
        log_sdv(rec, run, fr, origin)
        log_sdv_log(rec, run, fr, origin)
        if run.predictions:
            log_plans(rec, run, fr, origin)
            log_predictions(rec, run, fr, origin)
            log_collisions(rec, run, fr, origin)
            log_metrics(rec, run, fr)
        log_events(rec, run.events, run.scene.dt)
        if explanation is not None:
            log_explanation(rec, run, explanation, fr, origin)
        cols = expert_rgb(max(len(extra_runs), 1))
        for k, (name, other) in enumerate(extra_runs.items()):
            log_extra_run(rec, name, other, origin, tuple(int(c) for c in cols[k]))
        rec.flush()
        rec.disconnect()
    return path


def viewer_url(port: int, grpc_port: int) -> str:
    """The web viewer's address that opens the served recording (not the welcome page)."""
    from urllib.parse import quote

    return f"http://127.0.0.1:{port}/?url={quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy', safe='')}"


def viewer_env() -> dict[str, str]:
    """The environment for a rerun viewer process with analytics off: its own config folder
    in which `rerun analytics disable` has been run, so it makes no outbound connection and
    the user's own rerun config is left alone."""
    import os
    import subprocess
    import tempfile

    env = dict(os.environ, XDG_CONFIG_HOME=tempfile.mkdtemp(prefix="spn-viz-rerun-"))
    subprocess.run([rerun_exe(), "analytics", "disable"], env=env, capture_output=True, check=False)
    return env


def rerun_exe() -> str:
    import shutil
    import sys

    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def open_viewer(path: Path, serve: bool, port: int = 9090, grpc_port: int = 9876) -> None:
    """Open `path` in the native viewer, or serve the web viewer on 127.0.0.1 (blocking until
    Ctrl-C) and print the URL that opens the recording."""
    import subprocess

    from core.errors import SpnVizError

    env = viewer_env()
    if not serve:
        subprocess.Popen([rerun_exe(), str(path)], env=env)
        return
    cmd = [
        rerun_exe(),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(port),
        "--port",
        str(grpc_port),
        str(path),
    ]
    print(f"open {viewer_url(port, grpc_port)} (Ctrl-C to stop)", flush=True)
    done = subprocess.run(cmd, env=env)
    if done.returncode not in (0, -2, 130):  # Ctrl-C is how a user stops it
        raise SpnVizError(f"rerun --serve-web exited with code {done.returncode}")
