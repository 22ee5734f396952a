"""The ONNX Runtime backend and the policies stepped together: the same outputs and the
same decisions as torch and as each policy alone, and a clear line when it cannot be used."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from core import backend as B
from core.errors import SpnVizError
from core.metrics import evaluate_run
from core.planner import Planner
from core.sim import first_divergence, simulate, simulate_policies
from core.sources import load_scene

onnx = pytest.mark.skipif(not B.onnx_available(), reason="onnxruntime / onnxscript missing")


@pytest.fixture(scope="module")
def planners():
    return (
        Planner.from_pretrained("mincost", backend="torch"),
        Planner.from_pretrained("mincost", backend="onnx") if B.onnx_available() else None,
    )


@onnx
def test_onnx_outputs_agree_with_torch_on_unseen_frames(planners):
    """Other scenes and frames than the check's, batched (padding), within the tolerance."""
    t, o = planners
    assert t.backend == "torch" and o.backend == "onnx"
    from core.features import collate, featurize

    feats = [featurize(load_scene(u), f, t.features) for u, f in (("synth:41", 50), ("synth:12", 150), ("synth:5", 30))]  # fmt: skip
    batch = collate(feats)
    assert B.check(t.model, o.heads, batch) < B.ATOL
    one = collate(feats[1:2])
    assert B.check(t.model, o.heads, one) < B.ATOL


@onnx
@pytest.mark.parametrize("uri", ["synth:300201", "synth:300202", "synth:300203"])
def test_the_same_decisions_under_torch_and_onnx(planners, uri):
    """Closed loop under MinCost and MinCostCC: the chosen plan equal at every frame and
    every metric and event equal (ADEs and progress to float32's precision), or, where float
    rounding flips a near-tie, the first such frame's cost gap within 1e-4."""
    t, o = planners
    scene = load_scene(uri)
    for policy in ("mincost", "mincostcc"):
        rt = simulate(scene, t.with_policy(policy))
        ro = simulate(scene, o.with_policy(policy))
        d = first_divergence(rt, ro)
        if d is None:
            assert np.abs(rt.sdv - ro.sdv).max() < 1e-3
            mt, mo = evaluate_run(rt), evaluate_run(ro)
            assert mt.values.keys() == mo.values.keys()
            for k in mt.values:  # event counts exactly; ADEs and progress to float32
                assert mt.values[k] == pytest.approx(mo.values[k], rel=1e-5, abs=1e-6), k
            assert [e.kind for e in mt.events] == [e.kind for e in mo.events]
            assert [(e.start, e.agent) for e in mt.events] == [
                (e.start, e.agent) for e in mo.events
            ]
        else:
            assert 0 <= d.gap <= 1e-4, d


@pytest.mark.parametrize("mode", ["closed_loop", "closed_loop_reactive", "open_loop"])
def test_policies_in_lockstep_are_each_run_alone(planners, mode):
    """simulate_policies gives, bit for bit, what simulate gives each policy alone."""
    base = planners[1] or planners[0]
    ps = [base.with_policy(p) for p in ("mincost", "mincostcc", "mincostcc:0.2")]
    for uri in ("synth:27", "synth:3"):
        scene = load_scene(uri)
        both = simulate_policies(scene, ps, mode, end=120)
        for p, run in zip(ps, both):
            alone = simulate(scene, p, mode, end=120)
            assert run.policy == alone.policy
            assert np.array_equal(run.sdv, alone.sdv)
            assert np.array_equal(run.agents_xy, alone.agents_xy)
            assert np.array_equal(run.selected, alone.selected)
            for a, b in zip(run.predictions, alone.predictions):
                assert np.array_equal(a.plans_xy, b.plans_xy)
                assert np.array_equal(a.costs, b.costs)
    other = Planner.from_pretrained("mincost", backend="torch")
    with pytest.raises(ValueError, match="share one forward"):
        simulate_policies(load_scene("synth:3"), [ps[0], other])


def test_the_first_divergence_names_the_frame_and_the_gap(planners):
    t = planners[0]
    scene = load_scene("synth:27")
    a = simulate(scene, t.with_policy("mincost"), end=60)
    b = simulate(scene, t.with_policy("mincostcc"), end=60)
    d = first_divergence(a, b)
    assert d is not None and a.selected[d.index] != b.selected[d.index]
    assert (a.selected[: d.index] == b.selected[: d.index]).all()
    p = a.predictions[d.index]
    assert d.gap == pytest.approx(p.costs[b.selected[d.index]] - p.costs[a.selected[d.index]])
    assert first_divergence(a, a) is None


def _copy_export(tmp_path, monkeypatch, model) -> str:
    """The session's export of `model` copied into an empty cache (no check recorded)."""
    src = B.cache_dir() / "onnx" / f"safepathnet-{B.weights_key(model)}.onnx"
    assert src.exists()
    (tmp_path / "onnx").mkdir()
    dst = tmp_path / "onnx" / src.name
    shutil.copy(src, dst)
    monkeypatch.setenv("SPN_VIZ_CACHE", str(tmp_path))
    return dst


@onnx
def test_an_export_that_disagrees_with_torch_is_not_used(planners, tmp_path, monkeypatch, capsys):
    t, _ = planners
    _copy_export(tmp_path, monkeypatch, t.model)

    def differs(*_):
        raise B.BackendError("output controls differs from torch's by 0.5")

    monkeypatch.setattr(B, "check", differs)
    heads = B.make_heads(t.model, "auto", t.features)
    assert heads == t.model.heads  # torch, and one line saying why
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "spn-viz: ONNX Runtime backend not used (output controls differs from torch's by "
        "0.5); using torch"
    ]
    with pytest.raises(B.BackendError, match=r"^--backend onnx: output controls differs"):
        B.make_heads(t.model, "onnx", t.features)
    assert not list(tmp_path.glob("onnx/*.checked.json"))  # nothing recorded as checked


