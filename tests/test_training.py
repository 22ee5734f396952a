"""Training runs end to end: deterministic for a seed, resumable, and under DDP (gloo)."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from core.checkpoint import load_model, read_checkpoint
from core.features import FeatureConfig, featurize
from core.training import (
    TrainConfig,
    dagger_label,
    dagger_samples,
    epoch_samples,
    family_code,
    load_scenes,
    perturbed_sample,
    read_states,
    rollout_states,
    state_scenes,
    train,
)
from tests.conftest import scene

TINY = dict(
    seeds=(0, 2),
    val_seeds=(100_000, 100_001),
    epochs=1,
    batch_size=32,
    frame_stride=10,
    features=FeatureConfig(max_agents=16, max_map=48),
)


def _weights(path):
    tensors, _ = read_checkpoint(path)
    return tensors


def test_training_is_deterministic_and_resumable(tmp_path):
    train(TrainConfig(**TINY), tmp_path / "a", log=lambda *_: None)
    train(TrainConfig(**TINY), tmp_path / "b", log=lambda *_: None)
    wa, wb = (
        _weights(tmp_path / "a" / "last.safetensors"),
        _weights(tmp_path / "b" / "last.safetensors"),
    )
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # resuming for a second epoch continues from the first
    two = dict(TINY, epochs=2)
    train(TrainConfig(**two), tmp_path / "a", log=lambda *_: None)
    model, meta = load_model(tmp_path / "a" / "last.safetensors")
    assert meta["epoch"] == 2 and len(meta["history"]) == 2
    assert meta["trained_on"] == "synth:0..2"
    assert not all(torch.equal(wa[k], model.state_dict()[k]) for k in wa)


def test_a_fine_tune_adds_the_extent_inputs_to_a_checkpoint_without_them(tmp_path):
    """`--config small-extent --init` a `small` checkpoint: the first epoch starts from the
    checkpoint's network with the new input columns at zero, and training moves them."""
    from core.errors import SpnVizError

    train(TrainConfig(**TINY), tmp_path / "base", log=lambda *_: None)
    base = tmp_path / "base" / "last.safetensors"
    logged = []
    train(
        TrainConfig(**TINY, config="small-extent", init=str(base)),
        tmp_path / "wide",
        log=logged.append,
    )
    assert any("agent-extent inputs added at zero" in str(m) for m in logged)
    wide, meta = load_model(tmp_path / "wide" / "last.safetensors")
    assert wide.cfg.agent_extent and meta["config"]["name"] == "small-extent"
    w0, w = _weights(base)["enc_actor.mlp.0.weight"], wide.state_dict()["enc_actor.mlp.0.weight"]
    assert w.shape[1] == w0.shape[1] + 2 and w[:, -2:].abs().max() > 0
    # the other way (dropping inputs) is a one-line error, not a silent reshape
    with pytest.raises(SpnVizError, match="does not match"):
        train(
            TrainConfig(**TINY, init=str(tmp_path / "wide" / "last.safetensors")),
            tmp_path / "c",
            log=lambda *_: None,
        )


def test_perturbed_target_rejoins_the_log():
    s = scene(2)
    cfg = TrainConfig()
    rng = np.random.default_rng(0)
    from core.features import map_pieces, targets

    pieces = map_pieces(s, cfg.features)
    f, t = perturbed_sample(s, 50, cfg.features, pieces, cfg.perturb, rng)
    # starts at the perturbed pose (the origin of its frame) ...
    assert np.linalg.norm(t.sdv[0, :2]) < 0.5 + s.sdv.speed[0, 50] * 0.1
    # ... and from step 20 on it is the log, seen from the perturbed frame
    log = targets(s, 50, f)
    np.testing.assert_allclose(t.sdv[20:], log.sdv[20:], atol=1e-5)
    assert np.abs(np.diff(t.sdv[:, :2], axis=0)).max() < 3.0  # no jump


