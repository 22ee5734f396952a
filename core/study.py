"""The paper's studies at CPU scale: Table 2's ablations and Fig. 3b's data scaling.

A study is a list of variants (a model config and a share of the training scenes), each
trained with one reduced recipe (`Recipe`: the same for every variant, so they compare) and
evaluated on the same unseen scenes: closed loop with MinCost and MinCostCC (log-replay
agents) and open loop (minADE@3s, the most probable plan's ADE). Every run keeps its
checkpoint and its results in a folder of its own, named by what it trains, so a rerun skips
what is done (a variant shared by two studies, the full model at 100 % of the data, is
trained once) and a study can span more than one sitting.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from core.errors import SpnVizError
from core.results import Rate, Totals

STUDY_FORMAT = "spn-viz-study"


@dataclass(frozen=True)
class Recipe:
    """The reduced training and evaluation recipe every variant of a study shares.

    Scene ranges are synthetic seeds [lo, hi). A variant with a share f of the training
    scenes trains round(epochs / f) epochs, so every variant takes about the same number of
    optimisation steps and the data is what differs."""

    train_scenes: tuple[int, int] = (0, 400)
    epochs: int = 3
    val_scenes: tuple[int, int] = (100_000, 100_020)  # per-epoch validation (the history)
    eval_scenes: tuple[int, int] = (400_000, 400_060)  # closed loop: unseen by any training
    open_loop_scenes: tuple[int, int] = (400_000, 400_040)
    policies: tuple[str, ...] = ("mincost", "mincostcc")
    lr: float = 1e-3
    batch_size: int = 64


@dataclass(frozen=True)
class Variant:
    """One trained model of a study: `config` (a `core.model.CONFIGS` name) on `fraction`
    of the recipe's training scenes."""

    key: str  # short name, in tables and folder names
    label: str  # what the row means
    config: str = "small"
    fraction: float = 1.0


STUDIES: dict[str, tuple[Variant, ...]] = {
    "ablations": (
        Variant("full", "full model"),
        Variant("no-prob", "no probability head (λ = μ = 0)", "small-no-prob"),
        Variant("n1", "N = 1 plan", "small-n1"),
        Variant("m1", "M = 1 agent mode", "small-m1"),
    ),
    "scaling": (
        Variant("10%", "10 % of the training scenes", fraction=0.10),
        Variant("25%", "25 % of the training scenes", fraction=0.25),
        Variant("50%", "50 % of the training scenes", fraction=0.50),
        Variant("100%", "100 % of the training scenes", fraction=1.0),
    ),
}

# Table 2 and Fig. 3b of the paper (estimated contacts per 1k miles, minADE@3s in m), for
# the direction each study should show
PAPER = {
    "ablations": {
        "full": {"mincost": 300, "mincostcc": 183, "sdv_min_ade_3s": 0.157, "agent": 0.738},
        "no-prob": {"mincost": 571, "mincostcc": 359, "sdv_min_ade_3s": 0.081, "agent": 0.702},
        "m1": {"mincost": 297, "mincostcc": 181, "sdv_min_ade_3s": 0.156, "agent": 0.838},
        "n1": {"mincost": 298, "mincostcc": 298, "sdv_min_ade_3s": 0.316, "agent": 0.726},
    },
    "scaling": {
        "10%": {"mincost": 838, "mincostcc": 480},
        "25%": {"mincost": 400, "mincostcc": 268},
        "50%": {"mincost": 284, "mincostcc": 198},
        "100%": {"mincost": 279, "mincostcc": 169},
    },
}


def check_recipe(recipe: Recipe) -> None:
    for name in ("train_scenes", "val_scenes", "eval_scenes", "open_loop_scenes"):
        lo, hi = getattr(recipe, name)
        if not (0 <= lo < hi):
            raise SpnVizError(f"study recipe: {name} synth:{lo}..{hi} is empty")
    if recipe.epochs < 1:
        raise SpnVizError(f"study recipe: epochs {recipe.epochs} must be at least 1")
    if not recipe.policies:
        raise SpnVizError("study recipe: no policy to evaluate")


