"""The eval JSON's schema, checked at the edge: every field a reader uses, its type and its
range, before any work is done with the file. A file that breaks it is a `SpnVizError`
naming the file and the field (one line), so nothing downstream meets a missing key, a
string where a number goes, a NaN rate or markup where a name goes.

Names are held to their grammars (a policy is a policy a planner accepts, a metric one of
`EVENT_METRICS`, a scene id `limits.ID_PATTERN`, a family a lower-case word); free text
(URIs, file names, error lines) is bounded in length and escaped by every front end.
"""

from __future__ import annotations

import math
import re

from core import limits
from core.errors import SpnVizError
from core.metrics import EVENT_METRICS
from core.results import STATUSES

MAX_TEXT = 4_096
"""Characters of a free-text field (a URI, a file, an error line)."""
MAX_POLICIES = 1_000
MAX_FAMILIES = 1_000
MAX_EVENTS_PER_SCENE = 100_000
MAX_NUMBER = 1e15
"""|x| of any number in the file (miles, rates, frames: far above any real value)."""

_ID = re.compile(limits.ID_PATTERN)
_FAMILY = re.compile(r"[a-z0-9][a-z0-9_]{0,63}")
_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MODES = ("open_loop", "closed_loop", "closed_loop_reactive")
AGENT_KINDS = ("none", "unknown", "vehicle", "pedestrian", "cyclist", "static")
WHERE = ("none", "ahead", "side", "behind")


class Check:
    """Reads one file's JSON, naming the file and the field path in each refusal."""

    def __init__(self, name: str):
        self.name = name

    def fail(self, where: str, why: str):
        raise SpnVizError(f"{self.name}: {where}: {why}")

    def obj(self, x, where: str, max_len: int = 10**6) -> dict:
        if not isinstance(x, dict):
            self.fail(where, f"must be an object, not {_kind(x)}")
        if len(x) > max_len:
            self.fail(where, f"{len(x)} entries, more than {max_len}")
        return x

    def items(self, x, where: str, max_len: int) -> list:
        if not isinstance(x, list):
            self.fail(where, f"must be a list, not {_kind(x)}")
        if len(x) > max_len:
            self.fail(where, f"{len(x)} items, more than {max_len}")
        return x

    def key(self, d: dict, k: str, where: str):
        if k not in d:
            self.fail(f"{where}.{k}" if where else k, "missing")
        return d[k]

    def number(self, x, where: str, lo: float = -MAX_NUMBER, hi: float = MAX_NUMBER) -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            self.fail(where, f"must be a number, not {_kind(x)}")
        if isinstance(x, int) and not -MAX_NUMBER <= x <= MAX_NUMBER:
            self.fail(where, f"must be a number in [{lo:g}, {hi:g}]")
        if not (math.isfinite(x) and lo <= x <= hi):
            self.fail(where, f"must be a finite number in [{lo:g}, {hi:g}], got {x!r}")
        return float(x)

    def maybe_number(self, x, where: str, lo=-MAX_NUMBER, hi=MAX_NUMBER) -> float | None:
        return None if x is None else self.number(x, where, lo, hi)

    def integer(self, x, where: str, lo: int = -(10**15), hi: int = 10**15) -> int:
        if isinstance(x, bool) or not isinstance(x, int):
            self.fail(where, f"must be an integer, not {_kind(x)}")
        if not lo <= x <= hi:
            self.fail(where, f"must be an integer in [{lo}, {hi}]")
        return x

    def text(self, x, where: str, pattern: re.Pattern | None = None, what: str = "") -> str:
        if not isinstance(x, str):
            self.fail(where, f"must be a string, not {_kind(x)}")
        if len(x) > MAX_TEXT:
            self.fail(where, f"a string of {len(x)} characters, more than {MAX_TEXT}")
        if pattern is not None and not pattern.fullmatch(x):
            self.fail(where, f"{_short(x)} is not {what}")
        if pattern is None and any(ord(c) < 32 and c not in "\t" for c in x):
            self.fail(where, "holds control characters")
        return x

    def policy(self, x, where: str) -> str:
        """A policy name of an eval: `log`, a planner policy, or `LABEL/POLICY`."""
        from core.policy import PolicyError, parse_policy

        name = self.text(x, where)
        if name == "log":
            return name
        label, sep, pol = name.rpartition("/")
        if sep and not _LABEL.fullmatch(label):
            self.fail(where, f"{_short(name)}: {_short(label)} is not a checkpoint label")
        try:
            parse_policy(pol, limits.MAX_MODEL_OUTPUTS)
        except PolicyError as e:
            self.fail(where, str(e))
        return name


def _kind(x) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(x), "null" if x is None else type(x).__name__
    )