def test_ddp_two_processes_gloo(tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29533",
        "-m",
        "spn_viz.cli",
        "train",
        "--scenes",
        "synth:0..2",
        "--val-scenes",
        "synth:100000..100001",
        "--epochs",
        "1",
        "--batch-size",
        "16",
        "--out",
        str(out),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    model, meta = load_model(out / "last.safetensors")
    assert meta["epoch"] == 1 and meta["world_size"] == 2


def test_perturbations_are_drawn_afresh_every_epoch_and_the_history_shows_the_winners(tmp_path):
    cfg = TrainConfig(**TINY)
    scenes = load_scenes(range(0, 2), cfg)
    a = epoch_samples(scenes, cfg, np.random.default_rng([0, 0]))
    b = epoch_samples(scenes, cfg, np.random.default_rng([0, 1]))
    again = epoch_samples(scenes, cfg, np.random.default_rng([0, 0]))
    sa, sb = (np.stack([f.sdv_state for f, _ in x]) for x in (a, b))
    assert len(a) == len(b) and not np.allclose(sa, sb)  # another epoch, other draws
    np.testing.assert_array_equal(sa, np.stack([f.sdv_state for f, _ in again]))  # seeded
    train(cfg, tmp_path / "a", log=lambda *_: None)
    _, meta = load_model(tmp_path / "a" / "last.safetensors")
    h = meta["history"][-1]
    n = 10
    assert len(h["train"]["winner_share"]) == n and len(h["train"]["mean_plan_prob"]) == n
    assert sum(h["train"]["winner_share"]) == pytest.approx(1.0, abs=1e-3)
    assert 0.0 <= h["train"]["winner_changed_by_prob"] <= 1.0
    assert 1 / n - 1e-6 <= h["plan_p_max"] <= 1.0 and h["plan_entropy"] <= np.log(n) + 1e-6
    assert sum(h["winner_share"]) == pytest.approx(1.0, abs=1e-3)


def test_speed_history_feature_carries_past_speeds():
    from core.features import featurize

    s = scene(4)
    f = 60
    plain = featurize(s, f, FeatureConfig())
    hist = featurize(s, f, FeatureConfig(speed_history=True))
    v = s.sdv.speed[0, f - np.arange(31)]
    np.testing.assert_allclose(plain.sdv[0, :, 2], v[0] / 10.0, rtol=1e-6)
    np.testing.assert_allclose(hist.sdv[0, :, 2], v / 10.0, rtol=1e-6)
    # closed loop, the speeds given replace the log's (the moving flags follow them)
    mine = featurize(s, f, FeatureConfig(speed_history=True), sdv_speeds=np.zeros(30))
    assert (mine.sdv[0, 1:, 2] == 0).all() and (mine.sdv[0, 1:, 0] == 0).all()


def test_dagger_round_trip(tmp_path):
    from dataclasses import replace

    from core.checkpoint import PRETRAINED
    from core.training import dagger_samples

    info = rollout_states(PRETRAINED, range(3, 4), tmp_path / "states.npz")
    st = read_states(tmp_path / "states.npz")
    assert info["states"] == len(st["seed"]) > 0 and (st["seed"] == 3).all()
    assert (st["family"] == family_code(3, None)).all()
    assert st["sdv"].shape == (len(st["seed"]), 5) and st["speeds"].shape[1] == 30
    cfg = TrainConfig(**TINY)
    sc = load_scenes(range(3, 4), cfg)
    samples = dagger_samples(st, state_scenes(sc), cfg)
    assert 0 < len(samples) <= len(st["seed"])
    for f, t in samples:
        assert f.sdv_state[3] >= 0 and np.isfinite(t.sdv).all()
    # a file written before the family column: its states are of `synth:SEED`
    np.savez(tmp_path / "old.npz", **{k: v for k, v in st.items() if k != "family"})
    assert np.array_equal(read_states(tmp_path / "old.npz")["family"], st["family"])
    # a scene of a family by name: its states carry the family, and label only that scene
    rollout_states(PRETRAINED, [(3, "parked_truck")], tmp_path / "truck.npz")
    tr = read_states(tmp_path / "truck.npz")
    assert (tr["seed"] == 3).all() and (tr["family"] == family_code(3, "parked_truck")).all()
    assert not np.array_equal(tr["sdv"][:3], st["sdv"][:3])  # another scene's rollout
    with_truck = load_scenes(range(3, 4), replace(cfg, family_scenes=(("parked_truck", 3, 4),)))
    assert len(dagger_samples(tr, state_scenes(with_truck), cfg)) > 0
    assert dagger_samples(tr, state_scenes(sc), cfg) == []


def test_dagger_real_rolls_out_a_real_scene_and_labels_it_by_its_own_log(tmp_path, monkeypatch):
    """--dagger-real: a real scene's closed-loop states carry its URI (resolved, so another
    spelling of the path names the same scene), label only that scene, and count as its
    frames do (`real_repeat` samples each)."""
    from dataclasses import replace

    from core.checkpoint import PRETRAINED
    from core.scene_log import write_scene
    from core.synth import generate
    from core.training import dagger_samples, real_key

    write_scene(generate(3), tmp_path / "log.mcap")  # a scene log as a user's real one
    info = rollout_states(PRETRAINED, [], tmp_path / "real.npz", real=[str(tmp_path / "log.mcap")])
    st = read_states(tmp_path / "real.npz")
    assert info["real_states"] == info["states"] == len(st["seed"]) > 0
    assert (st["seed"] == -1).all() and (st["family"] == -1).all()
    assert set(st["uri"]) == {real_key(str(tmp_path / "log.mcap"))}
    assert np.diff(st["frame"]).min() == 2  # every 0.2 s, as a real scene's frames
    monkeypatch.chdir(tmp_path)
    cfg = replace(TrainConfig(**TINY), real_scenes=("./log.mcap",), real_repeat=3)
    scenes = load_scenes(range(*cfg.seeds), cfg)
    samples = dagger_samples(st, state_scenes(scenes), cfg)
    assert len(samples) > 0 and len(samples) % 3 == 0 and len(samples) <= 3 * len(st["seed"])
    assert all(samples[i] is samples[i + 1] is samples[i + 2] for i in range(0, len(samples), 3))
    # the same states against the synthetic scene 3 (the same drive, another key): no label
    synth3 = load_scenes(range(3, 4), TrainConfig(**TINY))
    assert dagger_samples(st, state_scenes(synth3), cfg) == []
    # a synthetic round's file and a real one's aggregate
    rollout_states(PRETRAINED, range(0, 1), tmp_path / "a.npz")
    na = len(dagger_samples(read_states(tmp_path / "a.npz"), state_scenes(scenes), cfg))
    both = replace(cfg, dagger=str(tmp_path / "a.npz"), dagger_also=(str(tmp_path / "real.npz"),))
    train(both, tmp_path / "run", log=lambda *_: None)
    _, meta = load_model(tmp_path / "run" / "last.safetensors")
    assert meta["dagger_samples"] == na + len(samples)


def test_a_round_aggregates_the_states_of_earlier_rounds(tmp_path):
    """--dagger-also: every file's states are labelled by this run's labels and trained on
    together (DAgger's aggregation); the run's record names each file."""
    from dataclasses import replace

    from core.checkpoint import PRETRAINED
    from core.training import dagger_samples

    rollout_states(PRETRAINED, range(0, 1), tmp_path / "a.npz")
    rollout_states(PRETRAINED, range(1, 2), tmp_path / "b.npz")
    cfg = TrainConfig(**TINY)
    keys = state_scenes(load_scenes(range(*cfg.seeds), cfg))
    na, nb = (len(dagger_samples(read_states(tmp_path / f), keys, cfg)) for f in ("a.npz", "b.npz"))
    assert na > 0 and nb > 0
    also = replace(cfg, dagger=str(tmp_path / "a.npz"), dagger_also=(str(tmp_path / "b.npz"),))
    train(also, tmp_path / "run", log=lambda *_: None)
    _, meta = load_model(tmp_path / "run" / "last.safetensors")
    assert meta["dagger_samples"] == na + nb
    assert meta["train"]["dagger_also"] == [str(tmp_path / "b.npz")]


def _behind(sc, frame: int, back: int, speed: float) -> np.ndarray:
    """The SDV where the log was `back` frames before `frame`, at `speed`."""
    from core.features import sdv_state_at

    st = sdv_state_at(sc, frame - back)
    st[3] = speed
    return st


def test_retimed_label_drives_on_along_the_log_path_within_its_acceleration():
    from core.geometry import arc_length
    from core.training import RETIME_ACCEL, RETIME_DECEL, retimed_target

    sc = scene(4)
    frame, now = 120, _behind(scene(4), 120, 60, 0.0)  # stopped, 6 s of log behind
    tgt = retimed_target(sc, frame, now)
    assert tgt is not None and tgt.shape == (45, 3)
    xy = np.concatenate([now[None, :2], tgt[:, :2]])
    v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / sc.dt
    a = np.diff(np.concatenate([[now[3]], v])) / sc.dt
    # from standstill, never faster than the bounded acceleration allows (a little for the
    # rejoin's smoothstep and the path's curvature), never braking harder than allowed
    assert a.max() <= RETIME_ACCEL * 1.2 and a.min() >= -RETIME_DECEL * 1.2
    assert v[-1] > 3.0  # it does drive on
    # on the path the log drove: every point within 5 cm of it after the 2 s rejoin
    path = sc.sdv.xy[0, frame - 60 :]
    dense = np.linspace(0, arc_length(path)[-1], 4000)
    s = arc_length(path)
    pts = np.stack([np.interp(dense, s, path[:, 0]), np.interp(dense, s, path[:, 1])], -1)
    d = np.linalg.norm(tgt[20:, None, :2] - pts[None], axis=-1).min(1)
    assert d.max() < 0.05
    # behind the log all the way: at 4.5 s short of where the log is then
    end = dense[np.linalg.norm(pts - tgt[-1, :2], axis=-1).argmin()]
    assert end < s[60 + 45]


def test_retimed_label_is_refused_where_the_drive_is_not_safe_now():
    import dataclasses

    from core.scene import LightState
    from core.training import retimed_target

    sc = scene(4)
    frame, now = 120, _behind(sc, 120, 60, 0.0)
    tgt = retimed_target(sc, frame, now)
    assert tgt is not None
    # a static obstacle on the label's path at step 30
    box = np.array([[*tgt[30, :2], tgt[30, 2], 4.5, 2.0]])
    walled = sc.replace(map=dataclasses.replace(sc.map, obstacles=box))
    assert retimed_target(walled, frame, now) is None
    # a logged agent standing there from now on
    ag = sc.agents
    xy, valid = ag.xy.copy(), ag.valid.copy()
    xy[0, frame:], valid[0, frame:] = tgt[30, :2], True
    parked = sc.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))
    assert retimed_target(parked, frame, now) is None
    # ahead of the log (where it has not been yet) or off its path: no label
    assert retimed_target(sc, frame, _behind(sc, frame, -30, 10.0)) is None
    off = now.copy()
    off[:2] += 3.0 * np.array([-np.sin(now[2]), np.cos(now[2])])
    assert retimed_target(sc, frame, off) is None
    # a stop line crossed on red: refused; the same drive on green: a label
    s0 = scene(0, "signalised_intersection")
    frame, now = 170, _behind(s0, 170, 30, 2.0)

    def lit(state):
        st = np.full_like(s0.lights.state, state)
        return s0.replace(lights=dataclasses.replace(s0.lights, state=st))

    assert retimed_target(lit(LightState.GREEN), frame, now) is not None
    assert retimed_target(lit(LightState.RED), frame, now) is None
    assert retimed_target(lit(LightState.YELLOW), frame, now) is None


