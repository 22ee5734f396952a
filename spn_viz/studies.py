"""A study's results (`core.study.run_study`) as docs/studies/<study>.md, a PNG of its plots
(matplotlib) and the raw JSON; the findings against the paper's direction are worded from
the measured numbers, with the test behind each, so a rerun cannot keep a stale claim."""

from __future__ import annotations

import json
from pathlib import Path

from core.fileio import atomic_path
from core.policy import DEFAULT_ALPHA
from core.study import PAPER, rate_p_value

CONTACTS = "estimated_contacts"
POLICY_LABEL = {"mincost": "MinCost", "mincostcc": "MinCostCC"}
SIGNIFICANCE = 0.05
CLEAR_CHANGE = 0.02  # an open-loop figure that moves less than this share has not moved
SLOW_PROGRESS = 0.7  # below this share of the log's distance a run's rates say little


def _rate(e: dict) -> str:
    r = e[CONTACTS]
    sd = f" ± {r['seed_std']:.0f} sd" if r.get("seed_std") is not None else ""
    return f"{r['per_1k_miles']:.0f} ({r['ci95'][0]:.0f}–{r['ci95'][1]:.0f}){sd}, n={r['count']}"


def _ol(v: dict, key: str) -> str:
    e = v["open_loop"][key]
    return f"{e['mean']:.3f}" + (f" ± {e['std']:.3f}" if e.get("std") is not None else "")


def _by_key(result: dict) -> dict:
    return {v["variant"]: v for v in result["variants"]}


def compare_rates(a: dict, b: dict, metric: str = CONTACTS) -> tuple[str, float]:
    """('higher' | 'lower' | 'equal', p) for rate a against rate b (entries with miles)."""
    ra, rb = a[metric], b[metric]
    p = rate_p_value(ra["count"], a["miles"], rb["count"], b["miles"])
    if ra["per_1k_miles"] == rb["per_1k_miles"]:
        return "equal", p
    return ("higher" if ra["per_1k_miles"] > rb["per_1k_miles"] else "lower"), p


def _verdict(direction_ok: bool, p: float, equal: bool = False) -> str:
    if equal:
        return "**no difference here**"
    if not direction_ok:
        return "**does not hold here**"
    if p < SIGNIFICANCE:
        return "**holds**"
    return "**same direction, not significant at this scale**"


def _pfmt(p: float) -> str:
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def _trend(seq: list[float]) -> str:
    """Whether a figure falls from the first variant to the last, by more than
    `CLEAR_CHANGE` of its value."""
    change = (seq[-1] - seq[0]) / max(abs(seq[0]), 1e-9)
    if abs(change) < CLEAR_CHANGE:
        return f"**no clear change here** ({change:+.0%})"
    return f"**holds** ({change:+.0%})" if change < 0 else f"**does not hold here** ({change:+.0%})"


