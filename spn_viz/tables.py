"""An evaluation as the terminal's tables: Table 1, per family, the expert profile
(Fig. 3a), the open-loop section, what changed scene by scene, the gate."""

from __future__ import annotations

import math

from core.metrics import EVENT_METRICS
from core.results import Report, Totals

SHORT = {  # the key under the table names them in full
    "estimated_contacts": "contacts",
    "close_calls": "close call",
    "discomfort_brakes": "brakes",
    "passiveness": "passive",
    "aggressiveness": "aggressive",
    "red_light_violations": "red lights",
}
CELL = 11  # characters a metric's column takes
LABEL = 18  # characters of a row's name beside its figures (a longer one: a line above them)


def _k(x: float) -> str:
    """A bound of an interval, short: 70, 9,800 as 9.8k, 15,370 as 15k."""
    if x < 1000:
        return f"{x:.0f}"
    return f"{x / 1000:.1f}k" if x < 10_000 else f"{x / 1000:.0f}k"


def format_table(
    report: Report, rows: dict[str, Totals] | None = None, label: str = "policy", key: bool = True
) -> str:
    """Table 1 layout within 100 columns: a row per policy (or per entry of `rows`) with
    its name (over `LABEL` characters, on a line of its own above the row), the miles driven, each event metric per 1,000 miles and its raw count, and the mean
    progress against the log's; under each row the 95 % intervals; a key below."""
    cols = list(EVENT_METRICS)
    rows = report.policies if rows is None else rows
    width = max([10] + [min(len(k), LABEL) for k in rows])
    head = f"{label:<{width}} {'miles':>5} " + "".join(f"{SHORT[c]:>{CELL}}" for c in cols)
    head += f"{'progress':>9}"
    lines = [head, "-" * len(head)]
    for name, e in rows.items():
        cells, cis = [], []
        for c in cols:
            r = e.rate(c)
            rate = r.per_1k_miles
            shown_rate = f"{rate:.0f}" if rate < 10_000 else _k(rate)
            cells.append(f"{shown_rate} ({r.count})".rjust(CELL))
            cis.append(f"{_k(r.ci95[0])}–{_k(r.ci95[1])}".rjust(CELL))
        prog = "" if e.progress is None else f"{e.progress:.2f}"
        shown = name
        if len(name) > width:  # on a line of its own, the figures under it
            lines.append(name if len(name) <= 100 else name[:99] + "…")
            shown = ""
        lines.append(f"{shown:<{width}} {e.miles:5.1f} " + "".join(cells) + f"{prog:>9}")
        lines.append(" " * (width + 7) + "".join(cis))
    lines += (
        []
        if not key
        else [
            "estimated contacts, close calls, discomfort brakes, passiveness, aggressiveness, red",
            "lights run: events per 1,000 miles (the count in brackets), under each its",
            "95 % interval; progress: the distance driven as a share of the log's",
        ]
    )
    return "\n".join(lines)


def format_families(report: Report) -> str:
    """The rates per scene family, a table per policy."""
    out = []
    for name, e in report.policies.items():
        out.append(f"{name}:")
        out.append(format_table(report, e.families, label="family", key=False))
        out.append("")
    return "\n".join(out).rstrip()


def format_open_loop(report: Report) -> str:
    """The open-loop section per checkpoint: displacement errors, and the calibration of the
    plan and agent-mode probabilities ("" without one)."""
    if not report.open_loop:
        return ""

    def f(x, spec=".2f"):
        return "—" if x is None else format(x, spec)

    lines = [
        f"{'open loop':<14} {'states':>6} {'minADE 3s':>9} {'minFDE 4.5s':>11} {'top ADE 3s':>10} "
        f"{'plan ECE':>8} {'Brier':>6} {'NLL':>5} {'agent minADE':>12} {'agent ECE':>9}"
    ]
    for label, sec in report.open_loop.items():
        sd, ag = sec.sdv, sec.agents
        lines.append(
            f"{label:<14} {sec.states:>6} {f(sd.min_ade_3s):>9} {f(sd.min_fde_4_5s):>11} "
            f"{f(sd.top_ade_3s):>10} {f(sd.calibration.ece, '.3f'):>8} "
            f"{f(sd.calibration.brier):>6} {f(sd.calibration.nll):>5} "
            f"{f(ag.min_ade_3s):>12} {f(ag.calibration.ece, '.3f'):>9}"
        )
    return "\n".join(lines)


def format_expert_profile(report: Report) -> str:
    """Fig. 3a: aggressiveness and passiveness per fixed expert ("" without fixed experts)."""
    rows = [(k, v) for k, v in report.policies.items() if k.startswith("fixed:")]
    if not rows:
        return ""
    rows.sort(key=lambda kv: int(kv[0].split(":")[1]))
    lines = [
        f"{'expert':<10} {'aggressiveness /1k mi':>22} {'passiveness /1k mi':>20} {'progress':>9}"
    ]
    for k, v in rows:
        lines.append(
            f"{k:<10} {v.aggressiveness.per_1k_miles:22.0f} "
            f"{v.passiveness.per_1k_miles:20.0f} {v.progress or 0:9.2f}"
        )
    return "\n".join(lines)


