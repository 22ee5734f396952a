"""An evaluation as the terminal's tables: Table 1, per family, the expert profile
(Fig. 3a), the open-loop section, what changed scene by scene, the gate."""

from __future__ import annotations

from core.metrics import EVENT_METRICS
from core.results import Report, Totals


def format_table(
    report: Report, rows: dict[str, Totals] | None = None, label: str = "policy"
) -> str:
    """Table 1 layout: a row per policy (or per entry of `rows`), events per 1k miles with
    the 95 % CI and the raw count."""
    cols = list(EVENT_METRICS)
    rows = report.policies if rows is None else rows
    width = max([12] + [len(k) for k in rows])
    head = f"{label:<{width}} {'miles':>7}  " + "  ".join(
        f"{c.replace('_', ' '):>30}" for c in cols
    )
    lines = [head, "-" * len(head)]
    for name, e in rows.items():
        cells = []
        for c in cols:
            r = e.rate(c)
            cell = f"{r.per_1k_miles:7.0f} ({r.ci95[0]:5.0f}, {r.ci95[1]:5.0f}) n={r.count:<3d}"
            cells.append(cell.rjust(30))
        lines.append(f"{name:<{width}} {e.miles:7.1f}  " + "  ".join(cells))
    return "\n".join(lines)


def format_families(report: Report) -> str:
    """The rates per scene family, a table per policy."""
    out = []
    for name, e in report.policies.items():
        out.append(f"{name}:")
        out.append(format_table(report, e.families, label="family"))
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