def test_a_retimed_label_where_the_log_stood_leaves_as_the_log_left():
    """The log stands 5.5 s at the all-way stop (frames 87-141); the SDV standing there at
    frame 150, after it: without `leave` the label replays the log's wait from its start and
    stands all 4.5 s (the label that taught standing at stop signs); with it, the label
    drives on at the speeds the log left with, and the same where the log never stood."""
    from core.features import sdv_state_at
    from core.training import RETIME_ACCEL, retimed_target

    sc = scene(1, "stop_intersection")
    v = sc.sdv.speed[0]
    assert (v[87:141] < 0.05).all() and v[150] > 1.0  # the log stood, then left
    now = sdv_state_at(sc, 100)
    now[3:] = 0.0
    wait = retimed_target(sc, 150, now)
    go = retimed_target(sc, 150, now, leave=True)
    assert wait is not None and go is not None
    assert np.linalg.norm(wait[-1, :2] - now[:2]) < 0.1
    moved = np.linalg.norm(go[:, :2] - now[:2], axis=1)
    # from standstill up to the log's speeds as it left (1.4 m/s a second after), within
    # the label's acceleration: it has moved by 2 s and goes on
    assert moved[19] > 2.0 and moved[-1] > 10.0
    assert moved[-1] < 0.5 * RETIME_ACCEL * 4.5**2 + 1e-6
    # where the log did not stand, leaving changes the label by less than the log's step
    s4 = scene(4)
    behind = _behind(s4, 120, 60, 0.0)
    a, b = retimed_target(s4, 120, behind), retimed_target(s4, 120, behind, leave=True)
    assert np.abs(a - b)[:, :2].max() < s4.sdv.speed[0, 60:70].max() * s4.dt


V24_LABELS = dict(
    dagger_retime=True,
    dagger_safe=True,
    dagger_hold=True,
    dagger_clearance=0.3,
    dagger_brake=True,
    dagger_brake_moving=True,
)


def _ahead(sc, frame: int, fwd: int) -> np.ndarray:
    """The SDV where the log will be `fwd` frames after `frame`, at the log's speed now."""
    from core.features import sdv_state_at

    st = sdv_state_at(sc, frame + fwd)
    st[3] = sc.sdv.speed[0, frame]
    return st


def _leads(sc, frame: int, target: np.ndarray) -> np.ndarray:
    """(K,) how far (m) each step of `target` is ahead of the log then, along its path."""
    from core.metrics import along_log

    s, s_log = along_log(sc.sdv, target[:, :2])
    return s - s_log[frame + 1 : frame + 1 + len(target)]


def test_an_ahead_label_keeps_the_lead_the_rejoin_gives_back():
    """Scene 4's log drives on at 8.6 m/s; the SDV 3.4 m ahead of it at that speed: the
    rejoin gives the 3.4 m back in 2 s (0.8 of the SDV's pace), the ahead label drives on
    along the log's path at the log's pace and keeps it; level with the log or behind it
    the flag changes nothing."""
    from core.training import (
        AHEAD_M,
        drive_is_safe,
        lead_on_log,
        rejoining_target,
    )

    sc, frame = scene(4), 120
    v24, v28 = TrainConfig(**V24_LABELS), TrainConfig(**V24_LABELS, dagger_ahead=True)
    st = _ahead(sc, frame, 4)
    lead = lead_on_log(sc, frame, st)
    assert 3.0 < lead < 4.0
    old, new = dagger_label(sc, frame, st, v24), dagger_label(sc, frame, st, v28)
    assert old.kind == "rejoin" and new.kind == "ahead"
    rejoin = rejoining_target(sc, frame, st, old.steps)
    assert abs(_leads(sc, frame, rejoin)[19]) < 0.1  # given back by 2 s
    kept = _leads(sc, frame, new.target)
    assert np.abs(kept - lead).max() < 0.2
    assert drive_is_safe(sc, frame, st, new.target, 0.3, float(sc.sdv.size[0, 0]) / 2)
    # level (aside) and behind: the same label with the flag as without it
    for other in (_aside(sc, frame, 0.8), _behind(sc, frame, 8, 6.0), _ahead(sc, frame, 1)):
        assert lead_on_log(sc, frame, other) < AHEAD_M
        a, b = dagger_label(sc, frame, other, v24), dagger_label(sc, frame, other, v28)
        assert (a.kind, a.steps) == (b.kind, b.steps)
        assert (a.target is None and b.target is None) or np.array_equal(a.target, b.target)


def test_an_ahead_label_gives_the_lead_back_where_keeping_it_meets_someone():
    """An agent crossing the path just where the kept lead would meet it, gone by the time
    the log (and the rejoin) gets there: the ahead label is refused and the rejoin is the
    label; every ahead label, over states ahead of the log in several scenes, is safe by the
    labels' margin and only where the state is ahead."""
    import dataclasses

    from core.training import AHEAD_M, drive_is_safe, lead_on_log, retimed_target

    sc, frame = scene(4), 120
    v28 = TrainConfig(**V24_LABELS, dagger_ahead=True)
    st = _ahead(sc, frame, 10)  # 8.6 m ahead
    kept = retimed_target(sc, frame, st, ahead=True)
    ag = sc.agents
    xy, valid = ag.xy.copy(), ag.valid.copy()
    xy[0], valid[0] = kept[20, :2], False
    valid[0, frame + 19 : frame + 24] = True  # there 0.5 s, as the kept lead passes
    crossing = sc.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))
    assert not drive_is_safe(crossing, frame, st, kept)
    lb = dagger_label(crossing, frame, st, v28)
    assert lb.kind == "rejoin"
    n_ahead = 0
    for seed in (0, 3, 4, 7):
        s_ = scene(seed)
        front = float(s_.sdv.size[0, 0]) / 2
        for f in range(40, s_.num_frames - 50, 20):
            for fwd in (2, 5, 10):
                st = _ahead(s_, f, fwd)
                lb = dagger_label(s_, f, st, v28)
                if lb.kind == "ahead":
                    n_ahead += 1
                    assert lead_on_log(s_, f, st) >= AHEAD_M
                    assert drive_is_safe(s_, f, st, lb.target, 0.0, front)
    assert n_ahead > 40  # (of 93 states: the others rejoin)


