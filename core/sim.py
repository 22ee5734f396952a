"""Closed-loop simulation: a pure step function and a rollout that stacks per-frame records.

Modes:
- `open_loop`: the SDV replays its log; the planner predicts at every frame (to inspect
  the experts); agents replay their logs.
- `closed_loop`: the SDV follows the selected plan, replanned every step (0.1 s): a tracker
  (`track_plan`) turns the plan into jerk and curvature commands that drive the same
  unicycle model as the network's decoder, within its limits; agents replay their logs.
- `closed_loop_reactive`: as closed_loop, and each agent keeps to its logged path but
  slows down (longitudinal control only) when the SDV is in the way ahead of it, to avoid
  front and side collisions; it catches up with its log when the way is clear.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from core.errors import SceneError
from core.kinematics import MAX_SPEED, unicycle_rollout
from core.prediction import FramePrediction
from core.scene import Scene, Tracks

MODES = ("open_loop", "closed_loop", "closed_loop_reactive")


@dataclass(frozen=True)
class Limits:
    """The SDV's physical limits in simulation."""

    max_accel: float = 4.0  # m/s^2
    max_brake: float = 8.0  # m/s^2
    max_jerk: float = 10.0  # m/s^3 (the network's bound)
    max_curvature: float = 0.25  # 1/m
    max_speed: float = MAX_SPEED  # m/s


@dataclass(frozen=True, eq=False)
class SimState:
    """Everything the next step needs.

    frame:   the scene frame this state is at.
    sdv:     (5,) x, y, yaw (world), v (m/s), a (m/s^2).
    speeds:  (Ks,) m/s the SDV's speeds 1..Ks steps ago, newest first.
    agent_s: (A,) m progress along each agent's logged path (reactive mode), else empty.
    agent_v: (A,) m/s (reactive mode), else empty.
    """

    frame: int
    sdv: np.ndarray
    speeds: np.ndarray
    agent_s: np.ndarray
    agent_v: np.ndarray


def sdv_step(sdv: np.ndarray, jerk: float, curvature: float, dt: float, lim: Limits) -> np.ndarray:
    """One unicycle step of the SDV with clipped controls and acceleration: (5,) -> (5,)."""
    j = float(np.clip(jerk, -lim.max_jerk, lim.max_jerk))
    k = float(np.clip(curvature, -lim.max_curvature, lim.max_curvature))
    # keep the acceleration in its limits: choose the jerk that lands inside them
    a_next = np.clip(sdv[4] + j * dt, -lim.max_brake, lim.max_accel)
    j = (a_next - sdv[4]) / dt
    return unicycle_rollout(sdv, np.array([j]), np.array([k]), dt, lim.max_speed)[0]


def track_plan(
    sdv: np.ndarray,
    plan_xy: np.ndarray,
    plan_accel: np.ndarray,
    dt: float,
    lim: Limits,
    horizon_s: float = 0.5,
) -> tuple[float, float]:
    """Jerk and curvature that make the SDV follow a plan (world frame), as a tracker would.

    Longitudinal: reach the plan's mean acceleration over the next `horizon_s`. Lateral:
    pure pursuit towards the plan's point a lookahead distance ahead. Executing only the
    plan's first jerk would defer every manoeuvre the plan makes later in its horizon.
    sdv: (5,) x, y, yaw, v, a; plan_xy (T, 2); plan_accel (T,).
    """
    k = max(1, int(round(horizon_s / dt)))
    a_des = float(np.mean(plan_accel[:k]))
    jerk = (a_des - sdv[4]) / dt
    v = max(float(sdv[3]), 0.0)
    lookahead = max(3.0, 0.8 * v)
    d = np.linalg.norm(plan_xy - sdv[:2], axis=-1)
    near = int(np.argmin(d))  # look ahead along the plan from its point nearest the SDV
    far = near + np.flatnonzero(d[near:] >= lookahead)
    target = plan_xy[far[0]] if far.size else plan_xy[-1]
    dx, dy = target - sdv[:2]
    dist = float(np.hypot(dx, dy))
    if dist < 0.5:  # standing: nothing to steer towards
        return jerk, 0.0
    alpha = np.arctan2(dy, dx) - sdv[2]
    curvature = 2.0 * np.sin(alpha) / dist
    return float(np.clip(jerk, -lim.max_jerk, lim.max_jerk)), float(curvature)