def run_name(variant: Variant, seed: int) -> str:
    """The folder of a trained variant: what it trains, not which study asked for it."""
    return f"{variant.config}-data{round(variant.fraction * 100):03d}-seed{seed}"


def train_config(recipe: Recipe, variant: Variant, seed: int):
    from core.training import TrainConfig

    lo, hi = recipe.train_scenes
    n = max(1, round((hi - lo) * variant.fraction))
    epochs = max(1, round(recipe.epochs / variant.fraction))
    return TrainConfig(
        seeds=(lo, lo + n),
        val_seeds=recipe.val_scenes,
        config=variant.config,
        epochs=epochs,
        batch_size=recipe.batch_size,
        lr=recipe.lr,
        seed=seed,
        val_every=max(1, epochs // 3),
    )


def _trained_epochs(checkpoint: Path, cfg) -> int:
    """Epochs done in `checkpoint` (0: none); a checkpoint of another recipe is an error,
    never silently reused."""
    from core.checkpoint import read_metadata
    from core.training import _cfg_json

    if not checkpoint.exists():
        return 0
    meta = read_metadata(checkpoint)
    want, got = _cfg_json(cfg), meta.get("train")
    if got != want:
        diff = sorted(k for k in want if not isinstance(got, dict) or got.get(k) != want[k])
        raise SpnVizError(
            f"{checkpoint}: trained with another recipe (differs in {', '.join(diff)}); "
            "delete the folder or pick another --out"
        )
    return int(meta.get("epoch", 0))


OPEN_LOOP_KEYS = (
    "sdv_min_ade_3s",
    "sdv_top_ade_3s",
    "sdv_cv_ade_3s",
    "agent_min_ade_3s",
    "agent_cv_ade_3s",
    "plan_p_max",
)


def _read_result(path: Path, key: dict, entries: tuple[str, ...] = (), open_loop=False):
    """A result written for exactly this run and recipe, else None (recomputed). One whose
    figures are broken (edited by hand, tampered) is a `SpnVizError` naming the file and
    the field: it is never used, and never silently replaced. `entries`: the closed-loop
    totals it must hold; `open_loop`: it must hold the open-loop figures."""
    from core import limits
    from core.fileio import read_input_json
    from core.schema import Check, check_totals

    if not (path.exists() or path.is_symlink()):
        return None
    res = read_input_json(path, limits.MAX_JSON_BYTES, "a study result")
    if not isinstance(res, dict) or not isinstance(res.get("key"), dict):
        raise SpnVizError(
            f"{path}: not a study result of spn-viz (never overwritten); give another --out"
        )
    if res["key"] != key:
        return None  # another recipe's or run's: recomputed
    c = Check(f"{path} (delete it to recompute)")
    for e in entries:
        check_totals(c, c.key(res, e, ""), e)
    for k in OPEN_LOOP_KEYS if open_loop else ():
        c.number(c.key(res, k, ""), k)
    return res


def _write_json(path: Path, obj: dict) -> None:
    from core.fileio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2) + "\n")


# The policy each of a recipe's names runs: MinCostCC with exact boxes (no check margin, as the
# paper's), the check every study result so far was computed with; results keep the names.
STUDY_POLICY = {"mincost": "mincost", "mincostcc": "mincostcc:0.05:0"}