def _speeds(sc, st: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(K,) m/s the SDV drives `target` at from `st`."""
    xy = np.concatenate([st[None, :2], target[:, :2]])
    return np.linalg.norm(np.diff(xy, axis=0), axis=1) / sc.dt


def test_an_ahead_label_that_keeps_its_speed_for_a_log_pulling_away():
    """Scene 0 at frame 160: the log at 1.3 m/s, pulling away to 8 m/s in the horizon; the
    SDV 10 frames ahead at 4.9 m/s. The ahead label at the log's pace slows it toward the
    log's speed now and goes later; with `keep` it holds 4.9 m/s until the log is faster,
    then drives on at the log's pace. Where the log stood for what crosses a stop
    (stop_intersection 1 at frame 130), the kept speed is refused as unsafe; where the log
    only gets slower (scene 4's SDV faster than the log), `keep` changes nothing."""
    from core.training import drive_is_safe, retimed_target

    sc, frame = scene(0), 160
    st = _ahead(sc, frame, 10)
    st[3] = 4.9
    ahead = TrainConfig(**V24_LABELS, dagger_ahead=True)
    keep = TrainConfig(**V24_LABELS, dagger_ahead=True, dagger_ahead_keep=True)
    slow, held = dagger_label(sc, frame, st, ahead), dagger_label(sc, frame, st, keep)
    assert slow.kind == held.kind == "ahead"
    v_slow, v_held = _speeds(sc, st, slow.target), _speeds(sc, st, held.target)
    assert v_slow.min() < 3.5  # toward the log's 1.3 m/s at 3 m/s^2
    assert v_held.min() > 4.9 - 0.2 and v_held[-1] > 7.0
    assert drive_is_safe(sc, frame, st, held.target, 0.3, float(sc.sdv.size[0, 0]) / 2)
    # a stop the log waited at for cross traffic: holding 3 m/s through it is not safe
    s1 = scene(1, "stop_intersection")
    st1 = _ahead(s1, 130, 25)
    st1[3] = 3.0
    kept = retimed_target(s1, 130, st1, ahead=True, keep=True, check=False)
    assert _speeds(s1, st1, kept).min() > 2.9
    assert not drive_is_safe(s1, 130, st1, kept, 0.3, float(s1.sdv.size[0, 0]) / 2)
    lb = dagger_label(s1, 130, st1, keep)
    assert lb.target is None or not np.allclose(lb.target, kept)
    # a log no faster later than the SDV is now: the same label with `keep` as without
    s4 = scene(4)
    fast = _ahead(s4, 120, 4)
    fast[3] = 11.0
    a = retimed_target(s4, 120, fast, ahead=True)
    b = retimed_target(s4, 120, fast, ahead=True, keep=True)
    assert a is not None and np.abs(a - b).max() < 0.01  # (the log's 8.57-8.58 m/s)


def test_no_retimed_label_where_the_scene_ends_before_its_drive():
    """A state whose 45 steps run past the scene's last frame gets no label (`drive_is_safe`
    refuses such a drive); holding at a red light there once indexed the lights past it."""
    import dataclasses

    from core.features import sdv_state_at
    from core.scene import LightState
    from core.training import retimed_target

    s0 = scene(0, "signalised_intersection")
    red = s0.replace(lights=dataclasses.replace(s0.lights, state=np.full_like(
        s0.lights.state, LightState.RED)))  # fmt: skip
    front, n = float(s0.sdv.size[0, 0]) / 2, s0.num_frames
    for k, back in ((45, 60), (30, 60), (30, 90)):  # behind the line, the log's pace over it
        behind = sdv_state_at(s0, n - k - back)
        behind[3] = 2.0
        for leave in (False, True):
            assert retimed_target(red, n - k, behind, front=front, hold=True, leave=leave) is None
    behind = sdv_state_at(s0, n - 46 - 60)
    behind[3] = 2.0
    assert retimed_target(red, n - 46, behind, front=front, hold=True) is not None  # it fits


def test_dagger_retime_labels_far_states_that_were_dropped(tmp_path):
    from dataclasses import replace

    from core.training import DAGGER_MAX_OFFSET_M, dagger_samples

    cfg = TrainConfig(**TINY)
    sc = load_scenes(range(4, 5), cfg)[0]
    far = _behind(sc.scene, 120, 60, 0.0)
    assert np.linalg.norm(far[:2] - sc.scene.sdv.xy[0, 120]) > DAGGER_MAX_OFFSET_M
    st = {
        "seed": np.array([4]),
        "family": np.array([family_code(4, None)]),
        "frame": np.array([120]),
        "sdv": far[None],
        "speeds": np.zeros((1, 30)),
    }
    assert dagger_samples(st, state_scenes([sc]), cfg) == []
    ((f, t),) = dagger_samples(st, state_scenes([sc]), replace(cfg, dagger_retime=True))
    assert not t.on_log and t.sdv_mask.all() and np.isfinite(t.sdv).all()
    assert abs(t.sdv[0, 0]) < 0.1 and abs(t.sdv[0, 1]) < 0.1  # starts where the SDV is
    assert t.sdv[-1, 0] > 10  # and drives on ahead of it


def _aside(sc, frame: int, lateral: float) -> np.ndarray:
    """The SDV where the log is at `frame`, `lateral` metres to its left."""
    from core.features import sdv_state_at

    st = sdv_state_at(sc, frame)
    st[:2] += lateral * np.array([-np.sin(st[2]), np.cos(st[2])])
    return st


def test_rejoining_target_is_the_rejoining_sample_label_in_the_world():
    from core.features import from_frame
    from core.training import rejoining_sample, rejoining_target

    cfg = TrainConfig(**TINY)
    sc = load_scenes(range(4, 5), cfg)[0]
    now = _aside(sc.scene, 100, 1.5)
    now[2] += 0.1
    f, t = rejoining_sample(sc.scene, 100, cfg.features, sc.pieces, now, None, 30)
    world = rejoining_target(sc.scene, 100, now, 30)
    assert world.shape == (45, 3)
    np.testing.assert_allclose(
        from_frame(t.sdv[:, :2].astype(float), f.pose), world[:, :2], atol=1e-3
    )
    np.testing.assert_allclose(t.sdv[:, 2] + f.pose[2], world[:, 2], atol=1e-4)
    # it starts where the SDV is and ends on the log
    assert np.linalg.norm(world[0, :2] - now[:2]) < 2.0
    np.testing.assert_allclose(world[-1, :2], sc.scene.sdv.xy[0, 145], atol=1e-6)


def test_safe_dagger_labels_never_drive_into_what_the_log_shows():
    """With `dagger_safe`, a state whose rejoining drive hits a logged agent is labelled by
    the log's path at its own pace where that is safe, else by braking to a stop, else not
    at all; the labels kept are safe by the same check, and without the flag nothing
    changes."""
    import dataclasses

    from core.training import (
        dagger_label,
        drive_is_safe,
        rejoining_target,
        retimed_target,
        stopping_target,
    )

    sc = scene(4)
    frame = 120
    safe, plain = TrainConfig(dagger_safe=True), TrainConfig()
    near = _aside(sc, frame, 0.8)
    lb = dagger_label(sc, frame, near, safe)
    assert (lb.kind, lb.target, lb.steps) == ("rejoin", None, 20)
    rejoin = rejoining_target(sc, frame, near, 20)
    assert drive_is_safe(sc, frame, near, rejoin)

    def with_agent_at(scene_, xy_, frames):
        ag = scene_.agents
        xy, valid = ag.xy.copy(), ag.valid.copy()
        xy[0, frames], valid[0, frames] = xy_, True
        return scene_.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))

    # an agent standing on the rejoining drive at step 25 (where the log passes): no rejoin
    blocked = with_agent_at(sc, rejoin[25, :2], slice(frame, None))
    assert not drive_is_safe(blocked, frame, near, rejoin)
    assert dagger_label(blocked, frame, near, plain).kind == "rejoin"  # as before
    lb = dagger_label(blocked, frame, near, safe)
    kind, target = lb.kind, lb.target
    assert kind in ("retimed", "stop", "dropped")
    if target is not None:
        assert drive_is_safe(blocked, frame, near, target)
    # behind the log on its path, slower: the log's path at its own pace, which stops
    # short of an agent far ahead that the log's own timing would reach
    slow = _behind(sc, frame, 8, 2.0)
    fast_path = rejoining_target(sc, frame, slow, 20)
    ahead = with_agent_at(sc, fast_path[40, :2], slice(frame + 30, None))
    lb = dagger_label(ahead, frame, slow, safe)
    kind, target = lb.kind, lb.target
    assert kind == "retimed" and drive_is_safe(ahead, frame, slow, target)
    # ahead of the log (no path it passed to follow) with the rejoining drive blocked 28 m
    # on: braking to a standstill on its heading, 9 m on, is the label
    from core.features import sdv_state_at

    early = sdv_state_at(sc, frame + 8)
    assert retimed_target(sc, frame, early) is None
    cut = rejoining_target(sc, frame, early, 20)
    wall = with_agent_at(sc, cut[40, :2], slice(frame, None))
    stop = stopping_target(sc, early)
    lb = dagger_label(wall, frame, early, safe)
    kind, target = lb.kind, lb.target
    assert kind == "stop" and np.array_equal(target, stop)
    v = np.linalg.norm(np.diff(np.concatenate([early[None, :2], stop[:, :2]]), axis=0), axis=1)
    assert v[-1] == 0 and (np.diff(v) <= 1e-9).all() and v[0] > 0.8 * early[3] * sc.dt
    # the wall closer than the stop reaches: no sample
    close = with_agent_at(sc, stop[-1, :2], slice(frame, None))
    assert dagger_label(close, frame, early, safe).kind == "dropped"
    # and an agent sitting on the SDV itself: nothing is safe, no sample
    sat = with_agent_at(sc, near[:2], slice(frame, None))
    assert dagger_label(sat, frame, near, safe).kind == "dropped"