def _short(s: str, n: int = 60) -> str:
    return repr(s if len(s) <= n else s[:n] + "…")


def _rate(c: Check, r, where: str, no_miles: bool = False) -> None:
    """A rate: a count and its rate per 1,000 miles with the 95 % interval; over no miles
    (`no_miles`: a run that never moved) the rate and interval are NaN, as `rate` writes
    them, and nothing else."""
    c.obj(r, where)
    c.integer(c.key(r, "count", where), f"{where}.count", 0, 10**12)
    ci = c.items(c.key(r, "ci95", where), f"{where}.ci95", 2)
    if len(ci) != 2:
        c.fail(f"{where}.ci95", "must be two numbers")
    if no_miles:
        for k, v in (("per_1k_miles", r["per_1k_miles"] if "per_1k_miles" in r else None),
                     ("ci95[0]", ci[0]), ("ci95[1]", ci[1])):  # fmt: skip
            if not (isinstance(v, float) and math.isnan(v)) and not (
                isinstance(v, (int, float)) and not isinstance(v, bool) and v == 0
            ):
                c.fail(f"{where}.{k}", "over no miles, a rate is NaN (or 0)")
        return
    c.number(c.key(r, "per_1k_miles", where), f"{where}.per_1k_miles", 0)
    lo, hi = (c.number(v, f"{where}.ci95[{i}]", 0) for i, v in enumerate(ci))
    if lo > hi:
        c.fail(f"{where}.ci95", "its low end is above its high end")


def check_totals(c: Check, e, where: str) -> None:
    c.obj(e, where)
    miles = c.number(c.key(e, "miles", where), f"{where}.miles", 0)
    if "runs" in e:
        c.integer(e["runs"], f"{where}.runs", 0, limits.MAX_EVAL_SCENES)
    for m in EVENT_METRICS:
        _rate(c, c.key(e, m, where), f"{where}.{m}", no_miles=miles == 0)
    for k in ("sdv_min_ade_3s", "agent_min_ade_3s", "progress"):
        c.maybe_number(e.get(k), f"{where}.{k}")
    if "chosen" in e:
        _counts(c, e["chosen"], f"{where}.chosen")


def _counts(c: Check, x, where: str) -> list:
    """Frames per expert: a list of at most MAX_MODEL_OUTPUTS integer counts."""
    for i, v in enumerate(c.items(x, where, limits.MAX_MODEL_OUTPUTS)):
        c.integer(v, f"{where}[{i}]", 0, 10**12)
    return x


def _shares(c: Check, x, where: str) -> None:
    for i, v in enumerate(c.items(x, where, limits.MAX_MODEL_OUTPUTS)):
        c.number(v, f"{where}[{i}]", 0, 1 + 1e-9)


def _calibration(c: Check, x, where: str) -> None:
    c.obj(x, where)
    for i, b in enumerate(c.items(c.key(x, "bins", where), f"{where}.bins", 1_000)):
        w = f"{where}.bins[{i}]"
        c.obj(b, w)
        for k in ("low", "high", "p_mean", "hit_rate"):
            c.number(c.key(b, k, w), f"{w}.{k}", 0, 1 + 1e-9)
        c.integer(c.key(b, "count", w), f"{w}.count", 0, 10**12)
    for k in ("ece", "brier", "nll"):
        c.maybe_number(x.get(k), f"{where}.{k}", 0)
    c.integer(x.get("samples", 0), f"{where}.samples", 0, 10**12)


def _open_loop_section(c: Check, sec, where: str, families: bool = True) -> None:
    c.obj(sec, where)
    c.integer(c.key(sec, "scenes", where), f"{where}.scenes", 0, limits.MAX_EVAL_SCENES)
    c.integer(c.key(sec, "states", where), f"{where}.states", 0, 10**12)
    sd = c.obj(c.key(sec, "sdv", where), f"{where}.sdv")
    for k in ("min_ade_3s", "min_fde_3s", "min_ade_4_5s", "min_fde_4_5s", "top_ade_3s",
              "top_fde_3s", "top_ade_4_5s", "top_fde_4_5s"):  # fmt: skip
        c.maybe_number(sd.get(k), f"{where}.sdv.{k}", 0)
    _calibration(c, c.key(sd, "calibration", f"{where}.sdv"), f"{where}.sdv.calibration")
    for k in ("closest_share", "top_share", "mean_p"):
        _shares(c, c.key(sd, k, f"{where}.sdv"), f"{where}.sdv.{k}")
    sp = c.obj(c.key(sd, "spread_3s", f"{where}.sdv"), f"{where}.sdv.spread_3s")
    for k in ("pairwise_endpoint_m", "lateral_m", "speed_mps"):
        c.maybe_number(sp.get(k), f"{where}.sdv.spread_3s.{k}", 0)
    ag = c.obj(c.key(sec, "agents", where), f"{where}.agents")
    c.integer(ag.get("agent_states", 0), f"{where}.agents.agent_states", 0, 10**12)
    for k in ("min_ade_3s", "min_fde_3s", "top_ade_3s"):
        c.maybe_number(ag.get(k), f"{where}.agents.{k}", 0)
    _calibration(c, c.key(ag, "calibration", f"{where}.agents"), f"{where}.agents.calibration")
    if families:
        fams = c.obj(sec.get("families", {}), f"{where}.families", MAX_FAMILIES)
        for f, v in fams.items():
            c.text(f, f"{where}.families key", _FAMILY, "a scene family")
            _open_loop_section(c, v, f"{where}.families[{f!r}]", families=False)


