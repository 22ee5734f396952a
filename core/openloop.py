"""Open-loop evaluation: how good the predictions and their probabilities are at the log's
own states (every 0.5 s of a scene where 4.5 s of log follow), and how the experts are used.

The selector trusts the plan probabilities, so they are measured as a forecaster's would be:
for each state, the plan closest to the log (least average displacement over 4.5 s) is the
outcome and each plan's probability a forecast of it. A reliability diagram bins the
forecasts by p and sets each bin's mean p beside how often its plans were the closest; the
expected calibration error (ECE) is the count-weighted mean gap between the two, the Brier
score the mean over states of sum_k (p_k - [k closest])^2, the negative log-likelihood the
mean of -ln p of the closest plan. The same for the agents' modes (closest over 3 s) among
agents observed over the whole 3 s.

Pure functions over arrays: `scene_samples` gathers one scene's (one planner call per scene,
batched), `summarize` turns samples into the typed section (`OpenLoopSection`), `calibration` is the measure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

EVERY = 5
"""Frames between evaluated states (0.5 s at 10 Hz)."""
STEPS_3S, STEPS_4_5S = 30, 45
BINS = 10
"""Bins of the reliability diagram, equal widths of p in [0, 1]."""
EPS = 1e-12


@dataclass(frozen=True)
class SceneSamples:
    """One scene's open-loop samples.

    plan_ade: (S, N, 2) m, each plan's average displacement to the log over 3 s and 4.5 s.
    plan_fde: (S, N, 2) m, the same at 3 s and 4.5 s.
    plan_probs: (S, N) the plan probabilities.
    spread: (S, 3) at 3 s: mean pairwise endpoint distance (m), lateral spread of the
        endpoints in the SDV's frame (std, m), speed spread (std, m/s).
    agent_ade, agent_fde: (K, M) m over 3 s (at 3 s) for each agent observed over the
        whole 3 s, K agent-states in all; agent_probs: (K, M).
    """

    scene: str
    family: str
    plan_ade: np.ndarray
    plan_fde: np.ndarray
    plan_probs: np.ndarray
    spread: np.ndarray
    agent_ade: np.ndarray
    agent_fde: np.ndarray
    agent_probs: np.ndarray


def eval_frames(num_frames: int, history: int = 10, every: int = EVERY) -> list[int]:
    """The log's states evaluated: every `every` frames with a second of history and 4.5 s
    of log after."""
    return list(range(history, num_frames - STEPS_4_5S, every))


def scene_samples(scene, planner, family: str = "") -> SceneSamples:
    """The planner's raw predictions (no decision) at the log's states of `scene`, measured
    against the log."""
    frames = eval_frames(scene.num_frames)
    preds = planner.predict(scene, frames) if frames else []
    ade, fde, probs, spread = [], [], [], []
    a_ade, a_fde, a_probs = [], [], []
    sdv = scene.sdv
    ag = scene.agents
    order = np.argsort(ag.ids)
    for f, p in zip(frames, preds, strict=True):
        gt = sdv.xy[0, f + 1 : f + 1 + STEPS_4_5S]  # (45, 2)
        d = np.linalg.norm(p.plans_xy[:, :STEPS_4_5S] - gt, axis=-1)  # (N, 45)
        ade.append(np.stack([d[:, :STEPS_3S].mean(1), d.mean(1)], -1))
        fde.append(np.stack([d[:, STEPS_3S - 1], d[:, -1]], -1))
        probs.append(p.plan_probs)
        spread.append(plan_spread(p.plans_xy[:, STEPS_3S - 1], p.plans_speed[:, STEPS_3S - 1],
                                  sdv.yaw[0, f]))  # fmt: skip
        if len(p.agent_ids):
            idx = order[np.searchsorted(ag.ids, p.agent_ids, sorter=order)]
            h = min(STEPS_3S, p.agent_xy.shape[2])
            ok = ag.valid[idx, f + 1 : f + 1 + h].all(1) & (f + h < scene.num_frames)
            if ok.any():
                g = ag.xy[idx[ok], f + 1 : f + 1 + h]  # (K, h, 2)
                dd = np.linalg.norm(p.agent_xy[ok][:, :, :h] - g[:, None], axis=-1)  # (K, M, h)
                a_ade.append(dd.mean(-1))
                a_fde.append(dd[..., -1])
                a_probs.append(p.agent_probs[ok])
    n = preds[0].num_plans if preds else planner.num_plans
    m = max((p.agent_probs.shape[1] for p in preds if p.agent_probs.ndim == 2), default=1)

    def cat(xs, shape):
        return np.concatenate(xs) if xs else np.zeros((0, *shape))

    return SceneSamples(
        scene.id, family,
        np.array(ade).reshape(-1, n, 2), np.array(fde).reshape(-1, n, 2),
        np.array(probs).reshape(-1, n), np.array(spread).reshape(-1, 3),
        cat(a_ade, (m,)), cat(a_fde, (m,)), cat(a_probs, (m,)),
    )  # fmt: skip


def plan_spread(ends: np.ndarray, speeds: np.ndarray, yaw: float) -> np.ndarray:
    """(3,) how different the plans are at one step: mean pairwise distance of their ends
    (N, 2) m, the std of the ends' lateral offsets in the SDV's frame (heading `yaw`), the
    std of their speeds (N,) m/s."""
    n = len(ends)
    d = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
    pair = d[np.triu_indices(n, 1)].mean() if n > 1 else 0.0
    lateral = -ends[:, 0] * np.sin(yaw) + ends[:, 1] * np.cos(yaw)
    return np.array([pair, lateral.std(), speeds.std()])


@dataclass(frozen=True)
class CalibrationBin:
    """One bin of a reliability diagram: p in [low, high), its forecasts' mean p, how often
    they were the outcome, how many forecasts."""

    low: float
    high: float
    p_mean: float
    hit_rate: float
    count: int


@dataclass(frozen=True)
class Calibration:
    """How well probabilities forecast an outcome: the reliability diagram (only non-empty
    bins), the expected calibration error, the Brier score and the negative log-likelihood
    of the outcome (None without samples), over `samples` forecasts of N options each."""

    bins: tuple[CalibrationBin, ...] = ()
    ece: float | None = None
    brier: float | None = None
    nll: float | None = None
    samples: int = 0


@dataclass(frozen=True)
class Spread:
    """How different the plans are at 3 s, means over states: pairwise endpoint distance
    (m), lateral spread of the endpoints in the SDV's frame (std, m), speed spread (std,
    m/s); None without states."""

    pairwise_endpoint_m: float | None = None
    lateral_m: float | None = None
    speed_mps: float | None = None


@dataclass(frozen=True)
class SdvOpenLoop:
    """The SDV's plans at the log's states: displacement errors (m) of the closest plan
    (min) and the most probable one (top) at 3 s and 4.5 s, the calibration of the plan
    probabilities, and per expert (N,): the share of states it was the closest plan, the
    most probable one, and its mean probability."""

    min_ade_3s: float | None
    min_fde_3s: float | None
    min_ade_4_5s: float | None
    min_fde_4_5s: float | None
    top_ade_3s: float | None
    top_fde_3s: float | None
    top_ade_4_5s: float | None
    top_fde_4_5s: float | None
    calibration: Calibration
    closest_share: tuple[float, ...]
    top_share: tuple[float, ...]
    mean_p: tuple[float, ...]
    spread_3s: Spread


@dataclass(frozen=True)
class AgentsOpenLoop:
    """The agents' predicted modes at the log's states, over `agent_states` agents observed
    for the whole 3 s: displacement errors (m) at 3 s and the modes' calibration."""

    agent_states: int
    min_ade_3s: float | None
    min_fde_3s: float | None
    top_ade_3s: float | None
    calibration: Calibration