def test_brake_labels_stop_a_state_no_other_label_is_safe_for():
    """`--dagger-brake`: a state ahead of the log whose rejoin and 4 m/s^2 stop both hit a
    car standing ahead is labelled by a 6 m/s^2 stop that keeps clear of it; a state far
    behind the log whose drive along the log's path meets a car standing on it, by a
    4 m/s^2 stop; both dropped without the flag, and nothing else changes with it."""
    import dataclasses

    from core.features import sdv_state_at
    from core.training import (
        BRAKE_DECEL,
        DAGGER_MAX_OFFSET_M,
        STOP_DECEL,
        dagger_label,
        drive_is_safe,
        retimed_target,
        stopping_target,
    )

    def with_agent_at(scene_, xy_, frames):
        ag = scene_.agents
        xy, valid = ag.xy.copy(), ag.valid.copy()
        xy[0, frames], valid[0, frames] = xy_, True
        return scene_.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))

    sc, frame = scene(4), 120
    n = min(45, sc.num_frames - 1 - frame)
    plain = TrainConfig(dagger_safe=True, dagger_retime=True)
    brake = dataclasses.replace(plain, dagger_brake=True)
    # near: a car standing 2.5 m past where the 4 m/s^2 stop ends
    early = sdv_state_at(sc, frame + 8)
    s4, s6 = stopping_target(sc, early, STOP_DECEL), stopping_target(sc, early, BRAKE_DECEL)
    ahead = np.array([np.cos(early[2]), np.sin(early[2])])
    wall = with_agent_at(sc, s4[-1, :2] + 2.5 * ahead, slice(frame, None))
    assert not drive_is_safe(wall, frame, early, s4[:n]) and drive_is_safe(
        wall, frame, early, s6[:n]
    )
    assert dagger_label(wall, frame, early, plain).kind == "dropped"
    lb = dagger_label(wall, frame, early, brake)
    assert lb.kind == "brake" and np.array_equal(lb.target, s6)
    v = np.linalg.norm(np.diff(np.concatenate([early[None, :2], s6[:, :2]]), axis=0), axis=1)
    assert v[-1] == 0 and np.diff(v).min() / sc.dt**2 >= -BRAKE_DECEL - 1e-6
    # far behind the log: its path at the SDV's pace meets a car standing on it 38 m on
    far = sdv_state_at(sc, frame - 30)
    far[3] = 8.0
    assert np.linalg.norm(far[:2] - sc.sdv.xy[0, frame]) > DAGGER_MAX_OFFSET_M
    path = retimed_target(sc, frame, far)
    blocked = with_agent_at(sc, path[44, :2], slice(frame, None))
    assert dagger_label(blocked, frame, far, plain).kind == "dropped"
    lb = dagger_label(blocked, frame, far, brake)
    assert lb.kind == "brake" and np.array_equal(lb.target, stopping_target(sc, far, STOP_DECEL))
    # where another label is safe, the flag changes nothing; where nothing is, no label
    assert dagger_label(sc, frame, far, brake).kind == dagger_label(sc, frame, far, plain).kind
    sat = with_agent_at(sc, early[:2], slice(frame, None))
    assert dagger_label(sat, frame, early, brake).kind == "dropped"