def _event(c: Check, ev, where: str) -> None:
    c.obj(ev, where)
    metric = c.text(c.key(ev, "metric", where), f"{where}.metric")
    if metric not in EVENT_METRICS:
        c.fail(f"{where}.metric", f"{_short(metric)} is not one of {', '.join(EVENT_METRICS)}")
    start = c.integer(c.key(ev, "start", where), f"{where}.start", 0, limits.MAX_FRAMES)
    end = c.integer(c.key(ev, "end", where), f"{where}.end", 0, limits.MAX_FRAMES)
    if end < start:
        c.fail(f"{where}.end", f"{end} is before its start {start}")
    c.integer(c.key(ev, "agent", where), f"{where}.agent", -1, 2**63 - 1)
    c.number(c.key(ev, "value", where), f"{where}.value")
    if ev.get("severity", "warning") not in ("error", "warning", "info"):
        c.fail(f"{where}.severity", "must be one of error, warning, info")
    if "agent_kind" in ev and ev["agent_kind"] not in AGENT_KINDS:
        c.fail(f"{where}.agent_kind", f"must be one of {', '.join(AGENT_KINDS)}")
    if "where" in ev and ev["where"] not in WHERE:
        c.fail(f"{where}.where", f"must be one of {', '.join(WHERE)}")
    if "sdv_speed" in ev:
        c.number(ev["sdv_speed"], f"{where}.sdv_speed", 0, limits.MAX_SPEED_MS)
    pose = ev.get("sdv_pose")
    if pose is not None:
        c.items(pose, f"{where}.sdv_pose", 3)
        if len(pose) != 3:
            c.fail(f"{where}.sdv_pose", "must be [x, y, yaw]")
        for i, v in enumerate(pose):
            c.number(v, f"{where}.sdv_pose[{i}]", -limits.MAX_COORD_M, limits.MAX_COORD_M)


def _scene(c: Check, sc, where: str) -> None:
    c.obj(sc, where)
    c.text(c.key(sc, "uri", where), f"{where}.uri")
    c.text(c.key(sc, "scene", where), f"{where}.scene", _ID, "a scene id")
    c.text(c.key(sc, "family", where), f"{where}.family", _FAMILY, "a scene family")
    mode = c.text(c.key(sc, "mode", where), f"{where}.mode")
    if mode not in MODES:
        c.fail(f"{where}.mode", f"{_short(mode)} is not one of {', '.join(MODES)}")
    c.number(c.key(sc, "miles", where), f"{where}.miles", 0)
    c.maybe_number(sc.get("progress"), f"{where}.progress")
    if "chosen" in sc:
        _counts(c, sc["chosen"], f"{where}.chosen")
    evs = c.items(c.key(sc, "events", where), f"{where}.events", MAX_EVENTS_PER_SCENE)
    for i, ev in enumerate(evs):
        _event(c, ev, f"{where}.events[{i}]")