@dataclass(frozen=True)
class OpenLoopSection:
    """One checkpoint's open-loop evaluation over `scenes` scenes and `states` log states:
    the SDV's plans, the agents' modes, and the same per scene family."""

    scenes: int
    states: int
    sdv: SdvOpenLoop
    agents: AgentsOpenLoop
    families: dict[str, OpenLoopSection] = field(default_factory=dict)


def calibration(probs: np.ndarray, outcome: np.ndarray, bins: int = BINS) -> Calibration:
    """How well `probs` (S, N) forecast which of N options is the outcome (S,) int: the
    reliability diagram (per bin of p: its forecasts' mean p, how often they were the
    outcome, how many), the expected calibration error, the Brier score and the negative
    log-likelihood of the outcome."""
    s, n = probs.shape
    if s == 0:
        return Calibration()
    hit = np.zeros((s, n))
    hit[np.arange(s), outcome] = 1.0
    p, h = probs.ravel(), hit.ravel()
    b = np.minimum((p * bins).astype(int), bins - 1)
    rows, ece = [], 0.0
    for k in range(bins):
        sel = b == k
        c = int(sel.sum())
        if c:
            conf, acc = float(p[sel].mean()), float(h[sel].mean())
            ece += c / len(p) * abs(acc - conf)
            rows.append(CalibrationBin(k / bins, (k + 1) / bins, conf, acc, c))
    brier = float(((probs - hit) ** 2).sum(1).mean())
    nll = float(-np.log(np.maximum(probs[np.arange(s), outcome], EPS)).mean())
    return Calibration(tuple(rows), float(ece), brier, nll, int(s))