def findings(result: dict) -> list[str]:
    """One sentence per claim of the paper this study can test, worded from the numbers."""
    vs, out = _by_key(result), []
    pols = [p for p in ("mincost", "mincostcc") if p in result["recipe"]["policies"]]
    cc_lower = []
    for key, v in vs.items():
        if {"mincost", "mincostcc"} <= set(v["closed_loop"]):
            d, p = compare_rates(v["closed_loop"]["mincostcc"], v["closed_loop"]["mincost"])
            cc_lower.append((key, d, p, v))
    if cc_lower:
        parts = [
            f"{k}: {v['closed_loop']['mincostcc'][CONTACTS]['per_1k_miles']:.0f} vs "
            f"{v['closed_loop']['mincost'][CONTACTS]['per_1k_miles']:.0f} ({_pfmt(p)})"
            for k, d, p, v in cc_lower
        ]
        multi = [(k, d, p) for k, d, p, v in cc_lower if k != "n1"]  # N = 1: the same plan
        ok = all(d == "lower" for _, d, _ in multi)
        same = all(d == "equal" for _, d, _ in multi)
        worst_p = max((p for _, _, p in multi), default=1.0)
        pooled, verdict_p = "", worst_p
        if len(multi) > 1:  # every multi-plan variant's runs together
            both = [v["closed_loop"] for k, _, _, v in cc_lower if k != "n1"]
            cc = {
                "miles": sum(b["mincostcc"]["miles"] for b in both),
                CONTACTS: {"count": sum(b["mincostcc"][CONTACTS]["count"] for b in both)},
            }
            mc = {"miles": sum(b["mincost"]["miles"] for b in both),
                  CONTACTS: {"count": sum(b["mincost"][CONTACTS]["count"] for b in both)}}  # fmt: skip
            pp = rate_p_value(
                cc[CONTACTS]["count"], cc["miles"], mc[CONTACTS]["count"], mc["miles"]
            )
            rcc = 1000 * cc[CONTACTS]["count"] / max(cc["miles"], 1e-9)
            rmc = 1000 * mc[CONTACTS]["count"] / max(mc["miles"], 1e-9)
            verdict_p = pp  # every variant in the direction: the pooled test decides
            pooled = (
                f"; all these variants pooled: {rcc:.0f} vs {rmc:.0f} /1k mi "
                f"({rcc / max(rmc, 1e-9):.2f}×, {_pfmt(pp)}: "
                f"{'significant' if pp < SIGNIFICANCE else 'not significant'})"
            )
        out.append(
            "MinCostCC has fewer estimated contacts than MinCost for every variant with more "
            f"than one plan (paper: 183 vs 300): {_verdict(ok, verdict_p, same)} "
            f"(MinCostCC vs MinCost /1k mi, {'; '.join(parts)}{pooled})."
        )
    if result["study"] == "ablations" and "full" in vs:
        full = vs["full"]
        if "no-prob" in vs:
            nop = vs["no-prob"]
            for pol in pols:
                d, p = compare_rates(nop["closed_loop"][pol], full["closed_loop"][pol])
                paper = PAPER["ablations"]
                out.append(
                    f"No probability head → more estimated contacts with {POLICY_LABEL[pol]} "
                    f"(paper: {paper['no-prob'][pol]} vs {paper['full'][pol]}): "
                    f"{_verdict(d == 'higher', p, d == 'equal')} "
                    f"({nop['closed_loop'][pol][CONTACTS]['per_1k_miles']:.0f} vs "
                    f"{full['closed_loop'][pol][CONTACTS]['per_1k_miles']:.0f} /1k mi, {_pfmt(p)})."
                )
            a = nop["open_loop"]["sdv_min_ade_3s"]["mean"]
            b = full["open_loop"]["sdv_min_ade_3s"]["mean"]
            ta = nop["open_loop"]["sdv_top_ade_3s"]["mean"]
            tb = full["open_loop"]["sdv_top_ade_3s"]["mean"]
            out.append(
                "No probability head → lower SDV minADE@3s (paper: 0.081 vs 0.157: without "
                "the likelihood term the experts specialise freely): "
                f"{'**holds**' if a < b else '**does not hold here**'} ({a:.3f} vs {b:.3f} m). "
                "The plan it drives (its first: all are equally probable) against the full "
                f"model's most probable plan: ADE@3s {ta:.3f} vs {tb:.3f} m"
                + (
                    ": without its head the planner cannot tell its good plans from its bad."
                    if ta > tb
                    else ": here its first plan happens to be no worse."
                )
            )
        if "n1" in vs:
            n1 = vs["n1"]
            d, p = compare_rates(n1["closed_loop"]["mincostcc"], full["closed_loop"]["mincostcc"])
            a = n1["open_loop"]["sdv_min_ade_3s"]["mean"]
            b = full["open_loop"]["sdv_min_ade_3s"]["mean"]
            out.append(
                "N = 1 → more estimated contacts with MinCostCC (paper: 298 vs 183): "
                f"{_verdict(d == 'higher', p, d == 'equal')} "
                f"({n1['closed_loop']['mincostcc'][CONTACTS]['per_1k_miles']:.0f} vs "
                f"{full['closed_loop']['mincostcc'][CONTACTS]['per_1k_miles']:.0f} /1k mi, "
                f"{_pfmt(p)}); and higher SDV minADE@3s (paper: 0.316 vs 0.157): "
                f"{'**holds**' if a > b else '**does not hold here**'} ({a:.3f} vs {b:.3f} m)."
            )
        if "m1" in vs:
            m1 = vs["m1"]
            a = m1["open_loop"]["agent_min_ade_3s"]["mean"]
            b = full["open_loop"]["agent_min_ade_3s"]["mean"]
            d, p = compare_rates(m1["closed_loop"]["mincostcc"], full["closed_loop"]["mincostcc"])
            out.append(
                "M = 1 → higher agent minADE@3s (paper: 0.838 vs 0.738): "
                f"{'**holds**' if a > b else '**does not hold here**'} ({a:.3f} vs {b:.3f} m); "
                "MinCostCC's contacts about the same (paper: 181 vs 183): here "
                f"{m1['closed_loop']['mincostcc'][CONTACTS]['per_1k_miles']:.0f} vs "
                f"{full['closed_loop']['mincostcc'][CONTACTS]['per_1k_miles']:.0f} /1k mi "
                f"({_pfmt(p)}{', a significant difference' if p < SIGNIFICANCE else ''})."
            )
    if result["study"] == "scaling":
        ordered = sorted(result["variants"], key=lambda v: v["fraction"])
        lo, hi = ordered[0], ordered[-1]
        for pol in pols:
            d, p = compare_rates(hi["closed_loop"][pol], lo["closed_loop"][pol])
            seq = [v["closed_loop"][pol][CONTACTS]["per_1k_miles"] for v in ordered]
            mono = all(b <= a for a, b in zip(seq, seq[1:], strict=False))
            out.append(
                f"More data → fewer estimated contacts with {POLICY_LABEL[pol]} (paper: "
                f"{PAPER['scaling']['10%'][pol]} at 10 % to {PAPER['scaling']['100%'][pol]} at "
                f"100 %): {_verdict(d == 'lower', p, d == 'equal')} ({hi['label'].split(' of')[0]} vs "
                f"{lo['label'].split(' of')[0]}: {seq[-1]:.0f} vs {seq[0]:.0f} /1k mi, "
                f"{_pfmt(p)}; {'monotone' if mono else 'not monotone'} over "
                f"{', '.join(f'{s:.0f}' for s in seq)})."
            )
        seq = [v["open_loop"]["sdv_min_ade_3s"]["mean"] for v in ordered]
        aseq = [v["open_loop"]["agent_min_ade_3s"]["mean"] for v in ordered]
        out.append(
            f"More data → lower minADE@3s: SDV {_trend(seq)} "
            f"({', '.join(f'{s:.3f}' for s in seq)} m), agents {_trend(aseq)} "
            f"({', '.join(f'{s:.3f}' for s in aseq)} m), from 10 % to 100 %."
        )
    slow = [
        (v["variant"], v["closed_loop"][p]["progress"], POLICY_LABEL.get(p, p))
        for v in result["variants"]
        for p in pols
        if (v["closed_loop"][p].get("progress") or 0) < SLOW_PROGRESS
    ]
    if slow:
        out.append(
            "Read contacts with progress: "
            + ", ".join(
                f"{k} under {name} covers {pr:.2f} of the log's distance" for k, pr, name in slow
            )
            + "; a planner that barely moves meets few agents, so a low contact rate there "
            "is passiveness, not safety (the table's passiveness column)."
        )
    return out


