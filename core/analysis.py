"""What an evaluation says beyond its rates, as pure functions of `core.results.Report`s:
the gate against a baseline, what changed scene by scene, failures grouped by where they
happened, and the selector's α sweeps."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.metrics import EVENT_METRICS
from core.results import (
    LOG,
    STATUSES,
    Diff,
    DiffRow,
    DiffSummary,
    Event,
    GateRow,
    Located,
    Report,
    SceneResult,
)

_RATIO = re.compile(r"[0-9]+(\.[0-9]*)?|\.[0-9]+")


def parse_gate(spec: str) -> list[tuple[str, float]]:
    """`estimated_contacts>1.1,passiveness>1.2` -> [(metric, the ratio to the baseline that
    fails)]; `SpnVizError` on an unknown metric or a ratio that is not a number > 0."""
    from core.errors import SpnVizError

    out = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        metric, sep, num = part.partition(">")
        metric = metric.strip()
        if not sep or metric not in EVENT_METRICS:
            raise SpnVizError(
                f"--fail-on {part!r}: want METRIC>RATIO with METRIC one of {', '.join(EVENT_METRICS)}"
            )
        num = num.strip()
        ratio = float(num) if _RATIO.fullmatch(num) else float("nan")
        if not (np.isfinite(ratio) and ratio > 0):
            raise SpnVizError(
                f"--fail-on {part!r}: RATIO must be a number > 0 in ASCII digits (e.g. 1.5)"
            )
        out.append((metric, ratio))
    if not out:
        raise SpnVizError(f"--fail-on {spec!r}: names no metric")
    return out


def compare(
    report: Report, baseline: Report, gate: Sequence[tuple[str, float]]
) -> tuple[tuple[GateRow, ...], list[str]]:
    """Each gated metric of each policy in both reports, and the one-line reasons of the
    failures. A baseline rate of 0 counts as one event over its miles (the least it could
    have measured), so a metric that was never seen fails only beyond that."""
    from core.errors import SpnVizError

    rows, fails, shared = [], [], []
    for name, e in report.policies.items():
        b = baseline.policies.get(name)
        if b is None:
            continue
        if not b.miles > 0:
            raise SpnVizError(f"the baseline's {name} drove no miles: nothing to compare with")
        shared.append(name)
        if not e.miles > 0:  # no rate to compare: a regression, never a silent pass
            fails.append(f"regression: {name} drove no miles in this evaluation (the baseline: "
                         f"{b.miles:.1f})")  # fmt: skip
            continue
        for metric, limit in gate:
            new, old = e.rate(metric).per_1k_miles, b.rate(metric).per_1k_miles
            floor = old if old > 0 else 1000.0 / max(b.miles, 1e-9)
            ratio = new / floor
            failed = not ratio <= limit  # a NaN never passes
            rows.append(GateRow(name, metric, new, old, ratio, limit, failed))
            if failed:
                fails.append(
                    f"regression: {name} {metric.replace('_', ' ')} {new:.0f} /1k mi vs "
                    f"{old:.0f} in the baseline ({ratio:.2f}x > {limit:g}x)"
                )
    if not shared:
        raise SpnVizError(
            "the baseline shares no policy with this evaluation (baseline: "
            f"{', '.join(baseline.policies) or 'none'}): the gate would pass on nothing"
        )
    return tuple(rows), fails


SPEED_BANDS = (5.0, 10.0, 15.0)
"""Edges (m/s) of the SDV speed bands failures are grouped by."""


def speed_band(v: float) -> str:
    lo = [b for b in SPEED_BANDS if b <= v]
    hi = [b for b in SPEED_BANDS if b > v]
    if not lo:
        return f"< {hi[0]:g} m/s"
    if not hi:
        return f">= {lo[-1]:g} m/s"
    return f"{lo[-1]:g}-{hi[0]:g} m/s"


def _first(sc: SceneResult, metric: str) -> Event | None:
    return next((e for e in sc.events if e.metric == metric), None)


def scene_diff(
    new: Report,
    old: Report,
    against: str,
    old_checkpoint: str | None,
    pairs: Sequence[tuple[str, str]] | None = None,
) -> Diff:
    """What changed scene by scene between two evaluations (or two checkpoints' policies of
    one): for each pair (policy in `new`, policy in `old`; default every planner policy in
    both) and each scene run in both, each metric is `newly failing` (an event now, none
    before), `fixed`, `still failing` or `unchanged` (no event in either). Rows: every
    scene-metric but the unchanged, most severe first within each status; the summary: per
    pair and metric the count of each status and the rates before and after."""
    if pairs is None:
        pairs = [(n, n) for n in new.policies if n != LOG and n in old.policies]
    rows, summary = [], []
    order = {s: i for i, s in enumerate(STATUSES)}
    for pn, po in pairs:
        a_sc = {(sc.uri, sc.mode): sc for sc in new.policies[pn].scenes}
        b_sc = {(sc.uri, sc.mode): sc for sc in old.policies[po].scenes}
        both = sorted(a_sc.keys() & b_sc.keys())
        for metric in EVENT_METRICS:
            counts = dict.fromkeys(STATUSES, 0)
            for key in both:
                ea, eb = _first(a_sc[key], metric), _first(b_sc[key], metric)
                status = STATUSES[0 if ea and not eb else 1 if eb and not ea else 2 if ea else 3]
                counts[status] += 1
                if status == "unchanged":
                    continue
                sc = a_sc[key]
                rows.append(DiffRow(pn, po, sc.uri, sc.scene, sc.family, sc.mode, metric,
                                    status, ea, eb))  # fmt: skip
            summary.append(DiffSummary(
                pn, po, metric, len(both), *counts.values(),
                rate=new.policies[pn].rate(metric).per_1k_miles,
                baseline_rate=old.policies[po].rate(metric).per_1k_miles,
            ))  # fmt: skip
    rows.sort(key=lambda r: (order[r.status], -r.worst().badness()))
    return Diff(against, old_checkpoint, tuple(rows), tuple(summary))


@dataclass(frozen=True)
class FailureGroup:
    """Events sharing a signature (family, metric, agent kind, where the agent was, SDV
    speed band): how many, and the worst."""

    family: str
    metric: str
    agent_kind: str
    where: str
    speed_band: str
    count: int
    worst: Located


def failure_groups(report: Report) -> list[FailureGroup]:
    """The planner policies' events grouped by signature, most frequent first."""
    groups: dict[tuple, list[Located]] = {}
    for loc in report.events():
        ev = loc.event
        sig = (loc.family, ev.metric, ev.agent_kind, ev.where, speed_band(ev.sdv_speed))
        groups.setdefault(sig, []).append(loc)
    out = [
        FailureGroup(*sig, len(evs), max(evs, key=lambda x: x.event.badness()))
        for sig, evs in groups.items()
    ]
    out.sort(key=lambda g: (-g.count, -g.worst.event.badness()))
    return out