def _closed_loop(
    checkpoint: str | None,
    policies,
    recipe: Recipe,
    jobs: int,
    executor: str = "processes",
    address: str | None = None,
) -> dict[str, Totals]:
    from core.evaluation import Job, aggregate, run_jobs, run_jobs_ray

    uris = [f"synth:{s}" for s in range(*recipe.eval_scenes)]
    named = {STUDY_POLICY.get(p, p): p for p in policies}
    todo = [Job(u, run, "closed_loop") for run in named for u in uris]
    # always a pool: run in this process, the workers' one-thread torch setting would stay
    # and slow the next variant's training
    if executor == "ray":
        results, failures = run_jobs_ray(todo, checkpoint, address)
    else:
        results, failures = run_jobs(todo, checkpoint, processes=max(2, jobs))
    if failures:
        j, why = failures[0]
        raise SpnVizError(f"study: {j.policy} on {j.uri} failed: {why}")
    report = aggregate(results, failures)  # the study keeps totals, not every scene
    return {named[run]: p.totals() for run, p in report.policies.items()}


def _open_loop(checkpoint: Path, samples) -> dict:
    from core.checkpoint import load_model
    from core.training import evaluate

    model, _ = load_model(checkpoint)
    return evaluate(model, samples)


def run_study(
    name: str,
    out: str | os.PathLike,
    recipe: Recipe = Recipe(),
    seeds: int = 1,
    jobs: int = 2,
    log: Callable[[str], None] = print,
    executor: str = "processes",
    address: str | None = None,
) -> dict:
    """Train and evaluate every variant of study `name` for `seeds` seeds under `out`,
    skipping what earlier runs finished; returns the study's results (`STUDY_FORMAT`). The
    closed loop runs on `executor` (processes: a pool of `jobs`; ray: Ray at `address`);
    training here."""
    from tqdm import tqdm

    from core.training import build_samples, train

    if name not in STUDIES:
        raise SpnVizError(f"unknown study {name!r} (known: {', '.join(STUDIES)})")
    check_recipe(recipe)
    out = Path(out)
    variants = STUDIES[name]
    recipe_json = json.loads(json.dumps(asdict(recipe)))
    from core.metrics import EVENT_METRICS

    # a result written before a metric was added is recomputed (its checkpoint is kept)
    metric_names = list(EVENT_METRICS)
    log_key = {"log": True, "eval_scenes": recipe_json["eval_scenes"], "metrics": metric_names}
    log_res = _read_result(out / "log.json", log_key, ("log",))
    if log_res is None:
        log_t = _closed_loop(None, ["log"], recipe, jobs, executor, address)
        _write_json(out / "log.json", {"key": log_key, **{k: asdict(t) for k, t in log_t.items()}})
        log_res = _read_result(out / "log.json", log_key, ("log",))
    for v in variants:  # a folder of another recipe is refused before anything runs
        for seed in range(seeds):
            _trained_epochs(
                out / run_name(v, seed) / "last.safetensors", train_config(recipe, v, seed)
            )
    open_samples = None
    rows = []
    bar = tqdm(total=len(variants) * seeds, desc=f"study {name}", unit="run", position=0)
    for v in variants:
        for seed in range(seeds):
            cfg = train_config(recipe, v, seed)
            run = out / run_name(v, seed)
            ck = run / "last.safetensors"
            done = _trained_epochs(ck, cfg)
            if done >= cfg.epochs:
                log(f"{v.key} seed {seed}: trained ({run}), skipped")
            else:
                log(
                    f"{v.key} seed {seed}: training {cfg.epochs} epochs on synth:"
                    f"{cfg.seeds[0]}..{cfg.seeds[1]} ({'from epoch ' + str(done) if done else 'new'})"
                )
                for stale in ("open_loop.json", "closed_loop.json"):  # of earlier weights
                    (run / stale).unlink(missing_ok=True)
                train(cfg, run, resume=True, log=lambda s: None)
            key = {
                "checkpoint_epochs": cfg.epochs,
                "train": json.loads(json.dumps(asdict(cfg))),
                "recipe": recipe_json,
                "metrics": metric_names,
            }
            open_key = {k: v for k, v in key.items() if k != "metrics"}  # no event metric
            opened = _read_result(run / "open_loop.json", open_key, open_loop=True)
            if opened is None:
                if open_samples is None:
                    open_samples = build_samples(range(*recipe.open_loop_scenes), cfg, None)
                opened = {"key": open_key, **_open_loop(ck, open_samples)}
                _write_json(run / "open_loop.json", opened)
            closed = _read_result(run / "closed_loop.json", key, tuple(recipe.policies))
            if closed is None:
                log(f"{v.key} seed {seed}: closed loop on {len(range(*recipe.eval_scenes))} scenes")
                closed_t = _closed_loop(str(ck), recipe.policies, recipe, jobs, executor, address)
                closed = {"key": key, **{k: asdict(t) for k, t in closed_t.items()}}
                _write_json(run / "closed_loop.json", closed)
                closed = _read_result(run / "closed_loop.json", key, tuple(recipe.policies))
            rows.append(
                {
                    "variant": v.key,
                    "seed": seed,
                    "run": run.name,
                    "open_loop": {k: v2 for k, v2 in opened.items() if k != "key"},
                    "closed_loop": {k: v2 for k, v2 in closed.items() if k != "key"},
                }
            )
            bar.update(1)
    bar.close()
    return summarise(name, recipe, variants, rows, log_res["log"], seeds)