def _diff(c: Check, d, where: str = "diff") -> None:
    c.obj(d, where)
    c.text(c.key(d, "against", where), f"{where}.against")
    if d.get("old_checkpoint") is not None:
        c.text(d["old_checkpoint"], f"{where}.old_checkpoint")
    for i, r in enumerate(
        c.items(c.key(d, "rows", where), f"{where}.rows", limits.MAX_EVAL_SCENES * 8)
    ):
        w = f"{where}.rows[{i}]"
        c.obj(r, w)
        for k in ("policy", "baseline_policy"):
            c.policy(c.key(r, k, w), f"{w}.{k}")
        c.text(c.key(r, "uri", w), f"{w}.uri")
        c.text(c.key(r, "scene", w), f"{w}.scene", _ID, "a scene id")
        c.text(c.key(r, "family", w), f"{w}.family", _FAMILY, "a scene family")
        if c.key(r, "mode", w) not in MODES:
            c.fail(f"{w}.mode", f"must be one of {', '.join(MODES)}")
        if c.key(r, "metric", w) not in EVENT_METRICS:
            c.fail(f"{w}.metric", f"must be one of {', '.join(EVENT_METRICS)}")
        if c.key(r, "status", w) not in STATUSES:
            c.fail(f"{w}.status", f"must be one of {', '.join(STATUSES)}")
        for k in ("event", "baseline_event"):
            if c.key(r, k, w) is not None:
                _event(c, r[k], f"{w}.{k}")
        if r["event"] is None and r["baseline_event"] is None:
            c.fail(w, "a change without an event on either side")
    for i, r in enumerate(
        c.items(c.key(d, "summary", where), f"{where}.summary", MAX_POLICIES * 8)
    ):
        w = f"{where}.summary[{i}]"
        c.obj(r, w)
        for k in ("policy", "baseline_policy"):
            c.policy(c.key(r, k, w), f"{w}.{k}")
        if c.key(r, "metric", w) not in EVENT_METRICS:
            c.fail(f"{w}.metric", f"must be one of {', '.join(EVENT_METRICS)}")
        for k in ("scenes", "newly_failing", "fixed", "still_failing", "unchanged"):
            c.integer(c.key(r, k, w), f"{w}.{k}", 0, limits.MAX_EVAL_SCENES)
        for k in ("rate", "baseline_rate"):
            c.number(c.key(r, k, w), f"{w}.{k}", 0)


def check_eval(report, name: str) -> dict:
    """`report` (an eval JSON's content) if it keeps the schema `core.results.Report`
    writes; else `SpnVizError` naming `name` and the field."""
    c = Check(name)
    c.obj(report, "the file")
    c.number(report.get("miles", 0.0), "miles", 0)
    pols = c.obj(c.key(report, "policies", ""), "policies", MAX_POLICIES)
    for pname, e in pols.items():
        where = f"policies[{_short(pname)}]"
        c.policy(pname, f"policies key {_short(pname)}")
        check_totals(c, e, where)
        fams = c.obj(e.get("families", {}), f"{where}.families", MAX_FAMILIES)
        for f, t in fams.items():
            c.text(f, f"{where}.families key", _FAMILY, "a scene family")
            check_totals(c, t, f"{where}.families[{f!r}]")
        scenes = c.items(e.get("scenes", []), f"{where}.scenes", limits.MAX_EVAL_SCENES)
        for i, sc in enumerate(scenes):
            _scene(c, sc, f"{where}.scenes[{i}]")
    for i, f in enumerate(c.items(report.get("failed", []), "failed", limits.MAX_EVAL_SCENES)):
        c.obj(f, f"failed[{i}]")
        for k in ("uri", "policy", "mode", "error"):
            c.text(c.key(f, k, f"failed[{i}]"), f"failed[{i}].{k}")
    for k in ("scenes", "mode"):
        if report.get(k) is not None:
            c.text(report[k], k)
    if report.get("checkpoint") is not None:
        c.text(report["checkpoint"], "checkpoint")
    cks = c.obj(report.get("checkpoints") or {}, "checkpoints", MAX_POLICIES)
    for label, path in cks.items():
        c.text(label, "checkpoints key", _LABEL, "a checkpoint label")
        c.text(path, f"checkpoints[{label!r}]")
    ol = c.obj(report.get("open_loop") or {}, "open_loop", MAX_POLICIES)
    for label, sec in ol.items():
        c.text(label, "open_loop key", _LABEL, "a checkpoint label")
        _open_loop_section(c, sec, f"open_loop[{label!r}]")
    d = report.get("diff")
    if d is not None:
        _diff(c, d)
    b = report.get("baseline")
    if b is not None:
        c.obj(b, "baseline")
        c.text(c.key(b, "file", "baseline"), "baseline.file")
        c.text(c.key(b, "fail_on", "baseline"), "baseline.fail_on")
        rows = c.items(c.key(b, "rows", "baseline"), "baseline.rows", MAX_POLICIES * 8)
        for i, r in enumerate(rows):
            w = f"baseline.rows[{i}]"
            c.obj(r, w)
            c.policy(c.key(r, "policy", w), f"{w}.policy")
            metric = c.text(c.key(r, "metric", w), f"{w}.metric")
            if metric not in EVENT_METRICS:
                c.fail(f"{w}.metric", f"{_short(metric)} is not one of {', '.join(EVENT_METRICS)}")
            for k in ("rate", "baseline", "ratio", "limit"):
                c.number(c.key(r, k, w), f"{w}.{k}", 0)
            if not isinstance(c.key(r, "failed", w), bool):
                c.fail(f"{w}.failed", "must be true or false")
    return report