def test_first_hit_agrees_with_shapely():
    """`first_hit`: the first step at which the SDV's box (grown by the margin) overlaps a
    logged agent's box, as shapely finds it step by step, and that agent's row; None on a
    drive that `drive_is_safe` passes (no light in the way)."""
    import dataclasses

    import shapely

    from core.collision import box_corners
    from core.features import sdv_state_at
    from core.training import drive_is_safe, first_hit, rejoining_target

    sc, frame = scene(4), 120
    now = sdv_state_at(sc, frame)
    drive = rejoining_target(sc, frame, now, 20)
    assert drive_is_safe(sc, frame, now, drive) and first_hit(sc, frame, drive) is None
    ag = sc.agents
    for row, k_in, margin in ((0, 30, 0.0), (ag.xy.shape[0] - 1, 12, 0.0), (0, 25, 1.0)):
        xy, valid = ag.xy.copy(), ag.valid.copy()
        xy[row, frame + 1 + k_in :] = drive[k_in, :2] + [0.0, 2.6]  # beside the way, 2.6 m
        valid[row, frame + 1 + k_in :] = True
        hit_sc = sc.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))
        got = first_hit(hit_sc, frame, drive, margin)
        fut = frame + 1 + np.arange(len(drive))
        grown = np.concatenate(
            [drive, np.broadcast_to(sc.sdv.size[0] + 2 * margin, (len(drive), 2))], -1
        )
        boxes = hit_sc.agents.boxes()[:, fut]
        over = (
            shapely.intersects(
                shapely.polygons(box_corners(grown))[None], shapely.polygons(box_corners(boxes))
            )
            & hit_sc.agents.valid[:, fut]
        )
        steps = np.flatnonzero(over.any(0))
        if len(steps) == 0:
            assert got is None
            continue
        k = int(steps[0])
        assert got is not None and got[0] == k and over[got[1], k]
        assert not drive_is_safe(hit_sc, frame, now, drive, margin)


def test_brake_labels_moving_only_for_what_moves():
    """`--dagger-brake-moving`: the state whose rejoin and 4 m/s^2 stop hit a car standing
    ahead is labelled by the 6 m/s^2 stop where that car drove there (it moves in the log),
    not where it stood there all along (parked: a brake beside it would teach waiting where
    the log goes on); a state 17 m ahead of the log (no path it passed to follow) is not
    labelled by a stop on an open road, only where a car that drove in stands on its way;
    without the rule all four are brake labels."""
    import dataclasses

    from core.features import sdv_state_at
    from core.training import (
        DAGGER_MAX_OFFSET_M,
        PARKED_M,
        STOP_DECEL,
        dagger_label,
        first_hit,
        moves_in_log,
        rejoining_target,
        retimed_target,
        stopping_target,
    )

    sc, frame = scene(4), 120

    def car(spot, came_from_m: float):
        """Agent 0 standing at `spot` from `frame` on, having driven there from
        `came_from_m` to the side at 3 m/s (0: there all along)."""
        ag = sc.agents
        xy, valid = ag.xy.copy(), ag.valid.copy()
        t = np.arange(sc.num_frames)
        away = np.minimum(came_from_m, 3.0 * sc.dt * np.maximum(frame - t, 0))[:, None]
        xy[0], valid[0] = spot + away * np.array([0.0, 1.0]), True
        return sc.replace(agents=dataclasses.replace(ag, xy=xy, valid=valid))

    plain = TrainConfig(dagger_safe=True, dagger_retime=True, dagger_brake=True)
    moving = dataclasses.replace(plain, dagger_brake_moving=True)
    # near the log: a car where the 4 m/s^2 stop reaches, not the 6
    early = sdv_state_at(sc, frame + 8)
    heading = np.array([np.cos(early[2]), np.sin(early[2])])
    spot = stopping_target(sc, early, STOP_DECEL)[-1, :2] + 2.5 * heading
    drove, parked = car(spot, 20.0), car(spot, 0.0)
    assert moves_in_log(drove, 0) and not moves_in_log(parked, 0) and not moves_in_log(sc, -1)
    assert PARKED_M < 20.0
    for world in (drove, parked):  # the rejoin would come to the car first
        hit = first_hit(world, frame, rejoining_target(world, frame, early, 20))
        assert hit is not None and hit[1] == 0
        assert dagger_label(world, frame, early, plain).kind == "brake"
    assert dagger_label(drove, frame, early, moving).kind == "brake"
    assert dagger_label(parked, frame, early, moving).kind == "dropped"
    # where another label is safe, the rule changes nothing
    assert dagger_label(sc, frame, early, moving).kind == dagger_label(sc, frame, early, plain).kind
    # 17 m ahead of the log: nothing on its way, then a car that drove in 3.5 s ahead of it
    ahead = sdv_state_at(sc, frame + 20)
    assert np.linalg.norm(ahead[:2] - sc.sdv.xy[0, frame]) > DAGGER_MAX_OFFSET_M
    assert retimed_target(sc, frame, ahead, check=False) is None
    assert dagger_label(sc, frame, ahead, plain).kind == "brake"
    assert dagger_label(sc, frame, ahead, moving).kind == "dropped"
    cv = stopping_target(sc, ahead, 0.0)
    in_way = car(cv[35, :2], 20.0)
    assert first_hit(in_way, frame, cv)[1] == 0
    lb = dagger_label(in_way, frame, ahead, moving)
    assert lb.kind == "brake" and np.array_equal(lb.target, stopping_target(sc, ahead, STOP_DECEL))


def _lit(sc, state, from_frame: int = 0):
    """`sc` with every light in `state` from `from_frame` on."""
    import dataclasses

    st = sc.lights.state.copy()
    st[:, from_frame:] = state
    return sc.replace(lights=dataclasses.replace(sc.lights, state=st))


def _fronts(sdv_now, target, front):
    steps = np.concatenate([sdv_now[None, :3], target[:, :3]])
    return steps[:, :2] + front * np.stack([np.cos(steps[:, 2]), np.sin(steps[:, 2])], -1)


def _signalised_log():
    """The signalised intersection of seed 0, half the SDV's length, and (F, 5) the log's
    SDV state at every frame."""
    from core.features import sdv_state_at

    s0 = scene(0, "signalised_intersection")
    log = np.array([sdv_state_at(s0, f) for f in range(s0.num_frames)])
    return s0, s0.sdv.size[0, 0] / 2, log