def plot(result: dict, path: Path) -> None:
    """The study's figure: contacts per variant (or per dataset size) for both policies with
    the 95 % intervals and log replay's rate, and the open-loop ADEs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pols = list(result["recipe"]["policies"])
    vs = result["variants"]
    log_rate = result["log_replay"][CONTACTS]["per_1k_miles"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    colours = {"mincost": "#d9822b", "mincostcc": "#2b7bd9"}
    if result["study"] == "scaling":
        x = [v["fraction"] * 100 for v in vs]
        for pol in pols:
            r = [v["closed_loop"][pol][CONTACTS] for v in vs]
            y = [e["per_1k_miles"] for e in r]
            ax.plot(x, y, "s-", color=colours.get(pol), label=POLICY_LABEL.get(pol, pol))
            ax.fill_between(x, [e["ci95"][0] for e in r], [e["ci95"][1] for e in r],
                            color=colours.get(pol), alpha=0.15, lw=0)  # fmt: skip
        ax.set_xscale("log")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.set_xlabel("dataset size [% of the recipe's training scenes]")
        for key, name, style in (
            ("sdv_min_ade_3s", "SDV minADE@3s", "o-"),
            ("sdv_top_ade_3s", "SDV most probable plan ADE@3s", "o--"),
            ("agent_min_ade_3s", "agent minADE@3s", "^-"),
        ):
            bx.plot(x, [v["open_loop"][key]["mean"] for v in vs], style, label=name)
        bx.set_xscale("log")
        bx.set_xticks(x, [f"{v:g}" for v in x])
        bx.set_xlabel("dataset size [%]")
    else:
        import numpy as np

        idx = np.arange(len(vs))
        w = 0.8 / max(len(pols), 1)
        for j, pol in enumerate(pols):
            r = [v["closed_loop"][pol][CONTACTS] for v in vs]
            y = np.array([e["per_1k_miles"] for e in r])
            err = np.array([[a - e["ci95"][0] for a, e in zip(y, r, strict=True)],
                            [e["ci95"][1] - a for a, e in zip(y, r, strict=True)]])  # fmt: skip
            ax.bar(idx + (j - (len(pols) - 1) / 2) * w, y, w, yerr=err, capsize=3,
                   color=colours.get(pol), label=POLICY_LABEL.get(pol, pol))  # fmt: skip
        ax.set_xticks(idx, [v["variant"] for v in vs])
        keys = (
            ("sdv_min_ade_3s", "SDV minADE@3s"),
            ("sdv_top_ade_3s", "SDV picked plan ADE@3s"),
            ("agent_min_ade_3s", "agent minADE@3s"),
        )
        w2 = 0.8 / len(keys)
        for j, (key, name) in enumerate(keys):
            bx.bar(idx + (j - 1) * w2, [v["open_loop"][key]["mean"] for v in vs], w2, label=name)
        bx.set_xticks(idx, [v["variant"] for v in vs])
    ax.axhline(log_rate, color="grey", ls="-.", lw=1, label="log replay")
    cv = sum(v["open_loop"]["sdv_cv_ade_3s"]["mean"] for v in vs) / len(vs)  # same samples
    bx.axhline(cv, color="grey", ls=":", lw=1.2, label="SDV constant velocity ADE@3s")
    ax.set_ylabel("estimated contacts per 1,000 miles")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3, ls="--")
    ax.legend(fontsize=8)
    ax.set_title("closed loop (95 % intervals)", fontsize=10)
    bx.set_ylabel("m")
    bx.set_ylim(bottom=0)
    bx.grid(alpha=0.3, ls="--")
    bx.legend(fontsize=8)
    bx.set_title("open loop, unseen scenes", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


TITLES = {
    "ablations": "Table 2 at CPU scale: the ablations",
    "scaling": "Fig. 3b at CPU scale: more training data",
}


def markdown(result: dict, command: str, png: str, raw: str) -> str:
    rc = result["recipe"]
    tr, ev, ol = rc["train_scenes"], rc["eval_scenes"], rc["open_loop_scenes"]
    pols = list(rc["policies"])
    log_e = result["log_replay"]
    seeds = sorted({v["seeds"] for v in result["variants"]})
    lines = [
        f"# {TITLES.get(result['study'], result['study'])}",
        "",
        "Measured by `spn-viz study` (written by it: edit the code, not this page). "
        f"Each variant: {'/'.join(str(s) for s in seeds)} training "
        f"seed{'s' if seeds != [1] else ''}; "
        "rates pooled over seeds with 95 % Poisson intervals (± the spread across seeds "
        "where there is more than one).",
        "",
        "## Recipe (the same for every variant)",
        "",
        f"- Model `small` (or its ablation config), trained from scratch on synthetic scenes "
        f"`synth:{tr[0]}..{tr[1]}` (a variant's share of them, the first seeds), "
        f"{rc['epochs']} epochs at 100 % (a share f trains round({rc['epochs']}/f) epochs, so "
        f"every variant takes about the same number of steps), Adam lr {rc['lr']:g}, "
        f"batch {rc['batch_size']}, warm-up then cosine, the shipped model's perturbations "
        "(fresh every epoch), features and loss; no DAgger stage (the shipped model's "
        "second stage), so these are weaker than `spn_small`.",
        f"- Closed loop: `synth:{ev[0]}..{ev[1]}` ({ev[1] - ev[0]} scenes no variant trained "
        f"on), log-replay agents, policies {', '.join(POLICY_LABEL.get(p, p) for p in pols)} "
        f"(α {DEFAULT_ALPHA:g}); log replay on the same scenes: {log_e[CONTACTS]['per_1k_miles']:.0f} "
        f"estimated contacts /1k mi over {log_e['miles']:.1f} miles.",
        f"- Open loop: `synth:{ol[0]}..{ol[1]}`, every 0.5 s, unperturbed: minADE@3s of the "
        "plans and of the agents' modes, and the ADE@3s of the plan MinCost picks (the most "
        "probable).",
        "",
        "```bash",
        command,
        "```",
        "",
        "## Results",
        "",
        "| variant | seeds | "
        + " | ".join(f"contacts /1k mi, {POLICY_LABEL.get(p, p)} (95 %)" for p in pols)
        + f" | progress vs log ({' / '.join(POLICY_LABEL.get(p, p) for p in pols)}) "
        "| passiveness /1k mi, MinCostCC | SDV minADE@3s (m) | picked plan ADE@3s (m) "
        "| agent minADE@3s (m) | mean p_max |",
        "|---|---|" + "---|" * len(pols) + "---|---|---|---|---|---|",
    ]
    for v in result["variants"]:
        cc = v["closed_loop"].get("mincostcc") or v["closed_loop"][pols[-1]]
        progress = " / ".join(f"{v['closed_loop'][p]['progress']:.2f}" for p in pols)
        lines.append(
            f"| {v['variant']}: {v['label']} | {v['seeds']} | "
            + " | ".join(_rate(v["closed_loop"][p]) for p in pols)
            + f" | {progress} | {cc['passiveness']['per_1k_miles']:.0f} | "
            f"{_ol(v, 'sdv_min_ade_3s')} | "
            f"{_ol(v, 'sdv_top_ade_3s')} | {_ol(v, 'agent_min_ade_3s')} | "
            f"{_ol(v, 'plan_p_max')} |"
        )
    lines += [
        "",
        f"![{result['study']}]({png})",
        "",
        "## The paper's direction, here",
        "",
        *[f"- {s}" for s in findings(result)],
        "",
        f"Raw results (every run, open and closed loop): [{raw}]({raw}). The checkpoints are "
        "not committed; the command above retrains them (it skips what is done).",
        "",
    ]
    return "\n".join(lines)


def write_docs(result: dict, docs_dir: str | Path, command: str) -> list[Path]:
    """docs_dir/<study>.md, .png and .json; returns the paths written."""
    docs = Path(docs_dir)
    name = result["study"]
    png, raw, md = docs / f"{name}.png", docs / f"{name}.json", docs / f"{name}.md"
    plot(result, png)
    with atomic_path(raw) as tmp:
        tmp.write_text(json.dumps(result, indent=2) + "\n")
    with atomic_path(md) as tmp:
        tmp.write_text(markdown(result, command, png.name, raw.name))
    return [md, png, raw]
