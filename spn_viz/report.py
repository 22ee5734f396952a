"""An evaluation as one self-contained HTML report (plotly, its JavaScript inlined: it opens
offline): Table 1 with the 95 % intervals, the fixed experts' Fig. 3a, the rates per family,
the comparison with a baseline, and the worst scenes per metric, each with a small top-down
picture at its event frame and the command that opens it there in the debugger.

It reads a `core.results.Report` and the scenes it names; nothing else.
"""

from __future__ import annotations

import html
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from core.metrics import EVENT_METRICS
from core.results import LOG, DiffRow, Located, Report
from spn_viz import look

if TYPE_CHECKING:
    from core.analysis import Sweep

WORST_PER_METRIC = 5
PICTURE_RADIUS_M = 35.0
_DARK = "plotly_dark"


def _label(metric: str) -> str:
    return _e(metric.replace("_", " "))


def _e(x) -> str:
    """Text from the eval JSON (a file people pass around) made inert in HTML and in
    plotly's labels: every string interpolated into the report goes through here."""
    return html.escape(str(x), quote=True)


def table1_figure(report: Report):
    """Table 1 as bars per metric, a bar per policy with its 95 % interval."""
    from plotly.subplots import make_subplots

    metrics = list(EVENT_METRICS)
    names = [n for n in report.policies if not n.startswith("fixed:")]
    fig = make_subplots(1, len(metrics), subplot_titles=[_label(m) for m in metrics])
    palette = [look.hex_rgb(c) for c in look.expert_rgb(max(len(names), 1))]
    for j, name in enumerate(names):
        e = report.policies[name]
        for i, m in enumerate(metrics):
            r = e.rate(m)
            fig.add_bar(
                x=[_e(name)], y=[r.per_1k_miles], name=_e(name), legendgroup=_e(name),
                showlegend=i == 0, marker_color=palette[j],
                error_y={"type": "data", "symmetric": False,
                         "array": [r.ci95[1] - r.per_1k_miles],
                         "arrayminus": [r.per_1k_miles - r.ci95[0]]},
                hovertemplate=f"{_e(name)}<br>{_label(m)}: %{{y:.0f}} /1k mi (n={r.count})"
                f"<br>95 %: {r.ci95[0]:.0f}–{r.ci95[1]:.0f}<extra></extra>",
                row=1, col=i + 1,
            )  # fmt: skip
    fig.update_yaxes(title_text="events per 1,000 miles", row=1, col=1)
    fig.update_layout(template=_DARK, height=380, margin={"t": 50, "b": 30}, barmode="group")
    return fig


def experts_figure(report: Report):
    """Fig. 3a: the fixed experts' aggressiveness against passiveness (None without them)."""
    import plotly.graph_objects as go

    rows = sorted(
        ((int(k.split(":")[1]), v) for k, v in report.policies.items() if k.startswith("fixed:"))
    )
    if not rows:
        return None
    rgb = look.expert_rgb(max(k for k, _ in rows) + 1)
    fig = go.Figure()
    for k, v in rows:
        fig.add_scatter(
            x=[v.aggressiveness.per_1k_miles], y=[v.passiveness.per_1k_miles],
            mode="markers+text", text=[f"expert {k}"], textposition="top center",
            marker={"size": 14, "color": look.hex_rgb(rgb[k])}, name=f"expert {k}",
            hovertemplate=f"expert {k}: progress {v.progress or 0:.2f}<extra></extra>",
        )  # fmt: skip
    fig.update_layout(
        template=_DARK, height=420, showlegend=False,
        xaxis_title="aggressiveness per 1,000 miles", yaxis_title="passiveness per 1,000 miles",
        margin={"t": 30},
    )  # fmt: skip
    return fig


