"""An evaluation's results, one contract for every reader: a frozen, versioned `Report`
with `to_json` / `from_json`, built by `core.evaluation` and read by the CLI, the HTML
report, the recordings' index, the studies and the debugger's Triage tab.

The JSON keeps the layout of version 2 (a rate is {"count", "per_1k_miles", "ci95"}, a
policy's totals sit beside its "families" and "scenes"); version 3 writes every field of
every type (an event's context, a total's runs and chosen counts), so a reader never meets
a missing key; version 4 adds the red lights run (`red_light_violations`). A file is checked field by field at the edge (`core.schema.check_eval`)
before any type is built from it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields

import dacite
import numpy as np

from core import metrics
from core.metrics import EVENT_METRICS
from core.openloop import OpenLoopSection

FORMAT = "spn-viz-eval"
VERSION = 4
"""1: totals only; 2: every scene's result and events; 3: typed, every field written;
4: red-light violations."""
LOG = "log"
"""The log-replay policy's name."""
STATUSES = ("newly failing", "fixed", "still failing", "unchanged")
"""A scene's status for one metric against a baseline (`Diff`)."""


@dataclass(frozen=True)
class Rate:
    """`count` events over some miles: per 1,000 miles with the exact 95 % Poisson interval
    (`metrics.poisson_ci`); NaN over no miles."""

    count: int
    per_1k_miles: float
    ci95: tuple[float, float]

    @classmethod
    def of(cls, count: int, miles: float) -> Rate:
        lo, hi = metrics.poisson_ci(count)
        scale = 1000.0 / miles if miles > 0 else float("nan")
        return cls(int(count), count * scale, (lo * scale, hi * scale))


@dataclass(frozen=True)
class Event:
    """One metric event of a run, in scene frames [start, end] (the debugger's numbering):
    the agent involved (-1: none), the metric's value (a time to collision in s, a
    deceleration in m/s^2, a speed gap in m/s; a contact's overlap), the SDV's simulated
    (x, y, yaw) at `start` (m, rad, world frame), and where it happened: the agent's kind,
    where it was relative to the SDV (`ahead`, `side`, `behind`; `none`), the SDV's speed
    (m/s)."""

    metric: str
    start: int
    end: int
    agent: int
    value: float
    severity: str = "warning"  # "error", "warning", "info"
    sdv_pose: tuple[float, float, float] | None = None
    agent_kind: str = "none"
    where: str = "none"
    sdv_speed: float = 0.0

    @classmethod
    def of(cls, e: metrics.Event, pose: Sequence[float] | None = None, context=None) -> Event:
        """A run's `metrics.Event` with its pose and `metrics.event_context`."""
        ctx = context or {}
        return cls(
            e.kind, int(e.start), int(e.end), int(e.agent), float(e.value), e.severity,
            tuple(float(v) for v in pose) if pose else None,
            ctx.get("agent_kind", "none"), ctx.get("where", "none"),
            float(ctx.get("sdv_speed", 0.0)),
        )  # fmt: skip

    def badness(self) -> float:
        """How bad the event is, larger worse, comparable within a metric: contacts by how
        many frames they last, close calls by the smallest time to collision or headway,
        brakes by the deceleration, passiveness / aggressiveness by the speed gap, a red
        light run by the SDV's speed across the line."""
        if self.metric == "estimated_contacts":
            return float(self.end - self.start + 1)
        if self.metric in ("aggressiveness", "red_light_violations"):
            return self.value
        return -self.value  # close calls (s), brakes (m/s^2, < 0), passiveness (m/s, < 0)


@dataclass(frozen=True)
class SceneResult:
    """One run: the scene (`uri` opens it, `scene` is its id), how far the SDV drove
    (miles) and got (`progress`, a fraction of the log's), the frames each expert was
    chosen (empty for log replay), and its events."""

    uri: str
    scene: str
    family: str
    mode: str
    miles: float
    progress: float | None = None
    chosen: tuple[int, ...] = ()
    events: tuple[Event, ...] = ()


