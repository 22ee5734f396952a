"""Training: samples from synthetic scenes, SafetyNet-style perturbations, Adam with a
cosine schedule, validation minADE, safetensors checkpoints, resumable, optional DDP."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from core.augment import RealismConfig, realistic
from core.checkpoint import (
    load_optimizer_state,
    read_checkpoint,
    save_checkpoint,
    write_side_json,
)
from core.errors import SpnVizError
from core.features import (
    FeatureConfig,
    Features,
    Targets,
    collate,
    featurize,
    map_pieces,
    sdv_state_at,
    targets,
)
from core.geometry import wrap_angle
from core.loss import LossConfig, safepathnet_loss
from core.model import SafePathNet, get_config
from core.scene import Scene


@dataclass(frozen=True)
class PerturbConfig:
    """SafetyNet-style perturbation of the SDV's current state, drawn afresh every epoch:
    pose and speed for a fraction of the samples, acceleration for all; the target rejoins
    the log smoothly."""

    probability: float = 0.5  # of a pose and speed perturbation
    lateral: float = 1.5  # m, max lateral offset
    longitudinal: float = 3.0  # m
    heading: float = 0.15  # rad
    speed: float = 0.3  # fraction
    # every sample's current acceleration gets noise of this standard deviation (m/s^2):
    # else the current acceleration alone predicts the next seconds (a copycat shortcut),
    # and closed loop the plans keep whatever acceleration they start with. 1 rather than
    # 2: at 2 the winning expert of a sample was decided by its noise (the training
    # winners came out near uniform while the log's own states have a clear favourite);
    # fresh draws every epoch keep any one sample's noise from being memorised
    accel: float = 1.0
    accel_probability: float = 1.0  # of the samples that get the acceleration noise
    reconnect_steps: int = 20  # the target rejoins the log over this many steps (2 s)


@dataclass(frozen=True)
class TrainConfig:
    seeds: tuple[int, int] = (0, 800)  # synth seeds [lo, hi)
    val_seeds: tuple[int, int] = (100_000, 100_040)
    config: str = "small"
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    frame_stride: int = 5
    seed: int = 0
    init: str | None = None  # start from these weights (fine-tuning), with a fresh optimizer
    perturb: PerturbConfig | None = field(default_factory=PerturbConfig)
    features: FeatureConfig = field(
        default_factory=lambda: FeatureConfig(max_agents=32, max_map=96, speed_history=True)
    )
    loss: LossConfig = field(default_factory=LossConfig)
    # DAgger-style recovery: SDV states a planner reached in closed loop on training scenes
    # (`rollout_states`), labelled with the log's future, added to every epoch's samples
    dagger: str | None = None  # an .npz written by `rollout_states`
    # earlier rounds' states files, aggregated with `dagger` (DAgger's dataset aggregation:
    # every policy's states, labelled afresh by this config's labels)
    dagger_also: tuple[str, ...] = ()
    dagger_retime: bool = False  # label far-behind states by `retimed_target`
    # label near states only by drives that are safe in the world as logged (`dagger_label`)
    dagger_safe: bool = False
    # with `dagger_safe`: a near state's label keeps this much clearance (m) to every logged
    # agent and obstacle where the log's own drive does, rejoining sooner to keep it
    dagger_clearance: float = 0.0
    # a light's line crossed by the SDV's front, and labels that stop short of a light that
    # is not green where no other label is safe (`dagger_label`)
    dagger_hold: bool = False
    # a far-behind state standing where the log stood takes the log's speeds from where it
    # left that place, not from where it arrived (`retimed_target`'s `leave`)
    dagger_leave: bool = False
    # a state ahead of the log on its path (AHEAD_M and more) drives on along the log's path
    # at the log's pace from now, keeping its lead, where that is safe (`retimed_target`'s
    # `ahead`), before the rejoin, which gives the lead back (`dagger_label`)
    dagger_ahead: bool = False
    # with dagger_ahead: the ahead label's speeds do not dip below the SDV's own speed for a
    # log that is slower now but drives as fast or faster later in the horizon (a log
    # pulling away from where it stood, which the SDV has passed): `retimed_target`'s `keep`
    dagger_ahead_keep: bool = False
    # where no other label is safe, one that brakes to a stop on the SDV's heading at
    # STOP_DECEL, else at BRAKE_DECEL, near the log and far behind it alike (`dagger_label`)
    dagger_brake: bool = False
    # with dagger_brake: a brake label only where what the drive on would come to first is a
    # road user that moves in the log or a light, not a parked one, an obstacle or nothing
    dagger_brake_moving: bool = False
    # domain randomisation toward real logs (`core.augment`): every synthetic scene drawn
    # afresh each epoch, warped, cluttered and tracker-noised by these levels (None: off)
    realism: RealismConfig | None = None
    # real scenes (URIs) trained on beside the synthetic ones: each gives a sample every
    # `real_stride` frames, `real_repeat` times an epoch (each with its own perturbation)
    real_scenes: tuple[str, ...] = ()
    # synthetic scenes of a family by name, beside the seed range: (family, lo, hi) for
    # `synth:SEED?family=NAME`, SEED in [lo, hi) (the families outside the seed cycle, e.g.
    # the parking lot); sampled and made realistic as the others
    family_scenes: tuple[tuple[str, int, int], ...] = ()
    real_repeat: int = 10
    real_stride: int = 2
    val_every: int = 1  # validate every this many epochs (and after the last)


def sample_frames(scene: Scene, stride: int, history: int = 10) -> list[int]:
    """Frames with a full second of history and 45 steps of future, every `stride`."""
    return list(range(history, scene.num_frames - 45, stride))


def perturbed_sample(
    scene: Scene,
    frame: int,
    fcfg: FeatureConfig,
    pieces,
    pcfg: PerturbConfig,
    rng: np.random.Generator,
    pose: bool = True,
) -> tuple[Features, Targets]:
    """Features with the SDV's current acceleration (and, with `pose`, its pose and speed)
    perturbed, and a target rejoining the log smoothly."""
    now = sdv_state_at(scene, frame)
    pert = now.copy()
    if pose:
        c, s = np.cos(now[2]), np.sin(now[2])
        dl, dlat = rng.uniform(-1, 1) * pcfg.longitudinal, rng.uniform(-1, 1) * pcfg.lateral
        pert[0] += c * dl - s * dlat
        pert[1] += s * dl + c * dlat
        pert[2] = wrap_angle(now[2] + rng.uniform(-1, 1) * pcfg.heading)
        pert[3] = max(0.0, now[3] * (1 + rng.uniform(-1, 1) * pcfg.speed))
    noise = rng.normal(0.0, pcfg.accel)
    if rng.uniform() < pcfg.accel_probability:
        pert[4] = float(np.clip(now[4] + noise, -6.0, 3.0))
    if pert[3] <= 0.0:
        pert[4] = max(pert[4], 0.0)  # standing: no deceleration left to have
    return rejoining_sample(scene, frame, fcfg, pieces, pert, None, pcfg.reconnect_steps)


def fade_out(horizon: int, steps: int) -> np.ndarray:
    """(horizon, 1) weights of steps 1..horizon easing from 1 to 0 over `steps` (smoothstep):
    how much of an offset at step 0 a target still carries as it rejoins a path."""
    w = np.clip(1 - np.arange(1, horizon + 1) / steps, 0, 1)
    return (w * w * (3 - 2 * w))[:, None]


def rejoining_sample(
    scene: Scene,
    frame: int,
    fcfg: FeatureConfig,
    pieces,
    sdv_now: np.ndarray,
    sdv_speeds: np.ndarray | None,
    reconnect_steps: int,
) -> tuple[Features, Targets]:
    """The sample seen from an SDV state off the log (`sdv_now`, world x, y, yaw, v, a, and
    optionally its own past speeds): the target starts where the SDV is and rejoins the
    logged future over `reconnect_steps` (smoothstep)."""
    from core.features import to_frame

    now = sdv_state_at(scene, frame)
    f = featurize(scene, frame, fcfg, pieces, sdv_now=sdv_now, sdv_speeds=sdv_speeds)
    t = targets(scene, frame, f)
    # the logged current pose seen from the SDV's: where the log "is" at step 0
    log0 = np.array([*to_frame(now[:2], sdv_now[:3]), wrap_angle(now[2] - sdv_now[2])], np.float32)
    sdv = t.sdv - fade_out(t.sdv.shape[0], reconnect_steps).astype(np.float32) * log0[None]
    on_log = sdv_speeds is None and bool(np.array_equal(sdv_now, now))
    return f, Targets(sdv, t.sdv_mask, t.agents, t.agents_mask, on_log)


# A DAgger state far behind the log on the log's own path (further than DAGGER_MAX_OFFSET_M
# from where the log is now, within RETIME_PATH_M of where it passed): the label drives on
# along the log's path, the log's speeds from the point it passed taken as the speeds to
# reach, with the acceleration bounded (the SDV cannot jump to the log's speed); kept only
# where that drive is safe in the world as it is now (no logged agent or static obstacle hit,
# no stop line crossed on a light that is not green).
RETIME_PATH_M = 2.0
RETIME_HEADING_RAD = 0.5
RETIME_ACCEL = 2.0  # m/s^2, the most the label speeds up by
RETIME_DECEL = 3.0  # m/s^2, the most it slows down by (below the 4 m/s^2 discomfort brake)
RETIME_LEAVE_M = 0.5  # with `leave`: the log's later points this much further off still count
AHEAD_M = 1.0  # a state this far ahead of the log along its path is ahead (`--dagger-ahead`)


def retimed_target(
    scene: Scene,
    frame: int,
    sdv_now: np.ndarray,
    margin: float = 0.0,
    front: float | None = None,
    hold: bool = False,
    leave: bool = False,
    check: bool = True,
    ahead: bool = False,
    keep: bool = False,
) -> np.ndarray | None:
    """The label for an SDV state far behind the log on its path: (45, 3) world x, y, yaw,
    joining the path from the SDV's pose over 2 s. None where the state is not behind the
    log on its path, the path runs out, or the drive would hit something (come within
    `margin` metres of it) or cross a stop line on a light that is not green (the SDV's
    centre crossing it; with `front`, its front, `front` m ahead of the centre). With
    `hold` (and `front`), a drive that would cross such a line stops its front HOLD_GAP_M
    short of it until the light is green, braking up to HOLD_DECEL (`--dagger-hold`).
    The path is taken from the log's point nearest the SDV; with `leave`, from the last of
    the points that follow it within RETIME_LEAVE_M further (`--dagger-leave`): where the
    log stood (at a stop sign, in a queue), the speeds to reach are those it left with, not
    a replay of its wait, which the SDV standing there now has already waited. With `ahead`,
    for a state ahead of the log on its path (`--dagger-ahead`): the path is taken from the
    point the log will pass nearest the SDV, and the speeds to reach are the log's from now
    on (the lead kept, not given back; `leave` does not apply); with `keep` too, each speed
    to reach is at least the smaller of the SDV's speed now and the fastest the log drives
    from then to the horizon's end (a log slower than the SDV now that is as fast later, as
    one pulling away from a stand, is not a reason to slow; one that stays slower, or stops,
    is). Without `check`, the drive whether it is safe or not."""
    from core.geometry import arc_length
    from core.scene import LightState

    xy, yaw, v_log = scene.sdv.xy[0], scene.sdv.yaw[0], scene.sdv.speed[0]
    ok = scene.sdv.valid[0].copy()
    if ahead:
        ok[:frame] = False  # a point the log will pass
    else:
        ok[frame:] = False  # a point the log passed before now
    near = np.linalg.norm(xy - sdv_now[:2], axis=1)
    near[~ok | (np.abs(wrap_angle(yaw - sdv_now[2])) > RETIME_HEADING_RAD)] = np.inf
    j = int(near.argmin())
    if not near[j] <= RETIME_PATH_M or frame + 45 >= scene.num_frames:
        return None  # (a drive the scene ends before is not safe: `drive_is_safe`)
    if leave and not ahead:
        reach = near[j] + RETIME_LEAVE_M
        while j + 1 < len(near) and near[j + 1] <= reach:
            j += 1
    path = xy[j:][scene.sdv.valid[0, j:]]
    s_path = arc_length(path)
    at = frame if ahead else j  # the log's speeds from now on, or from where it was here
    speeds_to_reach = v_log[at:][scene.sdv.valid[0, at:]]
    if ahead and keep:
        horizon = speeds_to_reach[:46]  # now, and the 45 steps `_speed_profile` reaches for
        later = np.maximum.accumulate(horizon[::-1])[::-1]
        speeds_to_reach = speeds_to_reach.copy()
        speeds_to_reach[:46] = np.maximum(horizon, np.minimum(float(sdv_now[3]), later))
    heading_path = np.unwrap(yaw[j:][scene.sdv.valid[0, j:]])
    # from where the SDV is onto the path over 2 s, as `rejoining_sample` does
    start = np.array([*(sdv_now[:2] - xy[j]), wrap_angle(sdv_now[2] - yaw[j])])

    def drive(stop_s: float = np.inf, until: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
        s_k = _speed_profile(float(sdv_now[3]), speeds_to_reach, scene.dt, stop_s, until)
        if s_k is None or s_k[-1] > s_path[-1]:
            return None, s_k  # it cannot stop in time, or the log's path ends before it does
        on_path = [np.interp(s_k, s_path, c) for c in (path[:, 0], path[:, 1], heading_path)]
        return np.stack(on_path, -1) + fade_out(len(s_k), 20) * start, s_k

    target, s_k = drive()
    if target is not None and hold and front is not None:
        red = first_light_crossing(scene, frame, sdv_now, target, front)
        if red is not None:  # stop HOLD_GAP_M short of the line until its light is green
            k, t, row = red
            s_line = (s_k[k - 1] if k else 0.0) * (1 - t) + s_k[k] * t
            fut = frame + 1 + np.arange(len(target))
            green = np.flatnonzero(scene.lights.state[row, fut] == LightState.GREEN)
            green = green[green >= k]
            target, _ = drive(s_line - HOLD_GAP_M, int(green[0]) if len(green) else len(target))
    if target is None or not check:
        return target
    if not drive_is_safe(scene, frame, sdv_now, target, margin, front or 0.0):
        return None
    return target


HOLD_DECEL = 6.0  # m/s^2, the hardest a label braking for a light brakes (`--dagger-hold`)
HOLD_GAP_M = 0.5  # how far short of a light's stop line a holding label stops the SDV's front


def _speed_profile(
    v0: float, speeds_to_reach: np.ndarray, dt: float, stop_s: float = np.inf, until: int = 0
) -> np.ndarray | None:
    """(45,) metres driven at each step from speed `v0` (m/s), toward `speeds_to_reach[k +
    1]` at step k, the acceleration bounded by RETIME_ACCEL and RETIME_DECEL; before step
    `until`, also held to stop by `stop_s` metres (braking up to HOLD_DECEL where it must).
    None where it cannot stop by then."""
    v, s = v0, 0.0
    s_k = np.empty(45)
    for k in range(45):
        want = speeds_to_reach[min(k + 1, len(speeds_to_reach) - 1)]
        lo = -RETIME_DECEL * dt
        if k < until:
            # the speed that can still stop (at RETIME_DECEL) in the room left after this step
            room = max(0.0, stop_s - s)
            a = RETIME_DECEL
            cap = a * (-dt + np.sqrt(dt * dt + 2 * room / a))
            want = min(want, cap)
            lo = -HOLD_DECEL * dt
        v = max(0.0, v + float(np.clip(want - v, lo, RETIME_ACCEL * dt)))
        s += v * dt
        if k < until and s > max(stop_s, 0.0) + 1e-6:
            return None
        s_k[k] = s
    return s_k


def drive_is_safe(
    scene: Scene,
    frame: int,
    sdv_now: np.ndarray,
    target: np.ndarray,
    margin: float = 0.0,
    front: float = 0.0,
) -> bool:
    """Whether the SDV driving `target` ((45, 3) world x, y, yaw at frames frame+1.., from
    `sdv_now`) is safe in the world as logged from `frame` on: no logged agent's box and
    no static obstacle hit (nor come within `margin` metres of: the SDV's box grown by it on
    every side), no stop line crossed on a light that is not green at the step it is
    crossed (by the point `front` m ahead of the SDV's centre: 0, the centre; half its
    length, its front, as `core.metrics.red_light_violations` takes it). False where the
    scene ends before the drive does. `target` may be shorter than 45 steps."""

    if len(target) == 0 or frame + len(target) >= scene.num_frames:
        return False
    if first_hit(scene, frame, target, margin) is not None:
        return False
    return first_light_crossing(scene, frame, sdv_now, target, front) is None


def first_hit(
    scene: Scene, frame: int, target: np.ndarray, margin: float = 0.0
) -> tuple[int, int] | None:
    """Where the SDV driving `target` (as `drive_is_safe` takes it, to the scene's end)
    first hits something logged (comes within `margin` metres of it): (k, row), `target[k]`
    the first step that does and `row` the agent's in `scene.agents`, -1 for a static
    obstacle of the map (an agent first where both are hit at once); None where nothing is."""
    from core.collision import boxes_overlap

    horizon = min(len(target), scene.num_frames - 1 - frame)
    if horizon <= 0:
        return None
    fut = frame + 1 + np.arange(horizon)
    sdv_boxes = np.concatenate(
        [target[:horizon], np.broadcast_to(scene.sdv.size[0] + 2 * margin, (horizon, 2))], -1
    )  # (K, 5)
    hit = boxes_overlap(sdv_boxes[None], scene.agents.boxes()[:, fut]) & scene.agents.valid[:, fut]
    rows = np.flatnonzero(hit.any(1))
    first = list(zip(hit[rows].argmax(1).tolist(), rows.tolist(), strict=True))
    obs = scene.map.obstacles
    if len(obs):
        on = boxes_overlap(sdv_boxes[:, None], obs[None]).any(1)
        if on.any():
            first.append((int(np.argmax(on)), -1))
    return min(first, key=lambda kr: (kr[0], kr[1] < 0)) if first else None


PARKED_M = 1.0
"""A logged agent whose observed centres all lie within this of one another over the log
is parked (`moves_in_log`)."""


def moves_in_log(scene: Scene, row: int) -> bool:
    """Whether agent `row` of `scene.agents` moves over the log: its observed box centres
    span more than PARKED_M (a static obstacle of the map, row -1, does not)."""
    if row < 0:
        return False
    xy = scene.agents.xy[row][scene.agents.valid[row]]
    return len(xy) > 1 and float(np.ptp(xy, axis=0).max()) > PARKED_M


def first_light_crossing(
    scene: Scene, frame: int, sdv_now: np.ndarray, target: np.ndarray, front: float = 0.0
) -> tuple[int, float, int] | None:
    """Where the SDV driving `target` (as `drive_is_safe` takes it) first crosses a stop
    line on a light that is not green at the step it is crossed, by the point `front` m
    ahead of its centre: (k, t, row), the crossing lying between `target[k - 1]` (`sdv_now`
    for k = 0) and `target[k]` at fraction t of the way, and the light's row in
    `scene.lights.state`; None where it crosses none."""
    from core.rules import crossings, stop_lines
    from core.scene import LightState

    lines = stop_lines(scene)
    steps = np.concatenate([sdv_now[None, :3], target[:, :3]])
    pts = steps[:, :2] + front * np.stack([np.cos(steps[:, 2]), np.sin(steps[:, 2])], -1)
    k, j = crossings(lines, pts)
    fut = frame + 1 + k
    bad = scene.lights.state[lines.rows[j], fut] != LightState.GREEN
    if not bad.any():
        return None
    i = int(np.flatnonzero(bad)[0])
    lon = (pts[k[i] : k[i] + 2] - lines.points[j[i]]) @ lines.directions[j[i]]
    t = float(-lon[0] / max(lon[1] - lon[0], 1e-9))
    return int(k[i]), t, int(lines.rows[j[i]])


def rejoining_target(scene: Scene, frame: int, sdv_now: np.ndarray, steps: int) -> np.ndarray:
    """The label `rejoining_sample` gives, in the world: (K, 3) x, y, yaw at frames
    frame+1..frame+K (K ≤ 45, as far as the scene runs), the log's future shifted by the
    SDV's offset from the log now, the shift easing to nothing over `steps`."""
    fut = frame + 1 + np.arange(min(45, scene.num_frames - 1 - frame))
    now = sdv_state_at(scene, frame)
    w = fade_out(45, steps)[: len(fut)]
    xy = scene.sdv.xy[0, fut] - w * (now[:2] - sdv_now[:2])[None]
    yaw = np.unwrap(scene.sdv.yaw[0, fut]) - w[:, 0] * wrap_angle(now[2] - sdv_now[2])
    return np.concatenate([xy, yaw[:, None]], -1)


STOP_DECEL = 4.0  # m/s^2, how hard a stopping label brakes (the discomfort threshold)
BRAKE_DECEL = 6.0  # m/s^2, how hard a "brake" label brakes where STOP_DECEL is not safe


def stopping_target(scene: Scene, sdv_now: np.ndarray, decel: float = STOP_DECEL) -> np.ndarray:
    """(45, 3) world x, y, yaw: the SDV braking at `decel` (m/s^2) on its heading to a
    standstill (where any drive on would hit something)."""
    dt = scene.dt
    v = np.maximum(0.0, sdv_now[3] - decel * dt * np.arange(1, 46))
    s = np.cumsum(v * dt)
    c, sn = np.cos(sdv_now[2]), np.sin(sdv_now[2])
    xy = sdv_now[:2] + s[:, None] * np.array([c, sn])
    return np.concatenate([xy, np.full((45, 1), sdv_now[2])], -1)


def world_sample(
    scene: Scene,
    frame: int,
    fcfg: FeatureConfig,
    pieces,
    sdv_now: np.ndarray,
    sdv_speeds: np.ndarray | None,
    target: np.ndarray,
) -> tuple[Features, Targets]:
    """The sample at an SDV state off the log labelled by `target` ((45, 3) world x, y,
    yaw)."""
    from core.features import to_frame

    f = featurize(scene, frame, fcfg, pieces, sdv_now=sdv_now, sdv_speeds=sdv_speeds)
    t = targets(scene, frame, f)
    sdv = np.concatenate(
        [to_frame(target[:, :2], f.pose), np.unwrap(wrap_angle(target[:, 2] - f.pose[2]))[:, None]],
        -1,
    ).astype(np.float32)
    return f, Targets(sdv, np.ones(len(sdv), bool), t.agents, t.agents_mask, False)


@dataclass(frozen=True, eq=False)
class SceneSamples:
    """A training scene, its map pieces and the frames it gives samples at."""

    seed: int  # the synth seed; real scenes count down from -1
    scene: Scene
    pieces: object
    frames: tuple[int, ...]
    repeat: int = 1  # samples per frame an epoch
    family: str | None = None  # a family given by name (`TrainConfig.family_scenes`)
    uri: str | None = None  # a real scene's URI (`real_key`), None for a synthetic one


def load_scenes(seeds: range, cfg: TrainConfig, progress=None) -> list[SceneSamples]:
    """The synthetic scenes `seeds`, then `cfg.family_scenes`, then `cfg.real_scenes`
    (seeds -1, -2, ...)."""
    from core.sources import load_scene
    from core.synth import generate

    out = []
    named = [(s, fam) for fam, lo, hi in cfg.family_scenes for s in range(lo, hi)]
    for seed, fam in [(s, None) for s in seeds] + named:
        scene = generate(seed, fam)
        pieces = map_pieces(scene, cfg.features)
        frames = tuple(sample_frames(scene, cfg.frame_stride))
        out.append(SceneSamples(seed, scene, pieces, frames, family=fam))
        if progress is not None:
            progress.update(1)
    for k, uri in enumerate(cfg.real_scenes):
        scene = load_scene(uri)
        frames = tuple(sample_frames(scene, cfg.real_stride))
        if not frames:
            raise SpnVizError(f"{uri}: too short to train on (needs 1 s of history and 4.5 s)")
        pieces = map_pieces(scene, cfg.features)
        out.append(SceneSamples(-1 - k, scene, pieces, frames, cfg.real_repeat, uri=real_key(uri)))
    return out


def real_key(uri: str) -> str:
    """A real scene's URI as a DAgger state names it: its path made absolute and resolved
    (`av2:./x` and `av2:/abs/x` are one scene), the query kept."""
    from core.sources import SOURCES

    scheme, sep, rest = uri.partition(":")
    if not (sep and scheme in SOURCES):  # a bare path: its kind by its name
        return os.path.realpath(uri)
    path, q, query = rest.partition("?")
    return f"{scheme}:{os.path.realpath(path)}{q}{query}"


def family_code(seed: int, family: str | None) -> int:
    """The family of `synth:SEED` (None) or `synth:SEED?family=NAME` as its index in
    `ALL_FAMILIES` (the generator's own order): what a DAgger states file records, so that a
    seed's cycle scene and its scene of a family by name stay apart."""
    from core.synth import ALL_FAMILIES, family_of

    return list(ALL_FAMILIES).index(family_of(seed) if family is None else family)


def state_scenes(scenes: list[SceneSamples]) -> dict[tuple[int, int] | str, SceneSamples]:
    """The scenes by what a DAgger state names: a synthetic one by (seed, `family_code`)
    (`synth:5` and `synth:5?family=parking_lot` two keys), a real one by its `real_key`."""
    return {
        s.uri if s.uri is not None else (s.seed, family_code(s.seed, s.family)): s for s in scenes
    }


def epoch_samples(
    scenes: list[SceneSamples], cfg: TrainConfig, rng: np.random.Generator | None
) -> list[tuple[Features, Targets]]:
    """One epoch's samples: perturbed afresh with `rng` (None: the log, unperturbed), each
    synthetic scene made realistic afresh where `cfg.realism` says (`core.augment`)."""
    out: list[tuple[Features, Targets]] = []
    for sc in scenes:
        scene = sc.scene
        if rng is not None and cfg.realism is not None and sc.seed >= 0:
            scene = realistic(scene, rng, cfg.realism)  # the map is untouched: same pieces
        for fr in sc.frames:
            for _ in range(sc.repeat if rng is not None else 1):
                if rng is not None and cfg.perturb is not None:
                    pose = bool(rng.uniform() < cfg.perturb.probability)
                    out.append(
                        perturbed_sample(scene, fr, cfg.features, sc.pieces, cfg.perturb, rng, pose)
                    )
                else:
                    f = featurize(scene, fr, cfg.features, sc.pieces)
                    out.append((f, targets(scene, fr, f)))
    return out


def build_samples(seeds: range, cfg: TrainConfig, rng: np.random.Generator | None, progress=None):
    """Samples of the synthetic scenes `seeds` (perturbed with `rng`, None: the log); the
    family and real scenes of `cfg` are not among them."""
    from dataclasses import replace

    cfg = replace(cfg, real_scenes=(), family_scenes=())
    return epoch_samples(load_scenes(seeds, cfg, progress), cfg, rng)


# the policy a DAgger round's rollouts drive unless told: MinCostCC with the exact check
DEFAULT_DAGGER_POLICY = "mincostcc:0.05:0"

# DAgger states further from the log than this are not labelled by it (the log's future
# from 20 m back is no target for the SDV there)
DAGGER_MAX_OFFSET_M = 12.0


_ROLLOUT = {}


def _rollout_init(checkpoint: str, policy: str) -> None:
    from core.planner import Planner

    torch.set_num_threads(1)
    # torch: each DAgger round has new weights, an ONNX export each would cost more than it saves
    _ROLLOUT["planner"] = Planner.from_checkpoint(checkpoint, policy, backend="torch")


def _rollout_one(args: tuple[tuple[int, str | None] | str, int]) -> tuple[tuple, list]:
    """One scene's closed-loop states every `stride` frames: its key ((seed, family code)
    for a synthetic scene, (-1, -1, `real_key`) for a real one's URI) and rows (frame, sdv
    (5,), speeds (Ks,), metres off the log)."""
    from core.sim import simulate
    from core.sources import load_scene
    from core.synth import generate

    which, stride = args
    planner = _ROLLOUT["planner"]
    ks = planner.sdv_history
    if isinstance(which, str):
        scene, key = load_scene(which), (-1, -1, real_key(which))
    else:
        seed, family = which
        scene, key = generate(seed, family), (seed, family_code(seed, family), "")
    run = simulate(scene, planner, "closed_loop")
    rows = []
    for i, f in enumerate(run.frames):
        if f not in range(10, scene.num_frames - 45, stride):
            continue
        back = np.arange(1, ks + 1)
        logged = scene.sdv.speed[0, np.clip(f - back, 0, None)]
        speeds = np.where(i - back >= 0, run.sdv[np.clip(i - back, 0, None), 3], logged)
        rows.append(
            (
                int(f),
                run.sdv[i].copy(),
                speeds,
                float(np.linalg.norm(run.sdv[i, :2] - scene.sdv.xy[0, f])),
            )
        )
    return key, rows


def rollout_states(
    checkpoint: str | os.PathLike,
    seeds: range | Sequence[tuple[int, str | None]],
    out_path: str | os.PathLike,
    policy: str = DEFAULT_DAGGER_POLICY,
    stride: int = 5,
    processes: int = 1,
    progress=None,
    real: Sequence[str] = (),
    real_stride: int = 2,
) -> dict:
    """Roll `checkpoint` out closed loop (log-replay agents) on the synthetic scenes `seeds`
    (a range of `synth:SEED`, or (seed, family name or None) pairs) and the real scenes
    `real` (URIs), and keep, every `stride` frames (`real_stride` on a real scene) where
    the log has 4.5 s of future, the SDV state it reached and its past speeds: the states
    of a DAgger round. Written to `out_path` (.npz, atomically; a real scene's states have
    seed and family -1 and its `real_key` in the `uri` column, a synthetic one's ""); returns
    summary figures."""
    import multiprocessing as mp

    from core.fileio import atomic_path

    pairs = [(s, None) for s in seeds] if isinstance(seeds, range) else list(seeds)
    work = [((int(s), fam), stride) for s, fam in pairs] + [(u, real_stride) for u in real]
    results = []
    if processes <= 1:
        _rollout_init(str(checkpoint), policy)
        for w in work:
            results.append(_rollout_one(w))
            if progress is not None:
                progress.update(1)
    else:
        ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
        with ctx.Pool(processes, _rollout_init, (str(checkpoint), policy)) as pool:
            for r in pool.imap_unordered(_rollout_one, work):
                results.append(r)
                if progress is not None:
                    progress.update(1)
    results.sort(key=lambda r: r[0])
    rows = [(*key, *row) for key, rs in results for row in rs]
    ks = len(rows[0][5]) if rows else 0
    arrays = {
        "seed": np.array([r[0] for r in rows], np.int64),
        "family": np.array([r[1] for r in rows], np.int64),
        "uri": np.array([r[2] for r in rows], np.str_),
        "frame": np.array([r[3] for r in rows], np.int64),
        "sdv": np.array([r[4] for r in rows], np.float64).reshape(-1, 5),
        "speeds": np.array([r[5] for r in rows], np.float64).reshape(-1, ks),
    }
    with atomic_path(out_path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    off = np.array([r[6] for r in rows])
    real_rows = arrays["uri"] != ""
    return {
        "states": len(off),
        "real_states": int(real_rows.sum()),
        "median_offset_m": float(np.median(off)) if len(off) else 0.0,
        "real_median_offset_m": float(np.median(off[real_rows])) if real_rows.any() else 0.0,
        "beyond_max_offset": int((off > DAGGER_MAX_OFFSET_M).sum()),
    }


def dagger_samples(
    states: dict, scenes: dict[tuple[int, int] | str, SceneSamples], cfg: TrainConfig
) -> list[tuple[Features, Targets]]:
    """Samples at the states a planner reached (`rollout_states`), labelled by the log's
    future: rejoining it over 2 s, or up to 4.5 s the further off the SDV is; with
    `cfg.dagger_retime`, states further off than DAGGER_MAX_OFFSET_M but behind the log on
    its path are labelled by `retimed_target` where that drive is safe (else dropped).
    `scenes` by what a state names (`state_scenes`): a state of another scene is skipped. A
    real scene's state counts as its frames do: `repeat` samples an epoch (the same one)."""
    out = []
    for seed, fam, uri, frame, sdv, speeds in zip(
        states["seed"],
        states["family"],
        states.get("uri", [""] * len(states["seed"])),
        states["frame"],
        states["sdv"],
        states["speeds"],
        strict=True,
    ):
        sc = scenes.get(str(uri) if uri else (int(seed), int(fam)))
        if sc is None:
            continue
        lb = dagger_label(sc.scene, int(frame), sdv, cfg)
        args = (sc.scene, int(frame), cfg.features, sc.pieces, sdv, speeds)
        if lb.kind == "rejoin":
            out += [rejoining_sample(*args, lb.steps)] * sc.repeat
        elif lb.target is not None:
            out += [world_sample(*args, lb.target)] * sc.repeat
    return out


DAGGER_LABELS = ("rejoin", "ahead", "retimed", "stop", "hold", "brake", "dropped")
REJOIN_SOONEST = 10  # steps (1 s): the quickest a label rejoins the log to keep clear


@dataclass(frozen=True, eq=False)
class DaggerLabel:
    """How a DAgger state is labelled (`dagger_label`)."""

    kind: str  # one of DAGGER_LABELS
    # (45, 3) world x, y, yaw: for "ahead", "retimed", "stop", "hold", "brake"
    target: np.ndarray | None = None
    steps: int = 0  # for "rejoin": the steps the label rejoins the log's future over


def lead_on_log(scene: Scene, frame: int, sdv: np.ndarray) -> float:
    """How far (m) the SDV state `sdv` is ahead of the log at `frame` along the log's path
    (`core.metrics.along_log`, as passiveness measures it): negative behind it."""
    from core.metrics import along_log

    s_sdv, s_log = along_log(scene.sdv, sdv[None, :2])
    return float(s_sdv[0] - s_log[frame])


def rejoin_steps(off: float) -> int:
    """Steps a DAgger state `off` metres from the log rejoins it over: 2 s, up to 4.5 s the
    further off it is."""
    return int(np.clip(20 * max(1.0, off / 3.0), 20, 45))


def dagger_label(scene: Scene, frame: int, sdv: np.ndarray, cfg: TrainConfig) -> DaggerLabel:
    """How a DAgger state (SDV x, y, yaw, v, a off the log at `frame`) is labelled. Within
    DAGGER_MAX_OFFSET_M of the log the label rejoins the log's future over `rejoin_steps`;
    with `cfg.dagger_safe` only where that drive is safe (`drive_is_safe`), else the log's
    path at the SDV's own pace (`retimed_target`), else braking to a standstill where that
    is safe, else none. With `cfg.dagger_clearance` too, where the log's own drive keeps
    that clearance to everything logged, the label must keep it: the rejoin is taken sooner,
    0.5 s at a time and no sooner than REJOIN_SOONEST steps, where that keeps it, and the
    other labels are held to it.
    Further off, with `cfg.dagger_retime`, `retimed_target` or none.
    With `cfg.dagger_hold`, a light's stop line is crossed where the SDV's front crosses it
    (as the metric of red lights run takes it), and where no label above is safe, one that
    stops the SDV's front short of a light that is not green is ("hold"): the log's path at
    the SDV's pace until the line and there until the light is green (`retimed_target`),
    else braking on its heading to stop short of the line ahead, up to HOLD_DECEL.
    With `cfg.dagger_leave`, `retimed_target` takes the log's speeds from where it left the
    place the SDV is at (its `leave`).
    With `cfg.dagger_brake`, a state no label above is safe for, near the log or far behind
    it, is labelled by braking to a stop on its heading at STOP_DECEL, else BRAKE_DECEL,
    where that is safe ("brake"): the state of a contact foreseen, where the rounds' own
    contacts show the plans not braking (`core.anatomy`). With `cfg.dagger_brake_moving`
    too, only where the drive on (the rejoin near the log; far off it, the log's path at the
    SDV's pace, else, ahead of the log or off its path, on its heading at its speed), held
    to the labels' margin, first comes to a road user that moves in the log (`first_hit`,
    `moves_in_log`) or, coming to nothing, crosses a light that is not green: not where it
    comes to a vehicle parked all along or a static obstacle (a state the round's own
    closeness to it made, where a brake teaches waiting beside what the log passes), nor
    where it comes to nothing (a state ahead of the log with nothing in its way, where a
    brake teaches stopping on an open road).
    With `cfg.dagger_ahead`, a state AHEAD_M or more ahead of the log along its path
    (`lead_on_log`) is first labelled by the log's path at the log's pace from now, the lead
    kept (`retimed_target`'s `ahead`), where that is safe, held to the margin as the other
    labels are ("ahead"); else as above. The rejoin from ahead of the log gives the lead
    back: it drives a median 0.73 of the SDV's own pace in its first 2 s on the real samples
    (`benchmarks/label_lead.py`), and a model trained on such states learns to hold back.
    With `cfg.dagger_ahead_keep` too, the ahead label does not slow for a log that is slower
    now but as fast later in the horizon (`retimed_target`'s `keep`)."""
    off = float(np.linalg.norm(sdv[:2] - scene.sdv.xy[0, frame]))
    steps = rejoin_steps(off)
    front = float(scene.sdv.size[0, 0]) / 2 if cfg.dagger_hold else None
    leave = cfg.dagger_leave
    ahead = cfg.dagger_ahead and lead_on_log(scene, frame, sdv) >= AHEAD_M
    keep = cfg.dagger_ahead_keep
    if off > DAGGER_MAX_OFFSET_M:
        if not cfg.dagger_retime:
            return DaggerLabel("dropped")
        on = retimed_target(
            scene, frame, sdv, front=front, leave=leave, check=False, ahead=ahead, keep=keep
        )
        if on is not None and drive_is_safe(scene, frame, sdv, on, 0.0, front or 0.0):
            return DaggerLabel("ahead" if ahead else "retimed", on)
        if not cfg.dagger_brake_moving:
            on = None
        elif on is None:
            on = stopping_target(scene, sdv, 0.0)  # on, on its heading at its speed
        return _brake_label(scene, frame, sdv, 0.0, front, cfg, on, hold_first=True)
    if not cfg.dagger_safe:
        return DaggerLabel("rejoin", steps=steps)
    at = front or 0.0
    margin = 0.0
    if cfg.dagger_clearance > 0:
        log = sdv_state_at(scene, frame)
        if drive_is_safe(scene, frame, log, rejoining_target(scene, frame, log, steps),
                         cfg.dagger_clearance, at):  # fmt: skip
            margin = cfg.dagger_clearance
    if ahead:
        target = retimed_target(scene, frame, sdv, margin, front, ahead=True, keep=keep)
        if target is not None:
            return DaggerLabel("ahead", target)
    tries = [steps] if margin == 0 else range(steps, REJOIN_SOONEST - 1, -5)
    for k in tries:
        if drive_is_safe(scene, frame, sdv, rejoining_target(scene, frame, sdv, k), margin, at):
            return DaggerLabel("rejoin", steps=k)
    target = retimed_target(scene, frame, sdv, margin, front, leave=leave)
    if target is not None:
        return DaggerLabel("retimed", target)
    stop = stopping_target(scene, sdv)
    horizon = max(0, min(45, scene.num_frames - 1 - frame))
    if drive_is_safe(scene, frame, sdv, stop[:horizon], margin, at):
        return DaggerLabel("stop", stop)
    on = rejoining_target(scene, frame, sdv, steps) if cfg.dagger_brake_moving else None
    return _brake_label(scene, frame, sdv, margin, front, cfg, on, hold_first=False)


def _brake_label(
    scene: Scene,
    frame: int,
    sdv: np.ndarray,
    margin: float,
    front: float | None,
    cfg: TrainConfig,
    drive_on: np.ndarray | None,
    hold_first: bool,
) -> DaggerLabel:
    """`dagger_label`'s last resorts: the hold label (`_hold_label`), then with
    `cfg.dagger_brake` a brake to a stop on the SDV's heading that hits nothing (no `margin`:
    it is the last resort) and stops short of a light that is not green, else none: at
    BRAKE_DECEL, and first at STOP_DECEL where `hold_first` (far behind the log; near it
    the "stop" label has tried STOP_DECEL already, held to the clearance margin). With
    `cfg.dagger_brake_moving`, only for a moving hazard on `drive_on` (`_moving_hazard`: the
    drive on, (K, 3) as `drive_is_safe` takes it)."""
    held = _hold_label(scene, frame, sdv, margin, front, cfg.dagger_leave)
    if held.kind != "dropped" or not cfg.dagger_brake:
        return held
    if cfg.dagger_brake_moving and not _moving_hazard(scene, frame, sdv, drive_on, margin, front):
        return held
    horizon = max(0, min(45, scene.num_frames - 1 - frame))
    for decel in (STOP_DECEL, BRAKE_DECEL) if hold_first else (BRAKE_DECEL,):
        stop = stopping_target(scene, sdv, decel)
        if drive_is_safe(scene, frame, sdv, stop[:horizon], 0.0, front or 0.0):
            return DaggerLabel("brake", stop)
    return held


def _moving_hazard(
    scene: Scene,
    frame: int,
    sdv: np.ndarray,
    drive_on: np.ndarray,
    margin: float,
    front: float | None,
) -> bool:
    """Whether `drive_on` first comes within `margin` of a road user that moves in the log,
    or, coming to nothing, crosses a light that is not green."""
    hit = first_hit(scene, frame, drive_on, margin)
    if hit is not None:
        return moves_in_log(scene, hit[1])
    return first_light_crossing(scene, frame, sdv, drive_on, front or 0.0) is not None


def _hold_label(
    scene: Scene, frame: int, sdv: np.ndarray, margin: float, front: float | None, leave: bool
) -> DaggerLabel:
    """`dagger_label`'s last resort with `cfg.dagger_hold` (`front`: half the SDV's length;
    None: off): a safe drive that stops short of a light that is not green, else none."""
    if front is None:
        return DaggerLabel("dropped")
    target = retimed_target(scene, frame, sdv, margin, front, hold=True, leave=leave)
    if target is not None:
        return DaggerLabel("hold", target)
    from core.rules import line_ahead, stop_lines
    from core.scene import LightState

    lines = stop_lines(scene)
    j, gap = line_ahead(lines, sdv[:2], float(sdv[2]), front)
    if j < 0 or scene.lights.state[lines.rows[j], frame] == LightState.GREEN:
        return DaggerLabel("dropped")
    room = gap - HOLD_GAP_M
    decel = float(sdv[3]) ** 2 / (2 * room) if room > 0 else np.inf
    if decel > HOLD_DECEL:
        return DaggerLabel("dropped")
    stop = stopping_target(scene, sdv, max(decel, STOP_DECEL))
    horizon = max(0, min(45, scene.num_frames - 1 - frame))
    if drive_is_safe(scene, frame, sdv, stop[:horizon], margin, front):
        return DaggerLabel("hold", stop)
    return DaggerLabel("dropped")


MAX_STATES_BYTES = 2 * 2**30
"""Size of a DAgger states file, and what its arrays may decode to (a round on 500 scenes
writes about 1 MB)."""
_STATES = {"seed": "i", "frame": "i", "sdv": "f", "speeds": "f", "family": "i", "uri": "U"}
# files written before them hold synthetic states only (before "family", `synth:SEED` ones)
_STATES_OPTIONAL = ("family", "uri")
MAX_URI_CHARS = 4096  # a real scene's `real_key` in a states file


RUN_FILES = ("last.safetensors", "last.json", "dagger_states.npz")
"""What a training run writes in its folder."""


def check_run_folder(out: str | os.PathLike) -> Path:
    """`out` as a training run's folder: new, or holding under `RUN_FILES`' names only what
    a training run wrote there (an spn-viz checkpoint, its record, DAgger states); someone
    else's `last.json` is a `SpnVizError`, never overwritten."""
    from core.checkpoint import read_metadata

    out = Path(out)
    here = {n: (out / n).exists() or (out / n).is_symlink() for n in RUN_FILES}
    why = ""
    if here["last.safetensors"]:
        try:
            read_metadata(out / "last.safetensors")
        except SpnVizError as e:
            why = f"its last.safetensors is not a training run's ({e})"
    elif here["last.json"]:
        why = "it holds a last.json without the last.safetensors a training run writes with it"
    if not why and here["dagger_states.npz"]:
        try:
            read_states(out / "dagger_states.npz")
        except SpnVizError as e:
            why = f"its dagger_states.npz is not a training run's ({e})"
    if why:
        raise SpnVizError(f"{out}: not a training run's folder: {why}; give another --out")
    return out


def read_states(path: str | os.PathLike) -> dict:
    """A DAgger states file written by `rollout_states` (no pickles), read by the one way
    to open a user's file; each array's header is checked (kind, shape, declared size)
    before the array is read, and the arrays must describe the same states."""
    import zipfile

    from core.fileio import open_input

    fmt = np.lib.format
    out = {}
    with open_input(path, MAX_STATES_BYTES, "a DAgger states file", SpnVizError) as f:
        try:
            with zipfile.ZipFile(f) as zf:
                infos = {i.filename: i for i in zf.infolist()}
                missing = [
                    k for k in _STATES if f"{k}.npy" not in infos and k not in _STATES_OPTIONAL
                ]
                if missing:
                    raise SpnVizError(f"{path}: not a DAgger states file (no {', '.join(missing)})")
                held = {k: kind for k, kind in _STATES.items() if f"{k}.npy" in infos}
                if sum(infos[f"{k}.npy"].file_size for k in held) > MAX_STATES_BYTES:
                    raise SpnVizError(f"{path}: its arrays decode to more than {MAX_STATES_BYTES}")
                for k, kind in held.items():
                    with zf.open(f"{k}.npy") as m:
                        version = fmt.read_magic(m)
                        read = (
                            fmt.read_array_header_1_0
                            if version == (1, 0)
                            else fmt.read_array_header_2_0
                        )
                        shape, _, dtype = read(m)
                    if dtype.kind != kind or dtype.hasobject:
                        want = {"i": "integer", "f": "float", "U": "text"}[kind]
                        raise SpnVizError(f"{path}: {k} is {dtype}, not {want}")
                    if kind == "U" and dtype.itemsize > 4 * MAX_URI_CHARS:
                        raise SpnVizError(f"{path}: {k} holds text over {MAX_URI_CHARS} chars")
                    if (
                        int(np.prod(shape, dtype=object)) * dtype.itemsize
                        > infos[f"{k}.npy"].file_size
                    ):
                        raise SpnVizError(f"{path}: {k}'s shape {shape} is larger than its data")
                    with zf.open(f"{k}.npy") as m:
                        out[k] = fmt.read_array(m, allow_pickle=False)
        except SpnVizError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
            raise SpnVizError(f"{path}: not a readable DAgger states file ({e})") from None
    n = len(out["seed"])
    if (
        out["seed"].ndim != 1
        or out["frame"].shape != (n,)
        or out["sdv"].shape != (n, 5)
        or out["speeds"].ndim != 2
        or len(out["speeds"]) != n
    ):
        raise SpnVizError(
            f"{path}: arrays of {n} states do not agree (frame {out['frame'].shape}, sdv "
            f"{out['sdv'].shape}, speeds {out['speeds'].shape})"
        )
    if not (np.isfinite(out["sdv"]).all() and np.isfinite(out["speeds"]).all()):
        raise SpnVizError(f"{path}: NaN or inf in the states")
    from core.synth import ALL_FAMILIES

    if "family" not in out:
        out["family"] = np.array([family_code(int(s), None) for s in out["seed"]], np.int64)
    if "uri" not in out:
        out["uri"] = np.full(n, "", np.str_)
    real = out["uri"] != ""
    if (
        out["family"].shape != (n,)
        or out["uri"].shape != (n,)
        or not np.isin(out["family"][~real], range(len(ALL_FAMILIES))).all()
        or not (out["family"][real] == -1).all()
    ):
        raise SpnVizError(
            f"{path}: its family column is not {n} codes of 0..{len(ALL_FAMILIES) - 1} "
            "(-1 where a state names a real scene's uri)"
        )
    return out


@torch.no_grad()
def evaluate(
    model: SafePathNet,
    samples,
    batch_size: int = 128,
    horizon: int = 30,
    loss_cfg: LossConfig | None = None,
) -> dict:
    """Open loop over `samples`: minADE@3s, the most probable plan's ADE and constant
    velocity's; the plan probabilities (mean p_max, entropy, mean p per expert) next to how
    often each expert is the WTA winner (the matcher's pick) and the closest plan."""
    loss_cfg = LossConfig() if loss_cfg is None else loss_cfg
    model.eval()
    sd_min, sd_top, sd_cv, ag_min, ag_cv, n_s, n_a = 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0
    spread, n_fast = 0.0, 0
    n = model.cfg.num_plans
    p_max, entropy, p_sum = 0.0, 0.0, np.zeros(n)
    wins, closest = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for i in range(0, len(samples), batch_size):
        chunk = samples[i : i + batch_size]
        batch = collate([f for f, _ in chunk], [t for _, t in chunk])
        out = model(batch)
        gt = batch["sdv_target"][:, :horizon, :2]
        d = (out["plans"][:, :, :horizon, :2] - gt[:, None]).norm(dim=-1).mean(-1)  # (B, N)
        sd_min += d.min(1).values.sum().item()
        sd_top += d.gather(1, out["plan_logits"].argmax(1, keepdim=True)).sum().item()
        probs = torch.softmax(out["plan_logits"], -1)
        p_max += probs.max(-1).values.sum().item()
        entropy += -(probs * torch.log(probs.clamp(min=1e-12))).sum(-1).sum().item()
        p_sum += probs.sum(0).numpy()
        closest += np.bincount(d.argmin(1).numpy(), minlength=n)
        w = safepathnet_loss(out, batch, loss_cfg)["winner_wta"].numpy()
        wins += np.bincount(w[w >= 0], minlength=n)
        v = batch["sdv_state"][:, 3]
        tt = torch.arange(1, horizon + 1) * 0.1
        cv = torch.stack([v[:, None] * tt, torch.zeros_like(v[:, None] * tt)], -1)
        sd_cv += (cv - gt).norm(dim=-1).mean(-1).sum().item()
        n_s += len(chunk)
        fast = v > 5.0  # plan diversity: mean pairwise distance of the plans' end points
        if fast.any():
            end = out["plans"][fast][:, :, -1, :2]  # (F, N, 2)
            pd = (end[:, :, None] - end[:, None]).norm(dim=-1)
            n = end.shape[1]
            spread += (pd.sum((1, 2)) / max(n * (n - 1), 1)).sum().item()
            n_fast += int(fast.sum())
        tm = batch["agent_target_mask"][..., :horizon]
        full = tm.all(-1) & batch["agent_valid"]  # agents observed over the whole 3 s
        if full.any():
            ga = batch["agent_target"][..., :horizon, :2]
            da = (
                (out["agents"][..., :horizon, :2] - ga[:, :, None]).norm(dim=-1).mean(-1)
            )  # (B, A, M)
            ag_min += da.min(-1).values[full].sum().item()
            cur = batch["agents"][:, :, 0]
            from core.features import XY_SCALE

            p0 = cur[..., :2] / XY_SCALE
            p1 = batch["agents"][:, :, 1, :2] / XY_SCALE
            ok1 = batch["agents_mask"][:, :, 1]
            vel = torch.where(ok1[..., None], (p0 - p1) / 0.1, torch.zeros_like(p0))
            cva = p0[:, :, None] + vel[:, :, None] * tt[None, None, :, None]
            ag_cv += (cva - ga).norm(dim=-1).mean(-1)[full].sum().item()
            n_a += int(full.sum())
    model.train()
    return {
        "sdv_min_ade_3s": sd_min / max(n_s, 1),
        "sdv_top_ade_3s": sd_top / max(n_s, 1),
        "sdv_cv_ade_3s": sd_cv / max(n_s, 1),
        "agent_min_ade_3s": ag_min / max(n_a, 1),
        "agent_cv_ade_3s": ag_cv / max(n_a, 1),
        "sdv_endpoint_spread_m": spread / max(n_fast, 1),
        "plan_p_max": p_max / max(n_s, 1),
        "plan_entropy": entropy / max(n_s, 1),
        "mean_plan_prob": (p_sum / max(n_s, 1)).round(4).tolist(),
        "winner_share": (wins / max(int(wins.sum()), 1)).round(4).tolist(),
        "closest_share": (closest / max(n_s, 1)).round(4).tolist(),
        "samples": n_s,
        "agents": n_a,
    }


def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = True, log=print) -> dict:
    """Train and write `out_dir`/last.safetensors every epoch: weights, metadata and the
    optimizer's state in one file renamed into place (so a kill never leaves them out of
    step), plus a .json copy of the metadata."""
    from tqdm import tqdm

    ddp = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if ddp:
        import torch.distributed as dist

        dist.init_process_group("gloo" if not torch.cuda.is_available() else "nccl")
        rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device(
        f"cuda:{rank % torch.cuda.device_count()}" if torch.cuda.is_available() else "cpu"
    )
    out = Path(out_dir)
    check_run_folder(out)
    torch.manual_seed(cfg.seed)
    model = SafePathNet(get_config(cfg.config)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start_epoch, history = 0, []
    if cfg.init is not None:
        from core.checkpoint import load_model, read_config
        from core.model import widened_state

        init_cfg = read_config(cfg.init)
        if model.cfg.agent_extent and not init_cfg.agent_extent:
            init_model, _ = load_model(cfg.init, init_cfg)
            try:
                model.load_state_dict(widened_state(init_model, model.cfg))
            except ValueError as e:
                raise SpnVizError(f"--init {cfg.init}: {e}") from None
            log(f"initialised from {cfg.init} (agent-extent inputs added at zero)")
        else:
            init_model, _ = load_model(cfg.init, model.cfg)
            model.load_state_dict(init_model.state_dict())
            log(f"initialised from {cfg.init}")
    last = out / "last.safetensors"
    if resume and last.exists():
        from core.checkpoint import load_model

        resumed, meta = load_model(last, model.cfg)  # checked against the config
        model.load_state_dict(resumed.state_dict())
        load_optimizer_state(last, opt, read_checkpoint(last)[0], meta)
        start_epoch, history = meta["epoch"], meta.get("history", [])
        side = last.with_suffix(".json")
        try:
            from core.fileio import read_input_json

            lagging = read_input_json(side, 2**20, "a training record").get("epoch") != start_epoch
        except (SpnVizError, AttributeError):
            lagging = True
        if lagging:  # a kill between the two renames: the weights' metadata is the truth
            write_side_json(last, meta)
            log(f"{side}: rewritten from {last} (it lagged behind the weights)")
        log(f"resumed from {last} at epoch {start_epoch}")
    t0 = time.time()
    lo, hi = cfg.seeds
    named = sum(b - a for _, a, b in cfg.family_scenes)
    bar = tqdm(total=hi - lo + named, desc="scenes", disable=rank != 0)
    scenes = load_scenes(range(lo, hi), cfg, progress=bar)
    bar.close()
    dagger = []
    if cfg.dagger is not None:
        by_key = state_scenes(scenes)
        for path in (cfg.dagger, *cfg.dagger_also):
            dagger += dagger_samples(read_states(path), by_key, cfg)
    val = build_samples(range(*cfg.val_seeds), cfg, None)
    n_samples = sum(len(s.frames) * s.repeat for s in scenes) + len(dagger)
    log(
        f"{n_samples} training samples a epoch ({len(dagger)} DAgger), "
        f"{len(val)} validation samples ({time.time() - t0:.0f} s)"
    )
    net = model
    if ddp:
        net = torch.nn.parallel.DistributedDataParallel(model)
    steps_per_epoch = math.ceil(n_samples / (cfg.batch_size * world))
    total = steps_per_epoch * cfg.epochs
    warmup = min(300, total // 10 + 1)

    def lr_at(step: int) -> float:  # linear warm-up, then cosine decay to zero
        return (
            cfg.lr
            * min(1.0, (step + 1) / warmup)
            * 0.5
            * (1 + math.cos(math.pi * min(step, total) / total))
        )

    step = start_epoch * steps_per_epoch
    model.train()
    n_plans = model.cfg.num_plans
    for epoch in range(start_epoch, cfg.epochs):
        # perturbations drawn afresh every epoch (seeded by the epoch, so a resume redraws
        # the same ones)
        samples = epoch_samples(scenes, cfg, np.random.default_rng([cfg.seed, epoch])) + dagger
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        perm = torch.randperm(len(samples), generator=gen).tolist()
        perm = perm[: len(perm) - len(perm) % world][
            rank::world
        ]  # equal shares: DDP steps in lockstep
        bar = tqdm(
            range(0, len(perm), cfg.batch_size),
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            disable=rank != 0,
        )
        run = 0.0
        wins = np.zeros(n_plans, np.int64)  # how often each expert was the WTA winner
        changed = 0  # ... where lambda (1 - p) changed the winner L_IL alone picks
        moved = 0  # ... where the winners' floor (`min_winner_share`) moved the winner
        probs_sum = np.zeros(n_plans)
        for k, i in enumerate(bar):
            chunk = [samples[j] for j in perm[i : i + cfg.batch_size]]
            batch = {
                key: v.to(device)
                for key, v in collate([f for f, _ in chunk], [t for _, t in chunk]).items()
            }
            res = safepathnet_loss(net(batch), batch, cfg.loss)
            opt.zero_grad(set_to_none=True)
            res["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            opt.step()
            step += 1
            w, wil = res["winner"].cpu().numpy(), res["winner_by_il"].cpu().numpy()
            wta = res["winner_wta"].cpu().numpy()
            wins += np.bincount(w[w >= 0], minlength=n_plans)
            changed += int((wta != wil).sum())
            moved += int((w != wta).sum())
            probs_sum += res["plan_probs"].cpu().numpy().sum(0)
            run = res["loss"].item() if k == 0 else 0.95 * run + 0.05 * res["loss"].item()
            bar.set_postfix(
                loss=f"{run:.2f}",
                sdv=f"{res['sdv'].item():.2f}",
                agent=f"{res['agent'].item():.3f}",
                pmax=f"{res['plan_probs'].max(-1).values.mean().item():.2f}",
            )
        seen = max(int(wins.sum()), 1)
        train_stats = {
            "winner_share": (wins / seen).round(4).tolist(),
            "mean_plan_prob": (probs_sum / max(len(perm), 1)).round(4).tolist(),
            "winner_changed_by_prob": round(changed / seen, 4),
            "winner_moved_by_floor": round(moved / seen, 4),
        }
        if rank == 0:
            due = (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs
            metrics = evaluate(model, val, loss_cfg=cfg.loss) if due else {}
            history.append(
                {
                    "epoch": epoch + 1,
                    "loss": run,
                    **metrics,
                    "train": train_stats,
                    "time_s": time.time() - t0,
                }
            )
            log(json.dumps(history[-1]))
            info = {
                "epoch": epoch + 1,
                "history": history,
                "train": _cfg_json(cfg),
                "world_size": world,
                "features": asdict(cfg.features),
                "trained_on": f"synth:{lo}..{hi}"
                + "".join(f" + synth:{a}..{b}?family={f}" for f, a, b in cfg.family_scenes)
                + "".join(f" + {u} x{cfg.real_repeat}" for u in cfg.real_scenes),
                "dagger_samples": len(dagger),
                "val_on": f"synth:{cfg.val_seeds[0]}..{cfg.val_seeds[1]}",
            }
            save_checkpoint(last, model.cpu(), info, optimizer=opt)
            model.to(device)
    if ddp:
        import torch.distributed as dist

        dist.destroy_process_group()
    return {"history": history}


def _cfg_json(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    return json.loads(json.dumps(d))