def _pooled(entries: list[Totals], metric: str) -> Rate:
    """A rate over several seeds' runs: their events over their miles, with the 95 % CI."""
    return Rate.of(sum(e.rate(metric).count for e in entries), sum(e.miles for e in entries))


def summarise(name, recipe, variants, rows, log_entry, seeds) -> dict:
    """Per variant: closed-loop rates pooled over seeds (95 % CI) with the spread across
    seeds, and open-loop figures (mean and spread across seeds)."""
    from core.metrics import EVENT_METRICS

    table = []
    for v in variants:
        mine = [r for r in rows if r["variant"] == v.key]
        entry = {
            "variant": v.key,
            "label": v.label,
            "config": v.config,
            "fraction": v.fraction,
            "seeds": len(mine),
            "closed_loop": {},
            "open_loop": {},
        }
        for pol in recipe.policies:
            per = [Totals.from_json(r["closed_loop"][pol], f"{r['run']} {pol}") for r in mine]
            e = {"miles": sum(p.miles for p in per)}
            for metric in EVENT_METRICS:
                vals = [p.rate(metric).per_1k_miles for p in per]
                e[metric] = {
                    **asdict(_pooled(per, metric)),
                    "seed_std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                }
            prog = [p.progress for p in per if p.progress is not None]
            e["progress"] = float(np.mean(prog)) if prog else None
            entry["closed_loop"][pol] = e
        for k in OPEN_LOOP_KEYS:
            vals = [r["open_loop"][k] for r in mine]
            entry["open_loop"][k] = {
                "mean": float(np.mean(vals)),
                "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
            }
        table.append(entry)
    return {
        "format": STUDY_FORMAT,
        "study": name,
        "recipe": json.loads(json.dumps(asdict(recipe))),
        "seeds": seeds,
        "log_replay": log_entry,
        "variants": table,
        "runs": rows,
        "paper": PAPER.get(name, {}),
    }


def rate_p_value(c1: int, m1: float, c2: int, m2: float) -> float:
    """Two-sided p-value that two Poisson rates, c1 events in m1 miles and c2 in m2, are
    equal: the exact conditional test (given c1 + c2 events, c1 is binomial with p =
    m1 / (m1 + m2)); 1.0 without events."""
    from scipy.stats import binomtest

    n = c1 + c2
    if n == 0 or m1 <= 0 or m2 <= 0:
        return 1.0
    # scipy's exact test sums the outcomes no more likely than the one seen, as the
    # definition does, without a term per outcome (any count takes constant time)
    return float(min(1.0, binomtest(int(c1), int(n), m1 / (m1 + m2)).pvalue))