def families_figure(report: Report):
    """Rates per scene family: a heatmap per policy (families x metrics)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    names = [n for n in report.policies if not n.startswith("fixed:")]
    metrics = list(EVENT_METRICS)
    fig = make_subplots(1, len(names), subplot_titles=[_e(n) for n in names], shared_yaxes=True)
    for i, name in enumerate(names):
        fams = report.policies[name].families
        fl = list(fams)
        z = [[fams[f].rate(m).per_1k_miles for m in metrics] for f in fl]
        text = [
            [f"{fams[f].rate(m).per_1k_miles:.0f} (n={fams[f].rate(m).count})" for m in metrics]
            for f in fl
        ]
        fig.add_trace(
            go.Heatmap(
                z=z, x=[_label(m) for m in metrics], y=[_e(f) for f in fl], text=text, texttemplate="%{text}",
                colorscale=[[0.0, "#1d2029"], [1.0, "#ff3b3b"]], showscale=i == 0,
                hoverinfo="text",
            ),
            row=1, col=i + 1,
        )  # fmt: skip
    fig.update_layout(template=_DARK, height=80 + 38 * max(1, len(fl)), margin={"t": 40})
    return fig


def calibration_figure(report: Report):
    """Reliability diagrams (open loop): each bin's mean predicted probability against how
    often its plans (agent modes) were the closest to the log, per checkpoint; the diagonal
    is perfect calibration. None without an open-loop section."""
    from plotly.subplots import make_subplots

    ol = report.open_loop
    if not ol:
        return None
    fig = make_subplots(
        1, 2, subplot_titles=["plans (closest over 4.5 s)", "agent modes (closest over 3 s)"]
    )
    palette = [look.hex_rgb(c) for c in look.expert_rgb(max(len(ol), 1))]
    for j, (label, sec) in enumerate(ol.items()):
        for i, cal in enumerate((sec.sdv.calibration, sec.agents.calibration)):
            bins = cal.bins
            fig.add_scatter(
                x=[b.p_mean for b in bins], y=[b.hit_rate for b in bins],
                mode="lines+markers", name=_e(label), legendgroup=_e(label), showlegend=i == 0,
                marker={"size": [6 + 10 * min(1.0, b.count / max(cal.samples, 1)) for b in bins],
                        "color": palette[j]},
                hovertext=[f"p {b.low:.1f}–{b.high:.1f}: {b.count} forecasts" for b in bins],
                row=1, col=i + 1,
            )  # fmt: skip
    for i in (1, 2):
        fig.add_scatter(x=[0, 1], y=[0, 1], mode="lines", line={"color": "#666", "dash": "dot"},
                        showlegend=False, hoverinfo="skip", row=1, col=i)  # fmt: skip
        fig.update_xaxes(title_text="predicted probability", range=[0, 1], row=1, col=i)
        fig.update_yaxes(title_text="how often the closest", range=[0, 1], row=1, col=i)
    fig.update_layout(template=_DARK, height=380, margin={"t": 50})
    return fig


def sweep_figure(report: Report, sweep: Sweep):
    """One α sweep: each rate against α with its 95 % interval, progress against α, and
    contacts against progress (a trade-off curve, α beside each point); the shipped default
    marked."""
    from plotly.subplots import make_subplots

    from core.policy import DEFAULT_ALPHA

    metrics = list(EVENT_METRICS)
    titles = [_label(m) for m in metrics] + ["progress", "contacts against progress"]
    fig = make_subplots(1, len(titles), subplot_titles=titles, horizontal_spacing=0.04)
    es = [report.policies[n] for n in sweep.policies]
    alphas = list(sweep.alphas)
    color = look.hex_rgb(look.ROLE_RGB["sdv"])
    for i, m in enumerate(metrics):
        y = [e.rate(m).per_1k_miles for e in es]
        fig.add_scatter(
            x=alphas, y=y, mode="lines+markers", line={"color": "#8ab4ff"}, showlegend=False,
            error_y={"type": "data", "symmetric": False,
                     "array": [e.rate(m).ci95[1] - e.rate(m).per_1k_miles for e in es],
                     "arrayminus": [e.rate(m).per_1k_miles - e.rate(m).ci95[0] for e in es]},
            hovertemplate="α %{x}: %{y:.0f} /1k mi<extra></extra>", row=1, col=i + 1,
        )  # fmt: skip
        fig.update_xaxes(title_text="α", row=1, col=i + 1)
    prog = [e.progress or 0.0 for e in es]
    fig.add_scatter(x=alphas, y=prog, mode="lines+markers", line={"color": "#8ab4ff"},
                    showlegend=False, row=1, col=len(metrics) + 1)  # fmt: skip
    fig.update_xaxes(title_text="α", row=1, col=len(metrics) + 1)
    contacts = [e.estimated_contacts.per_1k_miles for e in es]
    fig.add_scatter(x=prog, y=contacts, mode="lines+markers+text", text=[f"{a:g}" for a in alphas],
                    textposition="top center", line={"color": "#8ab4ff"}, showlegend=False,
                    row=1, col=len(metrics) + 2)  # fmt: skip
    fig.update_xaxes(title_text="progress", row=1, col=len(metrics) + 2)
    for i in range(len(titles)):  # the shipped default
        if i < len(metrics) + 1 and DEFAULT_ALPHA in alphas:
            fig.add_vline(x=DEFAULT_ALPHA, line={"color": color, "dash": "dot", "width": 1},
                          row=1, col=i + 1)  # fmt: skip
    fig.update_yaxes(title_text="events per 1,000 miles", row=1, col=1)
    fig.update_layout(template=_DARK, height=340, margin={"t": 50, "b": 40})
    return fig


def _sweep_html(report: Report, sweep: Sweep) -> str:
    from core.analysis import SWEEP_PROGRESS
    from core.policy import DEFAULT_ALPHA

    best = sweep.best
    e = report.policies[best] if best else None
    said = (
        f"at progress ≥ {SWEEP_PROGRESS:g}, the fewest estimated contacts are with "
        f"<code>{_e(best)}</code>: {e.estimated_contacts.per_1k_miles:.0f} /1k mi "
        f"({e.estimated_contacts.ci95[0]:.0f}–{e.estimated_contacts.ci95[1]:.0f}), "
        f"progress {e.progress:.2f}"
        if best
        else f"no α keeps progress ≥ {SWEEP_PROGRESS:g}"
    )
    return (
        f"<p>MinCostCC, {_e(sweep.check)}, α = {', '.join(f'{a:g}' for a in sweep.alphas)} "
        f"(dotted: the shipped α = {DEFAULT_ALPHA:g}): {said}. Intervals are 95 % (Garwood); "
        "neighbouring α whose intervals overlap are not told apart by these scenes.</p>"
    )


DIFF_ROWS = 60
GROUPS = 15


def diff_command(row: DiffRow, report: Report) -> str:
    """The command that opens a changed scene in the debugger at its event, under the new
    checkpoint with the old one as the Compare ghost (the same checkpoint: no ghost)."""
    policy = row.policy
    new_ck = report.checkpoint or "pretrained"
    if "/" in policy:
        label, policy = policy.split("/", 1)
        new_ck = report.checkpoints.get(label, new_ck)
    old_ck = (report.diff.old_checkpoint if report.diff else None) or "pretrained"
    cmd = ["spn-viz", "serve", "--scene", row.uri, "--frame", str(row.worst().start),
           "--policy", policy]  # fmt: skip
    if new_ck != "pretrained":
        cmd += ["--checkpoint", new_ck]
    if old_ck != new_ck:
        cmd += ["--ghost-checkpoint", old_ck]
    return shlex.join(cmd)


def _diff_html(report: Report) -> str:
    d = report.diff
    if d is None:
        return ""
    summ = "".join(
        f"<tr><td>{_e(r.policy)}</td><td>{_label(r.metric)}</td><td>{r.scenes}</td>"
        f"<td class='bad'>{r.newly_failing}</td><td class='good'>{r.fixed}</td>"
        f"<td>{r.still_failing}</td><td>{r.baseline_rate:.0f} → {r.rate:.0f} "
        f"({r.rate - r.baseline_rate:+.0f})</td></tr>"
        for r in d.summary
    )
    rows = []
    for r in d.rows[:DIFF_ROWS]:
        val = lambda e: "—" if e is None else f"{e.value:.2f} @ {e.start}"  # noqa: E731
        rows.append(
            f"<tr class='{'fail' if r.status == 'newly failing' else ''}'><td>{_e(r.status)}</td>"
            f"<td>{_e(r.policy)}</td><td>{_label(r.metric)}</td><td>{_e(r.scene)}</td>"
            f"<td>{val(r.baseline_event)}</td><td>{val(r.event)}</td><td><code>{_e(diff_command(r, report))}</code></td></tr>"
        )  # fmt: skip
    more = len(d.rows) - DIFF_ROWS
    return (
        f"<h2>What changed, scene by scene</h2><p class='muted'>Against {_e(d.against)}: each "
        "scene and metric newly failing (an event now, none before), fixed, still failing or "
        "unchanged; the commands open the scene at its event under the new checkpoint with the "
        "old one as the Compare ghost.</p><table><tr><th>policy</th><th>metric</th><th>scenes"
        "</th><th>newly failing</th><th>fixed</th><th>still failing</th><th>rate /1k mi, before "
        f"→ after</th></tr>{summ}</table><table><tr><th>status</th><th>policy</th><th>metric</th>"
        "<th>scene</th><th>before (value @ frame)</th><th>after</th><th>open both</th></tr>"
        + "".join(rows) + "</table>"
        + (f"<p class='muted'>and {more} more in the JSON's diff.rows</p>" if more > 0 else "")
    )  # fmt: skip


def _groups_html(report: Report) -> str:
    from core.analysis import failure_groups

    gs = failure_groups(report)[:GROUPS]
    if not gs:
        return ""
    rows = "".join(
        f"<tr><td>{g.count}</td><td>{_e(g.family)}</td><td>{_label(g.metric)}</td>"
        f"<td>{_e(g.agent_kind)}</td><td>{_e(g.where)}</td><td>{_e(g.speed_band)}</td>"
        f"<td>{_e(g.worst.scene)} @ {g.worst.event.start}<br><code>"
        f"{_e(debugger_command(g.worst, report))}</code></td></tr>"
        for g in gs
    )  # fmt: skip
    return (
        "<h2>Failures grouped</h2><p class='muted'>The planner policies' events by signature: "
        "family, metric, the agent's kind, where it was (its centre ahead of the SDV's front, "
        "behind its rear, else at its side) and the SDV's speed; largest groups first, each with "
        "its worst event.</p><table><tr><th>events</th><th>family</th><th>metric</th><th>agent"
        "</th><th>where</th><th>SDV speed</th><th>worst</th></tr>" + rows + "</table>"
    )


def _open_loop_html(report: Report) -> str:
    ol = report.open_loop
    if not ol:
        return ""

    def f(x, spec=".2f"):
        return "—" if x is None else format(x, spec)

    head = ("<tr><th>checkpoint</th><th>family</th><th>states</th><th>minADE 3 s</th>"
            "<th>minFDE 3 s</th><th>minADE 4.5 s</th><th>minFDE 4.5 s</th><th>top ADE 3 s</th>"
            "<th>top FDE 4.5 s</th><th>plan ECE</th><th>Brier</th><th>NLL</th>"
            "<th>agent minADE 3 s</th><th>agent ECE</th><th>agent NLL</th></tr>")  # fmt: skip
    rows = []
    for label, sec in ol.items():
        for fam, x in [("all", sec), *sec.families.items()]:
            sd, ag = x.sdv, x.agents
            rows.append(
                f"<tr><td>{_e(label)}</td><td>{_e(fam)}</td><td>{x.states}</td>"
                + "".join(f"<td>{f(v)}</td>" for v in (sd.min_ade_3s, sd.min_fde_3s, sd.min_ade_4_5s,
                                                       sd.min_fde_4_5s, sd.top_ade_3s, sd.top_fde_4_5s))
                + f"<td>{f(sd.calibration.ece, '.3f')}</td><td>{f(sd.calibration.brier)}</td>"
                f"<td>{f(sd.calibration.nll)}</td><td>{f(ag.min_ade_3s)}</td>"
                f"<td>{f(ag.calibration.ece, '.3f')}</td><td>{f(ag.calibration.nll)}</td></tr>"
            )  # fmt: skip
    return f"<table>{head}{''.join(rows)}</table>"


USAGE_POLICIES = ("mincost", "mincostcc:0.05:0.1", "mincostcc:0.05:0")
"""The policies whose expert use is drawn (a sweep's other α would crowd the bars)."""


def usage_figure(report: Report):
    """How the experts are used, a row per checkpoint: the share of frames each is chosen
    under MinCost and MinCostCC (closed loop) and, open loop, the share of states it is the
    closest plan to the log and the most probable one."""
    from plotly.subplots import make_subplots

    from core.policy import parse_policy

    rows: dict[str, list] = {}
    for name, e in report.policies.items():
        if name == LOG or sum(e.chosen) == 0:
            continue
        label, _, pname = name.rpartition("/")
        if str(parse_policy(pname)) not in USAGE_POLICIES:
            continue
        c = np.asarray(e.chosen, float)
        rows.setdefault(label, []).append((f"chosen: {pname}", c / c.sum(), None))
    for label, sec in report.open_loop.items():
        key = label if label in rows or len(report.open_loop) > 1 else next(iter(rows), "")
        rows.setdefault(key, [])
        rows[key].append(("closest to the log", np.asarray(sec.sdv.closest_share), "/"))
        rows[key].append(("most probable", np.asarray(sec.sdv.top_share), "."))
    rows = {k: v for k, v in rows.items() if v}
    if not rows:
        return None
    fig = make_subplots(len(rows), 1, subplot_titles=[_e(k) or "" for k in rows],
                        shared_xaxes=True, vertical_spacing=0.12)  # fmt: skip
    names = sorted({n for v in rows.values() for n, _, _ in v})
    palette = dict(zip(names, (look.hex_rgb(c) for c in look.expert_rgb(len(names))), strict=True))
    n = 0
    for i, series in enumerate(rows.values()):
        for name, v, pattern in series:
            n = max(n, len(v))
            fig.add_bar(x=[str(k) for k in range(len(v))], y=v, name=_e(name), legendgroup=_e(name),
                        showlegend=i == 0 or name not in {s for s, _, _ in list(rows.values())[0]},
                        marker={"color": palette[name], **({"pattern": {"shape": pattern}} if pattern else {})},
                        row=i + 1, col=1)  # fmt: skip
        fig.update_yaxes(title_text="share", row=i + 1, col=1)
    fig.update_xaxes(title_text="expert", row=len(rows), col=1)
    fig.update_layout(template=_DARK, height=120 + 260 * len(rows), barmode="group",
                      margin={"t": 40})  # fmt: skip
    return fig


def _usage_html(report: Report) -> str:
    """Experts never used (chosen under no policy, never the closest plan), and how
    different the plans are at 3 s, overall and per family."""
    chosen = [np.asarray(e.chosen) for e in report.policies.values() if e.chosen]
    ol = report.open_loop
    closest = [np.asarray(sec.sdv.closest_share) for sec in ol.values()]
    parts = []
    if chosen:
        n = max(len(c) for c in chosen)
        used = np.zeros(n)
        for c in chosen:
            used[: len(c)] += c
        for c in closest:
            used[: len(c)] += c
        never = [k for k in range(n) if used[k] == 0]
        rare = [
            k
            for k in range(n)
            if 0 < used[k] and chosen and sum(c[k] for c in chosen if k < len(c)) == 0
        ]
        parts.append(
            f"<p><b>Never used</b> (chosen under no policy and never the closest plan): "
            f"{', '.join(f'expert {k}' for k in never) or 'none'}"
            + (f"; <b>never chosen</b> though sometimes the closest: {', '.join(map(str, rare))}" if rare else "")
            + "</p>"
        )  # fmt: skip
    if ol:
        rows = []
        for label, sec in ol.items():
            for fam, x in [("all", sec), *sec.families.items()]:
                sp = x.sdv.spread_3s
                cell = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
                rows.append(f"<tr><td>{_e(label)}</td><td>{_e(fam)}</td><td>{cell(sp.pairwise_endpoint_m)}</td>"
                            f"<td>{cell(sp.lateral_m)}</td><td>{cell(sp.speed_mps)}</td></tr>")  # fmt: skip
        parts.append(
            "<p class='muted'>How different the plans are at 3 s (open loop): the mean distance "
            "between two plans' ends, the spread of the ends across the lane (std) and of the "
            "speeds (std).</p><table><tr><th>checkpoint</th><th>family</th><th>pairwise end "
            "distance (m)</th><th>lateral spread (m)</th><th>speed spread (m/s)</th></tr>"
            + "".join(rows) + "</table>"
        )  # fmt: skip
    return "".join(parts)


def worst_events(report: Report, per_metric: int = WORST_PER_METRIC) -> list[Located]:
    """The worst events per metric over the planner policies (log replay left out), most
    severe first."""
    out = []
    for metric in EVENT_METRICS:
        evs = [e for e in report.events() if e.event.metric == metric]
        evs.sort(key=lambda e: e.event.badness(), reverse=True)
        out += evs[:per_metric]
    return out


def debugger_command(loc: Located, report: Report) -> str:
    """The command that opens an event in the debugger at its first frame, under the
    report's checkpoint (a policy named `label/policy`: the checkpoint of that label)."""
    policy, checkpoint = loc.policy, report.checkpoint
    if "/" in policy:
        label, policy = policy.split("/", 1)
        checkpoint = report.checkpoints.get(label, checkpoint)
    cmd = ["spn-viz", "serve", "--scene", loc.uri, "--frame", str(loc.event.start)]
    cmd += ["--policy", policy]
    if checkpoint and checkpoint != "pretrained":
        cmd += ["--checkpoint", checkpoint]
    return shlex.join(cmd)


def event_picture(loc: Located):
    """A small top-down picture of the event's scene at its first frame, the SDV heading up
    as in the debugger: the map, the agents as logged, the SDV where the run had it, the
    agent involved highlighted."""
    import plotly.graph_objects as go

    from core.sources import load_scene

    ev = loc.event
    scene = load_scene(loc.uri)
    f = int(np.clip(ev.start, 0, scene.num_frames - 1))
    pose = ev.sdv_pose or (*scene.sdv.xy[0, f], scene.sdv.yaw[0, f])
    cx, cy, yaw = pose
    c0, s0 = np.cos(yaw), np.sin(yaw)

    def up(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (..., 2) -> the picture's axes: the SDV at the centre, heading up."""
        d = np.asarray(xy, np.float64) - [cx, cy]
        fwd, left = d[..., 0] * c0 + d[..., 1] * s0, -d[..., 0] * s0 + d[..., 1] * c0
        return -left, fwd

    fig = go.Figure()
    lines, _ = look.map_polylines(scene)
    xs, ys = [], []
    for ln in lines:
        near = np.hypot(ln[:, 0] - cx, ln[:, 1] - cy) < 2 * PICTURE_RADIUS_M
        if near.any():
            u, v = up(ln)
            xs += [*u, None]
            ys += [*v, None]
    fig.add_scatter(
        x=xs, y=ys, mode="lines", line={"color": "#5a5a64", "width": 1}, hoverinfo="skip"
    )
    ag = scene.agents
    ok = np.flatnonzero(ag.valid[:, f])
    for i in ok:
        box = np.array([*ag.xy[i, f], ag.yaw[i, f], *ag.size[i]])
        if np.hypot(box[0] - cx, box[1] - cy) > 1.5 * PICTURE_RADIUS_M:
            continue
        hit = int(ag.ids[i]) == ev.agent
        rgb = look.ROLE_RGB["selected_agent"] if hit else look.KIND_RGB[int(ag.kind[i])]
        u, v = up(look.box_corners(box))
        fig.add_scatter(
            x=[*u, u[0]], y=[*v, v[0]], mode="lines", fill="toself",
            line={"color": look.hex_rgb(rgb), "width": 2 if hit else 1},
            hovertext=f"agent {int(ag.ids[i])}", hoverinfo="text",
        )  # fmt: skip
    u, v = up(look.box_corners(np.array([*pose, *scene.sdv.size[0]])))
    fig.add_scatter(
        x=[*u, u[0]], y=[*v, v[0]], mode="lines", fill="toself",
        line={"color": look.hex_rgb(look.ROLE_RGB["sdv"]), "width": 2}, hovertext="SDV",
        hoverinfo="text",
    )  # fmt: skip
    r = PICTURE_RADIUS_M
    fig.update_layout(
        template=_DARK, width=260, height=260, showlegend=False,
        margin={"l": 4, "r": 4, "t": 4, "b": 4},
        xaxis={"range": [-r, r], "visible": False},
        yaxis={"range": [-0.6 * r, 1.4 * r], "visible": False, "scaleanchor": "x"},
    )  # fmt: skip
    return fig


def _table1_html(report: Report) -> str:
    metrics = list(EVENT_METRICS)
    head = "".join(f"<th>{_label(m)}</th>" for m in metrics)
    rows = []
    for name, e in report.policies.items():
        cells = "".join(
            f"<td>{e.rate(m).per_1k_miles:.0f} <small>({e.rate(m).ci95[0]:.0f}–"
            f"{e.rate(m).ci95[1]:.0f}) n={e.rate(m).count}</small></td>"
            for m in metrics
        )
        prog = e.progress
        rows.append(
            f"<tr><td>{_e(name)}</td><td>{e.miles:.1f}</td>"
            f"<td>{'' if prog is None else f'{prog:.2f}'}</td>{cells}</tr>"
        )
    return (
        f"<table><tr><th>policy</th><th>miles</th><th>progress</th>{head}</tr>"
        + "".join(rows)
        + "</table>"
    )


def _baseline_html(report: Report) -> str:
    b = report.baseline
    if b is None:
        return ""
    rows = "".join(
        f"<tr class='{'fail' if r.failed else ''}'><td>{_e(r.policy)}</td>"
        f"<td>{_label(r.metric)}</td><td>{r.rate:.0f}</td><td>{r.baseline:.0f}</td>"
        f"<td>{r.ratio:.2f}×</td><td>{r.limit:g}×</td><td>{'FAIL' if r.failed else 'ok'}</td></tr>"
        for r in b.rows
    )
    return (
        f"<h2>Against the baseline</h2><p>{_e(b.file)}, gate "
        f"<code>{_e(b.fail_on)}</code></p><table><tr><th>policy</th><th>metric</th>"
        f"<th>rate /1k mi</th><th>baseline</th><th>ratio</th><th>limit</th><th></th></tr>{rows}</table>"
    )


CSS = """
body { background: #111318; color: #e6e6e6; font: 14px/1.45 system-ui, sans-serif; margin: 24px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 28px; }
table { border-collapse: collapse; margin: 8px 0; }
td, th { border-bottom: 1px solid #2c2f38; padding: 4px 10px; text-align: left; vertical-align: top; }
th { color: #9aa0aa; font-weight: 600; } small { color: #9aa0aa; }
code { background: #1d2029; padding: 1px 4px; border-radius: 3px; font-size: 12px; }
tr.fail td { color: #ff6b6b; } .muted { color: #9aa0aa; }
td.bad { color: #ff6b6b; } td.good { color: #6bdc8b; }
.cards { display: flex; flex-wrap: wrap; gap: 14px; }
.card { width: 268px; background: #181b22; border: 1px solid #2c2f38; border-radius: 6px;
        padding: 6px; font-size: 12.5px; } .card code { word-break: break-all; }
"""


def render(report: Report, title: str = "spn-viz evaluation") -> str:
    """The report as one HTML document (plotly's JavaScript inlined once)."""
    parts: list[str] = []
    first = [True]

    def fig_html(fig) -> str:
        s = fig.to_html(full_html=False, include_plotlyjs=first[0], config={"displaylogo": False})
        first[0] = False
        return s

    cks = report.checkpoints or {"": report.checkpoint or "pretrained"}
    parts.append(
        f"<h1>{_e(title)}</h1><p class='muted'>scenes <code>"
        f"{_e(report.scenes or '')}</code>, mode {_e(report.mode or '')}, "
        f"{_e(checkpoints_text(cks))}, up to {report.miles:.1f} miles a "
        "policy; events per 1,000 miles with exact (Garwood) 95 % intervals and raw counts; one event "
        "per metric per scene at most.</p>"
    )
    parts.append("<h2>Table 1</h2>" + _table1_html(report) + fig_html(table1_figure(report)))
    ex = experts_figure(report)
    if ex is not None:
        parts.append("<h2>Fixed experts (Fig. 3a)</h2>" + fig_html(ex))
    parts.append("<h2>Rates per family</h2>" + fig_html(families_figure(report)))
    cal = calibration_figure(report)
    if cal is not None:
        parts.append(
            "<h2>How good the probabilities are (open loop)</h2><p class='muted'>At the log's "
            "own states every 0.5 s: each plan's probability as a forecast that it is the plan "
            "closest to the log over 4.5 s (the agents' modes: over 3 s). ECE: the mean gap "
            "between a bin's predicted probability and how often it came true, weighted by its "
            "forecasts; Brier: the mean over states of Σ (p − outcome)²; NLL: the mean −ln p of "
            "the closest.</p>" + _open_loop_html(report) + fig_html(cal)
        )
    from core.analysis import sweeps

    for sw in sweeps(report):
        parts.append("<h2>Trade-offs of the selector: an α sweep</h2>" + _sweep_html(report, sw)
                     + fig_html(sweep_figure(report, sw)))  # fmt: skip
    use = usage_figure(report)
    if use is not None:
        parts.append("<h2>How the experts are used</h2>" + _usage_html(report) + fig_html(use))
    parts.append(_baseline_html(report))
    parts.append(_diff_html(report))
    parts.append(_groups_html(report))
    worst = worst_events(report)
    parts.append(
        "<h2>Worst scenes per metric</h2><p class='muted'>Most severe first (contacts: longest; "
        "close calls: smallest time to collision or headway; brakes: hardest; passive / "
        "aggressive: largest speed gap to the log; red lights: fastest across the line). Run the command to open the debugger there; "
        "the picture shows the SDV where the run had it (white) and the agent involved "
        "(yellow).</p>"
    )
    cards = []
    from core.errors import SpnVizError

    for loc in worst:
        try:
            picture = fig_html(event_picture(loc))
        except SpnVizError as e:  # the scene is not on this machine (a colleague's eval)
            picture = f"<p class='muted'>no picture: {_e(' '.join(str(e).split())[:300])}</p>"
        ev = loc.event
        agent = "" if ev.agent < 0 else str(ev.agent)
        cards.append(
            f"<div class='card'>{picture}<b>{_label(ev.metric)}</b> · "
            f"{_e(loc.policy)}<br>{_e(loc.scene)}<br>"
            f"frames {ev.start}–{ev.end}{', agent ' + agent if agent else ''}, value "
            f"{ev.value:.2f}<br><code>{_e(debugger_command(loc, report))}"
            "</code></div>"
        )
    parts.append(
        "<div class='cards'>" + "".join(cards) + "</div>" if cards else "<p>No events.</p>"
    )
    body = "\n".join(parts)
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{_e(title)}</title>"
        f"<style>{CSS}</style></head><body>{body}</body></html>\n"
    )


def write_report(report: Report, out: str | Path, title: str = "spn-viz evaluation") -> Path:
    """Render and write atomically; returns the path."""
    from core.fileio import atomic_path

    text = render(report, title)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(out)


def checkpoints_text(cks: dict[str, str]) -> str:
    """The checkpoints a report ran, e.g. `checkpoint: the shipped one (v4)` or
    `checkpoints: new: runs/x.safetensors, old: the shipped one (v4)` (a label that only
    repeats its checkpoint is left out)."""
    from core.checkpoint import PRETRAINED_VERSION
    from core.plugins import is_checkpoint, planner_label

    def name(path: str) -> str:
        if path == "pretrained":
            return f"the shipped one ({PRETRAINED_VERSION})"
        return path if is_checkpoint(path) else f"planner {path}"

    parts = [
        name(v)
        if k in ("", v) or (k == planner_label(v) and not is_checkpoint(v))
        else f"{k}: {name(v)}"
        for k, v in cks.items()
    ]
    if not all(is_checkpoint(v) for v in cks.values()):
        return "planners: " + ", ".join(parts)
    return ("checkpoints: " if len(parts) > 1 else "checkpoint: ") + ", ".join(parts)