@dataclass(frozen=True)
class Totals:
    """A set of runs' totals: miles, runs, each event metric's rate, the mean progress and
    minADE at 3 s (m; None where no run had one), and the frames each expert was chosen
    (summed; empty when the runs' planners differ in plans or for log replay)."""

    miles: float
    runs: int
    estimated_contacts: Rate
    close_calls: Rate
    discomfort_brakes: Rate
    passiveness: Rate
    aggressiveness: Rate
    red_light_violations: Rate
    sdv_min_ade_3s: float | None = None
    agent_min_ade_3s: float | None = None
    progress: float | None = None
    chosen: tuple[int, ...] = ()

    def rate(self, metric: str) -> Rate:
        if metric not in EVENT_METRICS:
            raise KeyError(metric)
        return getattr(self, metric)

    @classmethod
    def of(cls, runs: Sequence[metrics.RunMetrics]) -> Totals:
        return Totals(**_totals(runs))

    @classmethod
    def from_json(cls, data: dict, name: str) -> Totals:
        """Totals as `asdict` wrote them, checked at the edge (`core.schema.check_totals`)."""
        from core.schema import Check, check_totals

        check_totals(Check(name), data, "totals")
        return _build(cls, data, name)


def _totals(runs: Sequence[metrics.RunMetrics]) -> dict:
    mi = sum(m.miles for m in runs)
    out = {"miles": mi, "runs": len(runs)}
    for kind in EVENT_METRICS:
        out[kind] = Rate.of(sum(1 for m in runs for e in m.events if e.kind == kind), mi)
    for key in ("sdv_min_ade_3s", "agent_min_ade_3s", "progress"):
        vals = [m.values[key] for m in runs if m.values.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    chosen = [m.chosen for m in runs if m.chosen]
    if chosen and len({len(c) for c in chosen}) == 1:
        out["chosen"] = tuple(np.sum(chosen, 0).astype(int).tolist())
    return out


assert tuple(EVENT_METRICS) == tuple(f.name for f in fields(Totals)[2:8]), "a rate per metric"


@dataclass(frozen=True)
class PolicyResult(Totals):
    """One policy's totals over every run, the same per scene family, and every run."""

    families: dict[str, Totals] = field(default_factory=dict)
    scenes: tuple[SceneResult, ...] = ()

    @classmethod
    def of_runs(cls, runs: Sequence[tuple[SceneResult, metrics.RunMetrics]]) -> PolicyResult:
        ms = [m for _, m in runs]
        fams: dict[str, list[metrics.RunMetrics]] = {}
        for m in ms:
            fams.setdefault(m.family, []).append(m)
        return cls(
            **_totals(ms),
            families={f: Totals.of(v) for f, v in sorted(fams.items())},
            scenes=tuple(s for s, _ in runs),
        )

    def totals(self) -> Totals:
        """The totals alone (no families, no scenes)."""
        return Totals(**{f.name: getattr(self, f.name) for f in fields(Totals)})


@dataclass(frozen=True)
class Failure:
    """A run that could not be done, and why (one line)."""

    uri: str
    policy: str
    mode: str
    error: str


@dataclass(frozen=True)
class GateRow:
    """One gated metric of one policy against a baseline: the rates (/1k mi), their ratio
    (the baseline's 0 counted as one event over its miles), the ratio that fails."""

    policy: str
    metric: str
    rate: float
    baseline: float
    ratio: float
    limit: float
    failed: bool


@dataclass(frozen=True)
class Gate:
    """`--baseline FILE --fail-on SPEC`: the baseline and each gated row."""

    file: str
    fail_on: str
    rows: tuple[GateRow, ...] = ()


@dataclass(frozen=True)
class DiffRow:
    """A scene whose status for a metric changed or stayed failing (`STATUSES`), under
    `policy` here and `baseline_policy` in the baseline, with each side's first event."""

    policy: str
    baseline_policy: str
    uri: str
    scene: str
    family: str
    mode: str
    metric: str
    status: str
    event: Event | None
    baseline_event: Event | None

    def worst(self) -> Event:
        return self.event or self.baseline_event  # one is set (checked at the edge)


@dataclass(frozen=True)
class DiffSummary:
    """Per policy pair and metric: how many of the scenes run in both fall in each status,
    and the two rates (/1k mi)."""

    policy: str
    baseline_policy: str
    metric: str
    scenes: int
    newly_failing: int
    fixed: int
    still_failing: int
    unchanged: int
    rate: float
    baseline_rate: float


@dataclass(frozen=True)
class Diff:
    """What changed scene by scene against `against` (a baseline file or the first
    checkpoint's label), whose checkpoint was `old_checkpoint`; rows most severe first
    within each status."""

    against: str
    old_checkpoint: str | None
    rows: tuple[DiffRow, ...] = ()
    summary: tuple[DiffSummary, ...] = ()


@dataclass(frozen=True)
class Located:
    """An event where it happened: the policy, the run's scene, and against a baseline its
    status (`newly failing`, `still failing`)."""

    event: Event
    policy: str
    uri: str
    scene: str
    family: str
    mode: str
    status: str | None = None


@dataclass(frozen=True)
class Report:
    """An evaluation: per policy (`log`, a planner policy, or `LABEL/POLICY` when several
    checkpoints ran) its `PolicyResult`; the most miles any policy drove; the runs that
    failed; what was run (scene spec, mode, checkpoint or checkpoints by label); and where
    asked, the open-loop section per checkpoint label, the scene-by-scene diff and the
    gate against a baseline."""

    policies: dict[str, PolicyResult]
    miles: float = 0.0
    failed: tuple[Failure, ...] = ()
    mode: str | None = None
    scenes: str | None = None
    checkpoint: str | None = None
    checkpoints: dict[str, str] = field(default_factory=dict)
    open_loop: dict[str, OpenLoopSection] = field(default_factory=dict)
    diff: Diff | None = None
    baseline: Gate | None = None

    def to_json(self) -> dict:
        """The eval JSON's content (`json.dumps` it; rates over no miles are NaN)."""
        return {"format": FORMAT, "version": VERSION, **asdict(self)}

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2) + "\n"

    @classmethod
    def from_json(cls, data, name: str = "the eval JSON") -> Report:
        """A report from an eval JSON's content, checked at the edge: a foreign, older or
        broken one is a `SpnVizError` naming `name` and the field (one line)."""
        from core.errors import SpnVizError
        from core.schema import check_eval

        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise SpnVizError(f"{name}: not an spn-viz eval JSON (no format {FORMAT!r})")
        v = data.get("version")
        if v != VERSION:
            older = isinstance(v, int) and not isinstance(v, bool) and v < VERSION
            raise SpnVizError(
                f"{name}: eval JSON version {str(v)[:20]}"
                + (" (an older spn-viz's)" if older else "")
                + f"; this spn-viz reads version {VERSION}: rerun spn-viz eval to renew it"
            )
        check_eval(data, name)
        body = {k: v for k, v in data.items() if k not in ("format", "version")}
        return _build(cls, body, name)

    @classmethod
    def read(cls, path) -> Report:
        """An eval JSON written by `spn-viz eval --json`, read by the one way to open a
        user's file (`core.fileio`) and checked at the edge."""
        from core import limits
        from core.fileio import read_input_json

        return cls.from_json(
            read_input_json(path, limits.MAX_JSON_BYTES, "an eval JSON"), str(path)
        )

    def write(self, path) -> None:
        """Written to a temporary name and renamed."""
        from core.fileio import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_text(self.dumps())

    def events(self, planners_only: bool = True) -> Iterator[Located]:
        """Every event of every run, with where it happened and (against a baseline) its
        status; `planners_only`: not log replay's."""
        status = {
            (r.policy, r.uri, r.metric): r.status
            for r in (self.diff.rows if self.diff else ())
            if r.event is not None
        }
        for name, p in self.policies.items():
            if planners_only and name == LOG:
                continue
            for sc in p.scenes:
                for ev in sc.events:
                    st = status.get((name, sc.uri, ev.metric))
                    yield Located(ev, name, sc.uri, sc.scene, sc.family, sc.mode, st)


def _build(cls, data: dict, name: str):
    """`cls` from checked JSON content; a field no type has is one line naming `name`."""
    from core.errors import SpnVizError

    try:
        return dacite.from_dict(cls, data, _DACITE)
    except dacite.DaciteError as e:
        raise SpnVizError(f"{name}: {' '.join(str(e).split())[:300]}") from None


_DACITE = dacite.Config(cast=[tuple], type_hooks={float: float}, strict=True)
"""Lists to tuples, integers to floats where a float goes, no field unknown."""