def log_progress(tracks: Tracks) -> np.ndarray:
    """(A, T) cumulative distance travelled along the logged positions (held when invalid)."""
    d = np.linalg.norm(np.diff(tracks.xy, axis=1), axis=-1)
    d = np.where(tracks.valid[:, 1:] & tracks.valid[:, :-1], d, 0.0)
    return np.concatenate([np.zeros((tracks.num_objects, 1)), np.cumsum(d, axis=1)], axis=1)


def _pose_on_log(tracks: Tracks, prog: np.ndarray, s: np.ndarray):
    """World xy (A, 2) and yaw (A,) at progress s (A,) along each agent's logged path."""
    a = tracks.num_objects
    xy, yaw = np.zeros((a, 2)), np.zeros(a)
    for i in range(a):
        k = int(np.clip(np.searchsorted(prog[i], s[i], side="right") - 1, 0, tracks.num_frames - 1))
        k2 = min(k + 1, tracks.num_frames - 1)
        span = prog[i, k2] - prog[i, k]
        w = 0.0 if span <= 1e-9 else float(np.clip((s[i] - prog[i, k]) / span, 0, 1))
        xy[i] = tracks.xy[i, k] * (1 - w) + tracks.xy[i, k2] * w
        dy = np.angle(np.exp(1j * (tracks.yaw[i, k2] - tracks.yaw[i, k])))
        yaw[i] = tracks.yaw[i, k] + w * dy
    return xy, yaw


def reactive_agents(
    scene: Scene,
    prog: np.ndarray,
    state: SimState,
    sdv_next: np.ndarray,
    lookahead: int = 30,
    brake: float = 4.0,
    accel: float = 3.0,
):
    """Next (s, v) of reactive agents: follow the log unless the SDV blocks the path ahead."""
    ag, t, dt = scene.agents, state.frame, scene.dt
    s, v = state.agent_s, state.agent_v
    t1 = min(t + 1, scene.num_frames - 1)
    log_next = prog[:, t1]
    # where each agent's logged path goes next: its positions ahead of its progress
    idx = (prog < s[:, None]).sum(1)  # (A,)
    ks = np.clip(idx[:, None] + np.arange(lookahead)[None], 0, scene.num_frames - 1)  # (A, L)
    ahead_xy = np.take_along_axis(ag.xy, ks[..., None], 1)  # (A, L, 2)
    ahead_ok = np.take_along_axis(ag.valid, ks, 1)
    reach = (ag.size[:, 1] + scene.sdv.size[0, 1]) / 2 + 0.5
    d = np.linalg.norm(ahead_xy - sdv_next[:2], axis=-1)  # (A, L)
    blocked = ahead_ok & (d < reach[:, None])
    first = np.where(blocked.any(1), blocked.argmax(1), -1)
    gap = np.where(
        first >= 0,
        np.take_along_axis(prog, ks, 1)[np.arange(len(s)), np.maximum(first, 0)] - s,
        np.inf,
    )
    gap = gap - (ag.size[:, 0] + scene.sdv.size[0, 0]) / 2 - 1.0
    v_safe = np.sqrt(2 * brake * np.clip(gap, 0, None))
    v_log = (log_next - s) / dt  # speed that catches up with the log this step
    v_new = np.minimum(np.minimum(v_log, v_safe), v + accel * dt)
    v_new = np.clip(v_new, np.maximum(v - 8.0 * dt, 0.0), None)
    v_new = np.where(v_log <= 0, 0.0, v_new)
    return s + v_new * dt, v_new