def _mean(x) -> float | None:
    x = np.asarray(x, np.float64)
    return float(x.mean()) if x.size else None


def summarize(samples: Sequence[SceneSamples]) -> OpenLoopSection:
    """The open-loop section of an evaluation for `samples`: the displacement errors, the
    calibration of the plan and agent-mode probabilities, how often each expert is the
    closest plan and the most probable one, and how different the plans are; overall and
    per family."""
    fams: dict[str, list[SceneSamples]] = {}
    for s in samples:
        fams.setdefault(s.family, []).append(s)
    return replace(_section(samples), families={f: _section(v) for f, v in sorted(fams.items())})


def _section(samples: Sequence[SceneSamples]) -> OpenLoopSection:
    n = samples[0].plan_probs.shape[1] if samples else 0
    ade = np.concatenate([s.plan_ade for s in samples]) if samples else np.zeros((0, n, 2))
    fde = np.concatenate([s.plan_fde for s in samples]) if samples else np.zeros((0, n, 2))
    probs = np.concatenate([s.plan_probs for s in samples]) if samples else np.zeros((0, n))
    spread = np.concatenate([s.spread for s in samples]) if samples else np.zeros((0, 3))
    a_ade = np.concatenate([s.agent_ade for s in samples]) if samples else np.zeros((0, 1))
    a_fde = np.concatenate([s.agent_fde for s in samples]) if samples else np.zeros((0, 1))
    a_probs = np.concatenate([s.agent_probs for s in samples]) if samples else np.zeros((0, 1))
    st = np.arange(len(probs))
    top = probs.argmax(1) if len(probs) else np.zeros(0, int)
    closest = ade[:, :, 1].argmin(1) if len(ade) else np.zeros(0, int)
    a_st = np.arange(len(a_probs))
    a_closest = a_ade.argmin(1) if len(a_ade) else np.zeros(0, int)
    return OpenLoopSection(
        scenes=len(samples),
        states=int(len(probs)),
        sdv=SdvOpenLoop(
            min_ade_3s=_mean(ade[:, :, 0].min(1)) if len(ade) else None,
            min_fde_3s=_mean(fde[:, :, 0].min(1)) if len(fde) else None,
            min_ade_4_5s=_mean(ade[:, :, 1].min(1)) if len(ade) else None,
            min_fde_4_5s=_mean(fde[:, :, 1].min(1)) if len(fde) else None,
            top_ade_3s=_mean(ade[st, top, 0]),
            top_fde_3s=_mean(fde[st, top, 0]),
            top_ade_4_5s=_mean(ade[st, top, 1]),
            top_fde_4_5s=_mean(fde[st, top, 1]),
            calibration=calibration(probs, closest),
            closest_share=tuple((np.bincount(closest, minlength=n) / max(len(st), 1)).tolist()),
            top_share=tuple((np.bincount(top, minlength=n) / max(len(st), 1)).tolist()),
            mean_p=tuple(probs.mean(0).tolist() if len(probs) else [0.0] * n),
            spread_3s=Spread(_mean(spread[:, 0]), _mean(spread[:, 1]), _mean(spread[:, 2])),
        ),
        agents=AgentsOpenLoop(
            agent_states=int(len(a_probs)),
            min_ade_3s=_mean(a_ade.min(1)) if len(a_ade) else None,
            min_fde_3s=_mean(a_fde.min(1)) if len(a_fde) else None,
            top_ade_3s=_mean(a_ade[a_st, a_probs.argmax(1)]) if len(a_ade) else None,
            calibration=calibration(a_probs, a_closest),
        ),
    )