@onnx
def test_a_corrupt_export_in_the_cache_is_made_anew(planners, tmp_path, monkeypatch):
    t, _ = planners
    good = _copy_export(tmp_path, monkeypatch, t.model)
    data = good.read_bytes()
    good.write_bytes(b"\x08\x07 not an onnx file")
    made = []

    def export(model, path, example):  # the real export takes 20 s: the good file instead
        made.append(path)
        path.write_bytes(data)

    monkeypatch.setattr(B, "export", export)
    heads = B.make_heads(t.model, "onnx", t.features)
    assert made == [good] and isinstance(heads, B.OnnxHeads)
    assert (tmp_path / "onnx" / (good.stem + ".checked.json")).exists()  # checked, recorded


def test_an_unknown_backend_is_one_line(monkeypatch, capsys):
    from spn_viz.cli import main

    assert main(["eval", "--scenes", "synth:0..1", "--backend", "tensorrt"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --backend: unknown backend 'tensorrt' (known: auto, torch, onnx)"]
    monkeypatch.setenv("SPN_VIZ_BACKEND", "gpu")
    with pytest.raises(SpnVizError, match=r"SPN_VIZ_BACKEND='gpu': unknown backend"):
        Planner.from_pretrained()


def _one_frame(uri: str) -> int:
    from core.planner import Planner

    p = Planner.from_pretrained("mincost")
    return int(p.plan(load_scene(uri), 30).selected)


@onnx
def test_workers_forked_while_this_process_holds_a_session(planners):
    """A worker forked from a process whose ONNX Runtime session (and its threads) is alive
    makes its own and runs: the inherited one is set aside, not destroyed (destroying it
    waited on threads the fork did not copy: a hang); eval's pool also works after it."""
    import multiprocessing as mp
    import threading

    from core.evaluation import Job, run_jobs

    assert planners[1].backend == "onnx" and B._SESSIONS  # a live session here
    out = {}

    def work():
        with mp.get_context("fork").Pool(2) as pool:
            out["fork"] = pool.map(_one_frame, ["synth:3", "synth:5"])
        out["eval"] = run_jobs([Job("synth:3", "mincost", "closed_loop")] * 1, processes=2)

    t = threading.Thread(target=work, daemon=True)
    t.start()
    t.join(240)
    assert not t.is_alive(), "forked workers hung"
    assert len(out["fork"]) == 2 and len(out["eval"][0]) == 1


@onnx
def test_small_batches_run_on_one_thread_and_agree_with_the_pool(planners):
    """A lone frame is run on the one-thread session, a larger batch on the thread pool;
    both are the same export and agree with torch (and with each other)."""

    from core.features import collate, featurize

    t, _ = planners
    path = B.onnx_heads(t.model, t.features, threads=2).path
    heads = B.OnnxHeads(path, 2, one_thread_small=True)
    assert heads.single.get_session_options().intra_op_num_threads == 1
    assert heads.session.get_session_options().intra_op_num_threads == 2
    feats = [featurize(load_scene("synth:7"), f, t.features) for f in (20, 60, 100, 140)]
    big, one = collate(feats), collate(feats[:1])
    assert big["sdv"].shape[0] > B.SINGLE_THREAD_BATCH >= one["sdv"].shape[0]
    a, b = heads(big), heads(one)
    for k in B.OUTPUTS:  # the first frame of the batch, on the pool, is the lone frame's
        n = b[k].shape[1] if b[k].ndim > 1 else None
        got = a[k][:1] if k in ("controls", "plan_logits") else a[k][:1, :n]
        assert np.allclose(got, b[k], atol=B.ATOL)
    assert B.check(t.model, heads, big) < B.ATOL


@onnx
def test_which_session_runs_lone_frames_is_measured_once_and_recorded(
    planners, tmp_path, monkeypatch
):
    """The choice of one thread for lone frames is measured once per export and thread
    count, recorded beside the export's check, and read back (not measured) next time; a
    record without it, or with a broken one, is measured again."""
    import json

    t, _ = planners
    monkeypatch.setenv("SPN_VIZ_CACHE", str(tmp_path))
    B._SESSIONS.clear()
    calls = []
    real = B.one_thread_is_faster

    def counted(*a):
        calls.append(a[0].session.get_session_options().intra_op_num_threads)
        return real(*a)

    monkeypatch.setattr(B, "one_thread_is_faster", counted)
    h = B.onnx_heads(t.model, t.features, threads=2)
    rec_path = h.path.with_suffix(".checked.json")
    rec = json.loads(rec_path.read_text())
    assert calls == [2] and isinstance(rec["one_thread_small"]["2"], bool)
    assert (h.single is not h.session) == rec["one_thread_small"]["2"]
    B._SESSIONS.clear()
    B.onnx_heads(t.model, t.features, threads=2)
    assert calls == [2]  # read back
    rec["one_thread_small"] = "broken"
    rec_path.write_text(json.dumps(rec))
    B._SESSIONS.clear()
    B.onnx_heads(t.model, t.features, threads=2)
    assert calls == [2, 2]
    B._SESSIONS.clear()
