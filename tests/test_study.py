"""The studies (`spn-viz study`): the recipe's arithmetic, the rate test against worked
values, and a tiny study run through the CLI the way a person runs it, twice: the rerun
skips what is done and recomputes only what is missing."""

from __future__ import annotations

import json
import math

import pytest

from core.study import STUDIES, Recipe, rate_p_value, run_name, train_config
from spn_viz.cli import main


def test_rate_test_agrees_with_worked_values():
    # 0 against 10 events over equal miles: 2 * 0.5^10
    assert rate_p_value(0, 1.0, 10, 1.0) == pytest.approx(2 * 0.5**10)
    # equal counts over equal miles: nothing to tell apart
    assert rate_p_value(7, 2.0, 7, 2.0) == pytest.approx(1.0)
    # symmetric in the two rates
    assert rate_p_value(3, 1.5, 12, 2.0) == pytest.approx(rate_p_value(12, 2.0, 3, 1.5))
    # a brute-force sum over the binomial, independent of the log-space code
    c1, m1, c2, m2 = 4, 1.0, 9, 3.0
    n, p = c1 + c2, m1 / (m1 + m2)
    pmf = [math.comb(n, k) * p**k * (1 - p) ** (n - k) for k in range(n + 1)]
    want = sum(x for x in pmf if x <= pmf[c1] * (1 + 1e-9))
    assert rate_p_value(c1, m1, c2, m2) == pytest.approx(want)
    assert rate_p_value(0, 1.0, 0, 1.0) == 1.0


def test_every_variant_takes_about_the_same_steps():
    r = Recipe(train_scenes=(0, 400), epochs=3)
    for v in STUDIES["scaling"]:
        cfg = train_config(r, v, seed=0)
        scenes = cfg.seeds[1] - cfg.seeds[0]
        assert scenes == round(400 * v.fraction)
        assert scenes * cfg.epochs == pytest.approx(400 * 3, rel=0.05)  # scene-epochs
    # the full model of the ablations is the 100 % of the scaling study: one run
    full = STUDIES["ablations"][0]
    hundred = next(v for v in STUDIES["scaling"] if v.fraction == 1.0)
    assert run_name(full, 0) == run_name(hundred, 0)
    assert train_config(r, full, 0) == train_config(r, hundred, 0)


TINY = [
    "--train-scenes", "synth:0..2", "--epochs", "1", "--eval-scenes", "synth:400000..400001",
    "--open-loop-scenes", "synth:400000..400001",
]  # fmt: skip


def test_a_study_resumes_and_writes_its_page(tmp_path, capsys):
    out, docs = tmp_path / "runs", tmp_path / "docs"
    args = ["study", "ablations", "--out", str(out), "--docs", str(docs), *TINY]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert first.count("training 1 epochs") == 4
    md = (docs / "ablations.md").read_text()
    for key in ("full", "no-prob", "n1", "m1"):
        assert f"| {key}: " in md
    assert "## The paper's direction, here" in md and "MinCostCC has fewer" in md
    assert "spn-viz study ablations --out" in md  # the exact command
    assert (docs / "ablations.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    raw = json.loads((docs / "ablations.json").read_text())
    assert raw["format"] == "spn-viz-study" and raw["seeds"] == 1
    assert [v["variant"] for v in raw["variants"]] == ["full", "no-prob", "n1", "m1"]
    nop = next(v for v in raw["variants"] if v["variant"] == "no-prob")
    assert nop["open_loop"]["plan_p_max"]["mean"] == pytest.approx(0.1)  # uniform: no head
    n1 = next(v for v in raw["variants"] if v["variant"] == "n1")
    ol = n1["open_loop"]
    assert ol["sdv_min_ade_3s"]["mean"] == pytest.approx(ol["sdv_top_ade_3s"]["mean"])

    # a rerun trains nothing; a missing result is recomputed, the others are kept
    runs = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/last.safetensors")}
    assert len(runs) == 4
    kept = out / run_name(STUDIES["ablations"][0], 0) / "closed_loop.json"
    gone = out / run_name(STUDIES["ablations"][2], 0) / "closed_loop.json"
    kept_t = kept.stat().st_mtime_ns
    gone.unlink()
    assert main(args) == 0
    second = capsys.readouterr().out
    assert "training" not in second and second.count("skipped") == 4
    assert "n1 seed 0: closed loop" in second and "full seed 0: closed loop" not in second
    assert gone.exists() and kept.stat().st_mtime_ns == kept_t
    assert runs == {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/last.safetensors")}

    # another recipe in the same folder is refused, in one line, not silently reused
    other = [a if a != "synth:0..2" else "synth:0..3" for a in args]
    assert main(other) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained with another recipe" in err[0] and "seeds" in err[0]


def test_study_rejects_bad_options(tmp_path, capsys):
    assert main(["study", "everything", "--out", str(tmp_path)]) == 1
    assert "unknown (known: ablations, scaling)" in capsys.readouterr().err
    assert main(["study", "scaling", "--out", str(tmp_path), "--train-scenes", "synth:5..5"]) == 1
    assert "synth:5..5" in capsys.readouterr().err