def agents_at(
    scene: Scene, state: SimState, prog: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Agents' xy (A, 2) and yaw (A,) at the state's frame."""
    if state.agent_s.size == 0 or prog is None:
        return scene.agents.xy[:, state.frame], scene.agents.yaw[:, state.frame]
    return _pose_on_log(scene.agents, prog, state.agent_s)


def initial_state(scene: Scene, frame: int, ks: int, mode: str, lim: Limits = Limits()) -> SimState:
    from core.features import sdv_state_at

    past = np.clip(frame - 1 - np.arange(ks), 0, None)
    speeds = scene.sdv.speed[0, past].astype(np.float64)
    if mode == "closed_loop_reactive":
        prog = log_progress(scene.agents)
        s, v = prog[:, frame].copy(), scene.agents.speed[:, frame].copy()
    else:
        s, v = np.zeros(0), np.zeros(0)
    return SimState(frame, sdv_state_at(scene, frame), speeds, s, v)


def step(
    scene: Scene,
    state: SimState,
    pred: FramePrediction,
    mode: str,
    prog: np.ndarray | None = None,
    lim: Limits = Limits(),
) -> SimState:
    """The state one frame later, given the decision `pred` made at `state`."""
    from core.features import sdv_state_at

    nxt = state.frame + 1
    if mode == "open_loop":
        sdv = sdv_state_at(scene, nxt)
    else:
        i = pred.selected
        j, k = track_plan(state.sdv, pred.plans_xy[i], pred.plans_accel[i], scene.dt, lim)
        sdv = sdv_step(state.sdv, j, k, scene.dt, lim)
    speeds = np.concatenate([[state.sdv[3]], state.speeds[:-1]])
    s, v = state.agent_s, state.agent_v
    if mode == "closed_loop_reactive":
        s, v = reactive_agents(scene, prog, state, sdv)
    return SimState(nxt, sdv, speeds, s, v)


@dataclass(frozen=True, eq=False)
class Run:
    """A rollout: per simulated frame F, the SDV state, the agents and the decision.

    scene:       the scene (its agents are the logged ones).
    mode:        one of MODES; policy: the planner's policy name.
    frames:      (F,) int scene frames.
    sdv:         (F, 5) x, y, yaw, v, a (world).
    agents_xy:   (A, F, 2) agents as simulated (= the log unless reactive).
    agents_yaw:  (A, F); agents_valid (A, F).
    predictions: F FramePredictions (with decisions); the last frame's is the one that
                 would drive the next step.
    events:      metric events, filled by `core.metrics.evaluate_run`.
    agents_s:    (A, F) m progress of the reactive agents along their logged paths, and
    agents_v:    (A, F) m/s their speeds (reactive mode; None otherwise): with the rest,
                 the whole simulation state at each frame (`run_input`).
    """

    scene: Scene
    mode: str
    policy: str
    frames: np.ndarray
    sdv: np.ndarray
    agents_xy: np.ndarray
    agents_yaw: np.ndarray
    agents_valid: np.ndarray
    predictions: tuple
    events: tuple = ()
    agents_s: np.ndarray | None = None
    agents_v: np.ndarray | None = None

    @property
    def selected(self) -> np.ndarray:
        """(F,) the selected expert per frame."""
        return np.array([p.selected for p in self.predictions])

    def sim_scene(self) -> Scene:
        """The scene restricted to the run's frames, with the SDV and agents as simulated."""
        f = self.frames
        sdv = self.scene.sdv
        vel = self.sdv[:, 3:4] * np.stack([np.cos(self.sdv[:, 2]), np.sin(self.sdv[:, 2])], -1)
        ag = self.scene.agents
        a_vel = ag.velocity[:, f]
        if self.mode == "closed_loop_reactive" and len(f) > 1:  # as simulated, not as logged
            from core.kinematics import track_velocity

            a_vel = track_velocity(self.agents_xy, self.agents_valid, self.scene.dt, a_vel)
        return self.scene.replace(
            sdv=replace(
                sdv,
                xy=self.sdv[None, :, :2],
                yaw=self.sdv[None, :, 2],
                velocity=vel[None],
                valid=np.ones((1, len(f)), bool),
            ),
            agents=replace(
                ag,
                xy=self.agents_xy,
                yaw=self.agents_yaw,
                velocity=a_vel,
                valid=self.agents_valid,
            ),
            lights=replace(self.scene.lights, state=self.scene.lights.state[:, f]),
        )


@dataclass(frozen=True)
class Divergence:
    """Where two runs of one scene first choose differently (e.g. under two backends).

    index: the frame's index in the runs; frame: the scene frame.
    plans: (a's choice, b's choice).
    gap:   a's cost of b's choice minus a's cost of its own (>= 0): how near a tie it was.
    """

    index: int
    frame: int
    plans: tuple[int, int]
    gap: float


def first_divergence(a: Run, b: Run) -> Divergence | None:
    """The first frame where runs `a` and `b` (same scene and frames) choose different plans,
    with the cost gap in `a`'s costs; None when every choice is the same."""
    n = min(len(a.predictions), len(b.predictions))
    for i in range(n):
        pa, pb = a.predictions[i], b.predictions[i]
        if pa.selected != pb.selected:
            gap = float(pa.costs[pb.selected] - pa.costs[pa.selected])
            return Divergence(i, int(a.frames[i]), (int(pa.selected), int(pb.selected)), gap)
    return None


MIN_RUN_FRAMES = 2


def check_runnable(scene: Scene) -> Scene:
    """`scene` if a run can be made of it (at least two frames), else `SceneError`."""
    if scene.num_frames < MIN_RUN_FRAMES:
        raise SceneError(
            f"{scene.id}: {scene.num_frames} frame; a run needs at least {MIN_RUN_FRAMES}"
        )
    return scene


def simulate(
    scene: Scene,
    planner,
    mode: str = "closed_loop",
    start: int | None = None,
    end: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Run:
    """Roll `planner` out over frames start..end (default: from 1 s in, so there is a
    second of history, to the scene's last frame)."""
    return simulate_policies(scene, [planner], mode, start, end, progress)[0]


def simulate_policies(
    scene: Scene,
    planners: Sequence,
    mode: str = "closed_loop",
    start: int | None = None,
    end: int | None = None,
    progress: Callable[[int], None] | None = None,
    state: SimState | None = None,
    observed: Scene | None = None,
) -> list[Run]:
    """Roll K planners of one forward (its policies, as `with_policy` makes them)
    out on one scene in lockstep: at each frame, the runs whose simulation has been the
    same so far (the same SDV state and speeds; in reactive mode the same agents too, at
    every frame) share one network forward, and each decides by its own policy. MinCost
    and MinCostCC agree on most frames, so two policies cost little more than one. Each run
    is exactly `simulate(scene, planners[k], mode)`: the same calls on the same inputs.
    `progress` is called with 1 per frame of every run. `state` (at frame `start`) and
    `observed` (the scene as the planner has seen it until then, reactive mode) resume a
    simulation from where another left it (`run_input`) instead of from the log."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")
    check_runnable(scene)
    first = planners[0]
    # one planner: any `core.planning.MultiPlanPlanner`; several: one planner's policies,
    # sharing its forward (`shares_forward`)
    shared = len(planners) > 1
    if shared and not all(first.shares_forward(p) for p in planners):
        raise ValueError(
            "simulate_policies: the planners must share one forward (one planner's policies)"
        )
    ks = first.sdv_history
    start = min(10, scene.num_frames - 2) if start is None else start
    end = scene.num_frames - 1 if end is None else end
    if not 0 <= start < end <= scene.num_frames - 1:
        raise ValueError(f"need 0 <= start < end <= {scene.num_frames - 1}, got {start}, {end}")
    frames = np.arange(start, end + 1)
    if mode == "open_loop":  # predictions from the log: one batch, every policy decides
        from core.features import sdv_state_at

        if shared:
            raw = first.predict_frames(scene, list(frames))
            decided = [[p.decide(scene, r) for r in raw] for p in planners]
        else:
            decided = [first.plan_frames(scene, list(frames))]
        sdv = np.stack([sdv_state_at(scene, f) for f in frames])
        if progress is not None:
            progress(len(frames) * len(planners))
        return [
            Run(
                scene,
                mode,
                str(p.policy),
                frames,
                sdv,
                scene.agents.xy[:, frames],
                scene.agents.yaw[:, frames],
                scene.agents.valid[:, frames],
                tuple(preds),
            )
            for p, preds in zip(planners, decided)
        ]
    k_runs = len(planners)
    if state is not None and state.frame != start:
        raise ValueError(f"the state is at frame {state.frame}, the run starts at {start}")
    states = [initial_state(scene, start, ks, mode) if state is None else state] * k_runs
    prog = log_progress(scene.agents) if mode == "closed_loop_reactive" else None
    obs = [scene if observed is None else observed] * k_runs
    reactive = prog is not None
    lineage = [0] * k_runs  # runs of one lineage have been simulated the same so far
    out = [([], [], [], [], [], []) for _ in planners]
    for f in frames:
        groups: dict[tuple, list[int]] = {}
        for k, st in enumerate(states):
            key = (lineage[k], st.sdv.tobytes(), st.speeds.tobytes())
            if prog is not None:
                key += (st.agent_s.tobytes(), st.agent_v.tobytes())
            groups.setdefault(key, []).append(k)
        for g, members in enumerate(groups.values()):
            k0 = members[0]
            st = states[k0]
            xy, yaw = agents_at(scene, st, prog)
            o = obs[k0]
            if prog is not None:  # the planner sees the agents as simulated so far
                vel = st.agent_v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
                o = _observed(o, f, xy, yaw, vel)
            kw = {"sdv_states": [st.sdv], "sdv_speeds": [st.speeds]}
            if shared:
                raw = first.predict(o, [int(f)], **kw)[0]
            # the members share this frame's state and, sharing the forward, its plans: those
            # choosing the same plan step to the same next state (computed once)
            stepped: dict[int, SimState] = {}
            for k in members:
                pred = planners[k].decide(o, raw) if shared else first.plan(o, int(f), **kw)
                sdv, axy, ayaw, preds, a_s, a_v = out[k]
                sdv.append(st.sdv)
                axy.append(xy)
                ayaw.append(yaw)
                preds.append(pred)
                a_s.append(st.agent_s)
                a_v.append(st.agent_v)
                obs[k], lineage[k] = o, (f, g)
                if progress is not None:
                    progress(1)
                if f < end:
                    if pred.selected not in stepped:
                        stepped[pred.selected] = step(scene, st, pred, mode, prog)
                    states[k] = stepped[pred.selected]
    return [
        Run(
            scene,
            mode,
            str(p.policy),
            frames,
            np.stack(sdv),
            np.stack(axy, 1),
            np.stack(ayaw, 1),
            scene.agents.valid[:, frames],
            tuple(preds),
            agents_s=np.stack(a_s, 1) if reactive else None,
            agents_v=np.stack(a_v, 1) if reactive else None,
        )  # fmt: skip
        for p, (sdv, axy, ayaw, preds, a_s, a_v) in zip(planners, out)
    ]


@dataclass(frozen=True, eq=False)
class FrameInput:
    """Everything the planner is given at one frame of a run, and the simulation's state
    there: what explaining a decision re-predicts from and what re-simulating resumes.

    log:      the scene as logged (what the simulation replays and reactive agents follow).
    observed: the scene as the planner has seen it until `frame` (reactive mode: the agents
              as simulated; else `log` itself).
    frame:    the scene frame.
    sdv:      (5,) world x, y, yaw, v, a of the SDV (in open loop the log's).
    speeds:   (Ks,) m/s its speeds 1..Ks steps ago, newest first (in open loop the log's).
    state:    the `SimState` at `frame` (None in open loop: the log is its state).
    mode:     the run's mode.
    """

    log: Scene
    observed: Scene
    frame: int
    sdv: np.ndarray
    speeds: np.ndarray
    state: SimState | None
    mode: str

    def predict(self, planner) -> FramePrediction:
        """The planner's raw prediction (no decision) for this input."""
        kw = {"sdv_states": [self.sdv], "sdv_speeds": [self.speeds]}
        return planner.predict(self.observed, [self.frame], **kw)[0]


def run_input(run: Run, i: int, ks: int) -> FrameInput:
    """The planner's input at index `i` of `run` (exactly what the simulation gave it) and
    the state there; `ks` the planner's SDV history (`FeatureConfig.sdv_history`)."""
    f = int(run.frames[i])
    scene = run.scene
    back = np.arange(1, ks + 1)  # the run's own past speeds, the log's before its start
    logged = scene.sdv.speed[0, np.clip(f - back, 0, None)].astype(np.float64)
    if run.mode in ("open_loop", "log"):  # the log's own state, as `featurize` takes it
        return FrameInput(scene, scene, f, run.sdv[i].copy(), logged, None, run.mode)
    speeds = np.where(i - back >= 0, run.sdv[np.clip(i - back, 0, None), 3], logged)
    observed, s, v = scene, np.zeros(0), np.zeros(0)
    if run.mode == "closed_loop_reactive":
        s, v = run.agents_s[:, i], run.agents_v[:, i]
        cols = run.frames[: i + 1]
        ag = scene.agents
        ok = ag.valid[:, cols]
        yaw = run.agents_yaw[:, : i + 1]
        vel = run.agents_v[:, : i + 1, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        new_xy, new_yaw, new_vel = ag.xy.copy(), ag.yaw.copy(), ag.velocity.copy()
        new_xy[:, cols] = np.where(ok[..., None], run.agents_xy[:, : i + 1], 0.0)
        new_yaw[:, cols] = np.where(ok, yaw, 0.0)
        new_vel[:, cols] = np.where(ok[..., None], vel, 0.0)
        observed = scene.replace(agents=replace(ag, xy=new_xy, yaw=new_yaw, velocity=new_vel))
    state = SimState(f, run.sdv[i].copy(), speeds, s, v)
    return FrameInput(scene, observed, f, run.sdv[i].copy(), speeds, state, run.mode)


def resimulate(planner, inp: FrameInput, seconds: float, mode: str | None = None) -> Run:
    """The closed loop from `inp` (a run's frame, edited or not) for `seconds` (to the
    scene's end at most), under `mode` (the input's; open loop resumes closed loop with
    log-replay agents). From an unedited `run_input` of a closed-loop run this is that run's
    own continuation, frame for frame."""
    mode = mode or (inp.mode if inp.mode.startswith("closed_loop") else "closed_loop")
    if mode not in ("closed_loop", "closed_loop_reactive"):
        raise ValueError(f"re-simulation runs closed loop, not {mode!r}")
    scene, f = inp.log, inp.frame
    end = min(scene.num_frames - 1, f + max(1, int(round(seconds / scene.dt))))
    if f >= end:
        raise ValueError(f"frame {f} is the scene's last: nothing to re-simulate")
    st = inp.state
    if st is None:  # from an open-loop frame: the log's state there, with any SDV edits
        st = initial_state(scene, f, planner.sdv_history, mode)
        st = SimState(f, inp.sdv.copy(), inp.speeds, st.agent_s, st.agent_v)
    elif mode == "closed_loop_reactive" and st.agent_s.size != scene.agents.num_objects:
        prog = log_progress(scene.agents)  # from a non-reactive run: agents on their logs
        st = SimState(f, st.sdv, st.speeds, prog[:, f].copy(), scene.agents.speed[:, f].copy())
    elif mode == "closed_loop" and st.agent_s.size:
        st = SimState(f, st.sdv, st.speeds, np.zeros(0), np.zeros(0))
    observed = inp.observed if mode == inp.mode else scene
    return simulate_policies(scene, [planner], mode, f, end, state=st, observed=observed)[0]


def _observed(obs: Scene, frame: int, xy: np.ndarray, yaw: np.ndarray, vel: np.ndarray) -> Scene:
    """`obs` with the agents' poses and velocities (A, 2) at `frame` replaced by the
    simulated ones (history keeps earlier replacements)."""
    ag = obs.agents
    new_xy, new_yaw, new_vel = ag.xy.copy(), ag.yaw.copy(), ag.velocity.copy()
    ok = ag.valid[:, frame]
    new_xy[:, frame] = np.where(ok[:, None], xy, 0.0)
    new_yaw[:, frame] = np.where(ok, yaw, 0.0)
    new_vel[:, frame] = np.where(ok[:, None], vel, 0.0)
    return obs.replace(agents=replace(ag, xy=new_xy, yaw=new_yaw, velocity=new_vel))