def format_diff_summary(report: Report) -> str:
    """The metrics whose scenes changed, against the baseline or the first checkpoint ("" without a diff)."""
    if report.diff is None:
        return ""
    lines = [f"scene by scene, against {report.diff.against}:"]
    width = max((len(r.policy) for r in report.diff.summary), default=0)
    for r in report.diff.summary:
        if r.newly_failing or r.fixed:
            lines.append(
                f"  {r.policy:<{width}} {r.metric:<20} {r.newly_failing} newly failing, "
                f"{r.fixed} fixed, {r.still_failing} still failing of {r.scenes}"
            )
    return "\n".join(lines)


def format_gate(report: Report) -> str:
    """Each gated row against the baseline ("" without one)."""
    if report.baseline is None:
        return ""
    lines = [f"against {report.baseline.file}:"]
    width = max((len(r.policy) for r in report.baseline.rows), default=0)
    for r in report.baseline.rows:
        lines.append(
            f"  {r.policy:<{max(width, 14)}} {r.metric:<20} {r.rate:7.0f} vs {r.baseline:7.0f}  {r.ratio:5.2f}x "
            f"(limit {r.limit:g}x) {'FAIL' if r.failed else 'ok'}"
        )
    return "\n".join(lines)


def _text(v, limit: int = 200) -> str:
    """A value from a file as one printable line (control characters as `?`), cut at `limit`."""
    t = "".join(c if c.isprintable() else "?" for c in str(v))
    return t if len(t) <= limit else t[: limit - 1] + "…"


def _num(v, spec: str) -> str:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    return format(v, spec) if ok else _text(v, 40)


def model_lines(info: dict, meta: dict, version: str | None) -> list[tuple[str, str]]:
    """`spn-viz model info`'s summary, a (label, line) each: what checkpoint (the shipped
    one by its version name), the network, its input, what it was trained on and its last
    validation. Every value from the file is shown as text, whatever its type."""
    cfg = info.get("config") or {}
    get = lambda d, k: d.get(k) if isinstance(d, dict) else None  # noqa: E731
    ck = info.get("checkpoint")
    head = "none (an untrained network of the config)" if ck is None else _text(ck)
    if version:
        head = f"the shipped one, {version} ({head})"
    if info.get("sha256"):
        head += f", sha256 {_text(info['sha256'])[:12]}"
    out = [("checkpoint", head)]
    out.append(
        (
            "network",
            f"{_text(get(cfg, 'name'))}: {_num(info.get('parameters'), ',')} parameters; "
            f"{_num(get(cfg, 'num_plans'), 'd')} plans, {_num(get(cfg, 'num_modes'), 'd')} modes "
            f"an agent; width {_num(get(cfg, 'd_model'), 'd')}, {_num(get(cfg, 'heads'), 'd')} "
            f"heads, {_num(get(cfg, 'enc_layers'), 'd')} encoder and "
            f"{_num(get(cfg, 'dec_layers'), 'd')} decoder layers",
        )
    )
    f = meta.get("features") if isinstance(meta.get("features"), dict) else {}
    if f:
        out.append(
            (
                "input",
                f"{_num(f.get('max_agents'), 'd')} agents within {_num(f.get('agent_radius'), 'g')} m, "
                f"{_num(f.get('max_map'), 'd')} map pieces within {_num(f.get('map_radius'), 'g')} m; "
                f"history {_num(f.get('agent_history'), 'd')} steps an agent, "
                f"{_num(f.get('sdv_history'), 'd')} the SDV's",
            )
        )
    if meta.get("trained_on") is not None:
        line = f"{_text(meta.get('trained_on'))}, {_num(meta.get('epoch'), 'd')} epochs"
        if meta.get("val_on") is not None:
            line += f"; validated on {_text(meta.get('val_on'))}"
        if meta.get("recipe") is not None:
            line += f"; recipe {_text(meta.get('recipe'))}"
        out.append(("trained on", line))
    v = info.get("validation")
    if isinstance(v, dict) and v:
        out.append(
            (
                "validation",
                f"epoch {_num(v.get('epoch'), 'd')}: loss {_num(v.get('loss'), '.3f')}; SDV "
                f"minADE 3 s {_num(v.get('sdv_min_ade_3s'), '.3f')} m, most probable plan "
                f"{_num(v.get('sdv_top_ade_3s'), '.3f')} m (constant velocity "
                f"{_num(v.get('sdv_cv_ade_3s'), '.3f')} m); agents minADE "
                f"{_num(v.get('agent_min_ade_3s'), '.3f')} m; p_max "
                f"{_num(v.get('plan_p_max'), '.2f')}",
            )
        )
    return out