def test_hold_label_stops_the_front_short_of_a_red_light_until_it_turns_green():
    """`--dagger-hold`: a state far behind the log standing before a light that is red
    (the log went on green long ago) had no label; now the log's path at its own pace up to
    HOLD_GAP_M short of the line by the SDV's front, held there while the light is red and
    driven on once it is green."""
    from core.rules import crossings, line_ahead, stop_lines
    from core.scene import LightState
    from core.training import (
        DAGGER_MAX_OFFSET_M,
        HOLD_DECEL,
        HOLD_GAP_M,
        RETIME_ACCEL,
        dagger_label,
        first_light_crossing,
        retimed_target,
    )

    s0, front, log = _signalised_log()
    k, _ = crossings(stop_lines(s0), _fronts(log[0], log[1:], front))
    at = int(k[0]) + 1  # the log's front over a line (on green)
    now = log[at - 20].copy()  # standing where the log was 2 s before that ...
    now[3] = 0.0
    frame = at + 20  # ... 2 s after it
    assert np.linalg.norm(now[:2] - s0.sdv.xy[0, frame]) > DAGGER_MAX_OFFSET_M
    red = _lit(s0, LightState.RED)
    assert retimed_target(red, frame, now, front=front) is None
    tgt = retimed_target(red, frame, now, front=front, hold=True)
    assert tgt is not None and tgt.shape == (45, 3)
    assert first_light_crossing(red, frame, now, tgt, front) is None
    lines = stop_lines(red)
    j, gap = line_ahead(lines, tgt[-1, :2], float(tgt[-1, 2]), front)
    assert j >= 0 and HOLD_GAP_M - 0.05 <= gap <= HOLD_GAP_M + 0.05  # at the line, short of it
    v = np.linalg.norm(np.diff(np.concatenate([now[None, :2], tgt[:, :2]]), axis=0), axis=1)
    a = np.diff(np.concatenate([[now[3]], v / s0.dt])) / s0.dt
    assert a.min() >= -HOLD_DECEL * 1.2 and a.max() <= RETIME_ACCEL * 1.2 and v[-1] < 1e-6
    # green 0.6 s after the unheld drive would have crossed: held short until then, on after
    k0 = crossings(lines, _fronts(now, retimed_target(s0, frame, now), front))[0][0]
    g = int(k0) + 6
    assert g <= 40
    later = _lit(red, LightState.GREEN, frame + 1 + g)
    go = retimed_target(later, frame, now, front=front, hold=True)
    assert go is not None
    k, _ = crossings(lines, _fronts(now, go, front))
    assert len(k) and k[0] >= g
    np.testing.assert_allclose(go[:g], tgt[:g], atol=1e-6)
    # the label: none before, "hold" with the flag; on green the ordinary one
    cfg = TrainConfig(dagger_retime=True, dagger_safe=True)
    hold = TrainConfig(dagger_retime=True, dagger_safe=True, dagger_hold=True)
    assert dagger_label(red, frame, now, cfg).kind == "dropped"
    lb = dagger_label(red, frame, now, hold)
    assert lb.kind == "hold"
    np.testing.assert_allclose(lb.target, tgt)
    assert dagger_label(_lit(s0, LightState.GREEN), frame, now, hold).kind == "retimed"


def test_hold_label_brakes_up_to_its_limit_for_a_red_light_ahead_and_no_further():
    """A state ahead of the log driving at a light that is red, too fast for the stopping
    label (4 m/s^2) to stop short: braked to a stop HOLD_GAP_M short of the line where that
    takes at most HOLD_DECEL, else no label; and the front, not the centre, is what must
    stay short."""
    from core.rules import crossings, stop_lines
    from core.scene import LightState
    from core.training import (
        HOLD_DECEL,
        HOLD_GAP_M,
        STOP_DECEL,
        dagger_label,
        drive_is_safe,
    )

    s0, front, log = _signalised_log()
    lines = stop_lines(s0)
    k, j = crossings(lines, _fronts(log[0], log[1:], front))
    assert len(k)  # the log's front crosses a line (on green)
    at = int(k[0]) + 1  # the log's frame with its front on or past the line
    line = lines.points[j[0]]
    # the log's frame whose front is 10 m short of that line
    short = np.array([(line - p[:2]) @ lines.directions[j[0]] - front for p in log[:at]])
    f1 = int(np.argmin(np.abs(short - 10.0)))
    room = short[f1] - HOLD_GAP_M
    red = _lit(s0, LightState.RED)
    hold = TrainConfig(dagger_retime=True, dagger_safe=True, dagger_hold=True)
    plain = TrainConfig(dagger_retime=True, dagger_safe=True)
    for need, kind in ((5.0, "hold"), (HOLD_DECEL * 1.25, "dropped")):
        st = log[f1].copy()
        st[3] = np.sqrt(2 * need * room)
        assert st[3] ** 2 / (2 * room) > STOP_DECEL
        frame = f1 - 30  # the state is 3 s ahead of the log
        assert dagger_label(red, frame, st, plain).kind == "dropped"
        lb = dagger_label(red, frame, st, hold)
        assert lb.kind == kind
        if kind == "hold":
            ahead = (_fronts(st, lb.target, front) - line) @ lines.directions[j[0]]
            assert ahead.max() <= -HOLD_GAP_M + 0.05  # the front short of the line throughout
            xy = np.concatenate([st[None, :2], lb.target[:, :2]])
            v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / s0.dt
            assert v[-1] == 0 and np.diff(np.concatenate([[st[3]], v])).min() / s0.dt >= -5.01
            # pushed 1 m on, the front crosses while the centre does not: unsafe by the front
            on = lb.target.copy()
            on[:, :2] += 1.0 * np.stack([np.cos(on[:, 2]), np.sin(on[:, 2])], -1)
            n = min(45, s0.num_frames - 1 - frame)
            assert drive_is_safe(red, frame, st, on[:n], front=0.0)
            assert not drive_is_safe(red, frame, st, on[:n], front=front)


def test_clearance_labels_keep_the_logs_clearance_to_a_parked_car():
    """With `dagger_clearance`, a state 0.5 m off the log toward a car parked beside the
    log's path (the log passes it at 0.6 m) is labelled by a rejoin that keeps 0.3 m to it,
    measured with shapely's polygon distance (the plain rejoin, easing the offset out over
    2 s, passes at 0.2 m); where no rejoin keeps it, no sample; where the log itself passes
    closer than the margin, the labels are as without it."""
    import dataclasses

    import shapely

    from core.features import sdv_state_at
    from core.training import dagger_label, rejoining_target

    sc, frame = scene(4), 120
    now = sdv_state_at(sc, frame)
    ag = sc.agents

    def parked(step, gap):  # agent 0 parked beside the log's path at its step `step`
        xy, yaw, valid = ag.xy.copy(), ag.yaw.copy(), ag.valid.copy()
        p, h = sc.sdv.xy[0, frame + 1 + step], sc.sdv.yaw[0, frame + 1 + step]
        lat = sc.sdv.size[0][1] / 2 + ag.size[0][1] / 2 + gap
        xy[0, frame:], yaw[0, frame:] = p - lat * np.array([-np.sin(h), np.cos(h)]), h
        valid[0, frame:] = True
        return sc.replace(agents=dataclasses.replace(ag, xy=xy, yaw=yaw, valid=valid))

    def poly(x, y, h, length, width):
        c, s = np.cos(h), np.sin(h)
        corners = [(length / 2, width / 2), (length / 2, -width / 2),
                   (-length / 2, -width / 2), (-length / 2, width / 2)]  # fmt: skip
        return shapely.Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in corners])

    def clearance(s_, target):
        return min(
            poly(
                *s_.agents.xy[0, frame + 1 + k], s_.agents.yaw[0, frame + 1 + k], *ag.size[0]
            ).distance(poly(*target[k], *sc.sdv.size[0]))
            for k in range(len(target))
        )

    safe = TrainConfig(dagger_safe=True)
    clear = TrainConfig(dagger_safe=True, dagger_clearance=0.3)
    toward = now.copy()
    toward[:2] -= 0.5 * np.array([-np.sin(now[2]), np.cos(now[2])])  # 0.5 m to the right
    car = parked(10, 0.6)
    assert clearance(car, rejoining_target(car, frame, now, 20)) == pytest.approx(0.6, abs=0.01)
    plain = dagger_label(car, frame, toward, safe)
    assert plain.kind == "rejoin" and plain.steps == 20
    assert clearance(car, rejoining_target(car, frame, toward, 20)) < 0.25
    lb = dagger_label(car, frame, toward, clear)
    assert lb.kind == "rejoin" and lb.steps < 20
    assert clearance(car, rejoining_target(car, frame, toward, lb.steps)) >= 0.3
    # the car 4 steps on (3.4 m): no rejoin within 1 s keeps 0.3 m, nor braking: no sample
    near = parked(4, 0.6)
    assert dagger_label(near, frame, toward, safe).kind == "rejoin"
    assert dagger_label(near, frame, toward, clear).kind == "dropped"
    # the log itself passing at 0.2 m: the margin is not asked of the label
    tight = parked(10, 0.2)
    away = now.copy()
    away[:2] += 0.1 * np.array([-np.sin(now[2]), np.cos(now[2])])
    a, b = dagger_label(tight, frame, away, safe), dagger_label(tight, frame, away, clear)
    assert (a.kind, a.steps) == (b.kind, b.steps) == ("rejoin", 20)