SWEEP_PROGRESS = 0.9
"""The progress (a fraction of the log's) a sweep's best α must keep: the behaviour bar."""


@dataclass(frozen=True)
class Sweep:
    """MinCostCC of one checkpoint and one check (margin, obstacles) at 3 or more α:
    `policies[i]` is the report's policy at `alphas[i]` (ascending); `best` the one with the
    fewest estimated contacts per mile among those with progress >= SWEEP_PROGRESS (ties:
    the larger progress), or None."""

    check: str
    alphas: tuple[float, ...]
    policies: tuple[str, ...]
    best: str | None


def sweeps(report: Report) -> list[Sweep]:
    """The α sweeps in an evaluation."""
    from core.policy import MinCostCC, parse_policy

    groups: dict[tuple, list[tuple[float, str]]] = {}
    for name in report.policies:
        if name == LOG:
            continue
        label, _, pname = name.rpartition("/")  # a checkpoint's, in a comparison
        pol = parse_policy(pname)
        if isinstance(pol, MinCostCC):
            groups.setdefault((label, pol.margin, pol.obstacles), []).append((pol.alpha, name))
    out = []
    for (label, margin, obstacles), members in sorted(groups.items()):
        members = sorted(dict(sorted(members, reverse=True)).items())  # one policy per α
        if len(members) < 3:
            continue
        ok = []
        for _, n in members:
            p = report.policies[n]
            if (p.progress or 0.0) >= SWEEP_PROGRESS:
                ok.append((p.estimated_contacts.per_1k_miles, -(p.progress or 0.0), n))
        out.append(Sweep(
            f"{label + ': ' if label else ''}"
            f"{'agents and static obstacles' if obstacles else 'agents only'}, {margin:g} m margin",
            tuple(a for a, _ in members), tuple(n for _, n in members),
            min(ok)[2] if ok else None,
        ))  # fmt: skip
    return out