def test_family_scenes_train_beside_the_seed_range_and_keep_their_own_dagger_states(tmp_path):
    """`family_scenes`: the parking lots are loaded after the seed range, made realistic as
    the synthetic scenes are, matched only to DAgger states of their own scene (never to a
    state of `synth:SEED` of the same seed), and named in the checkpoint's record."""
    from dataclasses import replace

    from core.augment import RealismConfig
    from core.synth import generate

    cfg = replace(TrainConfig(**TINY), family_scenes=(("parking_lot", 5, 7),))
    scenes = load_scenes(range(0, 2), cfg)
    assert [(s.seed, s.family) for s in scenes] == [
        (0, None), (1, None), (5, "parking_lot"), (6, "parking_lot")
    ]  # fmt: skip
    assert scenes[2].scene.id == generate(5, "parking_lot").id
    real = epoch_samples(scenes, replace(cfg, realism=RealismConfig()), np.random.default_rng(0))
    plain = epoch_samples(scenes, cfg, np.random.default_rng(0))
    n_cycle = sum(len(s.frames) for s in scenes[:2])
    assert len(real) == len(plain) == sum(len(s.frames) for s in scenes)
    lots = [sum(f.agents.shape[0] for f, _ in x[n_cycle:]) for x in (plain, real)]
    assert lots[1] >= lots[0]  # clutter added (the input's cap may already be full)
    changed = [not np.array_equal(a.agents, b.agents) for (a, _), (b, _) in zip(plain, real)]
    assert any(changed[n_cycle:])  # the parking lots are made realistic too
    # a DAgger state names its scene by seed and family: with synth:5 and its parking lot
    # both loaded, each state is labelled by its own scene's log
    both = load_scenes(range(5, 6), cfg)
    assert [s.family for s in both] == [None, "parking_lot", "parking_lot"]
    keys = state_scenes(both)
    assert keys[(5, family_code(5, None))] is both[0]
    assert keys[(5, family_code(5, "parking_lot"))] is both[1]
    assert family_code(5, None) != family_code(5, "parking_lot")
    for sc in both[:2]:
        s5 = sc.scene
        on_log = np.array([*s5.sdv.xy[0, 20], s5.sdv.yaw[0, 20], s5.sdv.speed[0, 20], 0.0])
        st = {"seed": np.array([5]), "family": np.array([family_code(5, sc.family)]),
              "frame": np.array([20]), "sdv": on_log[None],
              "speeds": np.full((1, 30), s5.sdv.speed[0, 20])}  # fmt: skip
        ((f, t),) = dagger_samples(st, keys, cfg)
        want = featurize(s5, 20, cfg.features, sc.pieces, on_log)
        assert np.array_equal(f.map, want.map) and np.array_equal(f.agents, want.agents)
    # a state of a scene not trained on has no label
    st["family"] = np.array([family_code(5, "parked_truck")])
    assert dagger_samples(st, keys, cfg) == []
    train(replace(cfg, seeds=(0, 1), family_scenes=(("parking_lot", 5, 6),)), tmp_path / "r",
          log=lambda *_: None)  # fmt: skip
    _, meta = load_model(tmp_path / "r" / "last.safetensors")
    assert meta["trained_on"] == "synth:0..1 + synth:5..6?family=parking_lot"
    assert meta["train"]["family_scenes"] == [["parking_lot", 5, 6]]


def test_realism_draws_each_scene_afresh_and_real_scenes_train_beside_the_synthetic(tmp_path):
    from dataclasses import replace

    from core.augment import RealismConfig
    from core.training import build_samples
    from tests.conftest import SHARED_DATA

    if not SHARED_DATA.is_dir():
        pytest.skip(f"no real data at {SHARED_DATA}")
    real = f"av2:{SHARED_DATA / 'av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151'}"
    cfg = replace(TrainConfig(**TINY), realism=RealismConfig(), real_scenes=(real,), real_repeat=3)
    scenes = load_scenes(range(0, 2), cfg)
    assert [s.seed for s in scenes] == [0, 1, -1] and scenes[-1].repeat == 3
    plain = epoch_samples(scenes, replace(cfg, realism=None), np.random.default_rng([0, 0]))
    a = epoch_samples(scenes, cfg, np.random.default_rng([0, 0]))
    b = epoch_samples(scenes, cfg, np.random.default_rng([0, 1]))
    n_synth = sum(len(s.frames) for s in scenes[:2])
    assert len(a) == len(b) == len(plain) == n_synth + 3 * len(scenes[-1].frames)
    # the realistic scenes hold more agents than the generated ones (the clutter)
    count = [sum(f.agents.shape[0] for f, _ in x[:n_synth]) for x in (plain, a)]
    assert count[1] > count[0]
    # every repeat of a real frame is its own draw of the perturbation
    reps = np.stack([f.sdv_state for f, _ in a[n_synth : n_synth + 3]])
    assert len(np.unique(reps[:, 4])) == 3
    # validation stays on the synthetic seeds, unperturbed and as generated
    val = build_samples(range(0, 2), cfg, None)
    assert len(val) == n_synth
    train(replace(cfg, seeds=(0, 1)), tmp_path / "r", log=lambda *_: None)
    _, meta = load_model(tmp_path / "r" / "last.safetensors")
    assert meta["trained_on"] == f"synth:0..1 + {real} x3"
    assert meta["train"]["realism"]["clutter_max"] == RealismConfig().clutter_max


def test_a_checkpoint_trained_with_route_lights_plans_with_them(tmp_path):
    """`route_lights` is kept in the checkpoint: the planner made from it puts the SDV's own
    light on its route, as training did."""
    from dataclasses import replace

    from core.features import ROUTE
    from core.planner import Planner
    from core.sources import load_scene

    feats = replace(TINY["features"], route_lights=True)
    train(
        TrainConfig(**dict(TINY, seeds=(0, 1), features=feats)), tmp_path / "r", log=lambda *_: None
    )
    planner = Planner.from_checkpoint(tmp_path / "r" / "last.safetensors")
    assert planner.features == feats
    pieces = planner._pieces(load_scene("synth:0"))
    assert (pieces.light_row[pieces.kind == ROUTE] >= 0).any()
