"""Model pieces: kinematic decoder, matcher, loss, features' invariances, checkpoints."""

import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch

from core import CheckpointError
from core.checkpoint import load_model, save_checkpoint
from core.features import FeatureConfig, collate, featurize, targets
from core.kinematics import unicycle_controls, unicycle_rollout
from core.loss import LossConfig, safepathnet_loss
from core.matcher import imitation_cost, match
from core.model import CONFIGS, SafePathNet, get_config, num_parameters
from core.scene import MapData, Tracks, transform_scene
from tests.conftest import scene

CFG = FeatureConfig()


def test_paper_config_has_5_7m_parameters():
    n = num_parameters(SafePathNet(get_config("paper")))
    assert abs(n - 5.7e6) <= 0.05 * 5.7e6, n
    assert num_parameters(SafePathNet(get_config("small"))) < n / 4


def test_ablation_configs_build():
    for name in ("paper-no-prob", "paper-n1", "paper-m1"):
        cfg = CONFIGS[name]
        assert SafePathNet(cfg).cfg == cfg
    with pytest.raises(ValueError, match="unknown model config"):
        get_config("huge")


def test_kinematics_round_trip_numpy_and_torch():
    rng = np.random.default_rng(0)
    state0 = np.array([[1.0, -2.0, 0.3, 8.0, 0.5]] * 4)
    jerk = rng.uniform(-2, 2, (4, 45))
    curv = rng.uniform(-0.05, 0.05, (4, 45))
    states = unicycle_rollout(state0, jerk, curv, 0.1)
    assert states.shape == (4, 45, 5) and (states[..., 3] > 0).all()
    j2, k2 = unicycle_controls(state0, states, 0.1)
    np.testing.assert_allclose(j2, jerk, atol=1e-9)
    np.testing.assert_allclose(k2, curv, atol=1e-9)
    st = unicycle_rollout(torch.tensor(state0), torch.tensor(jerk), torch.tensor(curv), 0.1)
    np.testing.assert_allclose(st.numpy(), states, atol=1e-9)


def test_kinematics_straight_line_and_speed_floor():
    s0 = np.array([0.0, 0.0, 0.0, 10.0, 0.0])
    out = unicycle_rollout(s0, np.zeros(10), np.zeros(10), 0.1)
    np.testing.assert_allclose(out[:, 0], np.arange(1, 11) * 1.0)
    np.testing.assert_allclose(out[:, 1:3], 0.0)
    stop = unicycle_rollout(np.array([0, 0, 0, 1.0, -5.0]), np.zeros(20), np.zeros(20), 0.1)
    assert (stop[:, 3] >= 0).all() and stop[-1, 3] == 0.0
    # at standstill the acceleration is the speed's (0), not the braking command's
    assert (stop[stop[:, 3] == 0.0][1:, 4] == 0.0).all()
    assert np.diff(stop[:, 3]) / 0.1 == pytest.approx(stop[1:, 4])


def test_kinematics_speed_bound_and_restart_without_dead_time():
    fast = unicycle_rollout(np.array([0, 0, 0, 39.0, 3.0]), np.full(45, 5.0), np.zeros(45), 0.1)
    assert fast[:, 3].max() == pytest.approx(40.0) and fast[-1, 4] == 0.0
    # stopped after braking hard, a positive command moves it at once (no negative
    # acceleration left over to climb out of)
    s0 = np.array([0, 0, 0, 0.0, -6.0])
    jerk = np.concatenate([np.zeros(5), np.full(5, 10.0)])
    out = unicycle_rollout(s0, jerk, np.zeros(10), 0.1)
    assert (out[:5, 3] == 0).all() and out[5, 3] > 0
    t = unicycle_rollout(torch.tensor(s0), torch.tensor(jerk), torch.zeros(10), 0.1)
    np.testing.assert_allclose(t.numpy(), out, atol=1e-9)


def test_matcher_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(4, 3, 6, 10, 3, generator=g)
    tgt = torch.randn(4, 3, 10, 3, generator=g)
    mask = torch.rand(4, 3, 10, generator=g) > 0.3
    probs = torch.softmax(torch.randn(4, 3, 6, generator=g), -1)
    il = imitation_cost(pred, tgt, mask)
    idx = match(il, probs, 0.5)
    for b in range(4):
        for a in range(3):
            costs = []
            steps = [t for t in range(10) if mask[b, a, t]]
            for k in range(6):
                c = sum(float((pred[b, a, k, t] - tgt[b, a, t]).abs().sum()) for t in steps)
                c /= max(len(steps), 1)  # per-step mean
                costs.append(c + 0.5 * (1 - float(probs[b, a, k])))
            assert int(idx[b, a]) == int(np.argmin(costs))
            assert float(il[b, a, idx[b, a]]) == pytest.approx(
                min(costs) - 0.5 * (1 - float(probs[b, a, idx[b, a]])), rel=1e-5
            )


def test_matcher_floor_is_the_cheapest_assignment_meeting_it():
    """Against a brute force over every assignment: each expert wins >= floor(share * n) of
    the eligible samples at the least total cost; the others keep their argmin."""
    import itertools

    from core.matcher import match_with_floor

    rng = np.random.default_rng(0)
    for trial in range(40):
        b, k = int(rng.integers(3, 8)), int(rng.integers(2, 4))
        cost = torch.tensor(rng.exponential(1.0, (b, k)))
        cost[:, 0] -= 2.0  # expert 0 wins (nearly) everything: the floor has to bind
        eligible = torch.tensor(rng.uniform(size=b) < 0.8)
        share = float(rng.choice([0.2, 0.34, 0.5]))
        n = int(eligible.sum())
        q = int(share * n)
        got = match_with_floor(cost, eligible, share)
        wta = cost.argmin(-1)
        if q == 0 or k * q > n or (torch.bincount(wta[eligible], minlength=k) >= q).all():
            assert got is None
            continue
        assert got is not None
        assert (got[~eligible] == wta[~eligible]).all()
        counts = torch.bincount(got[eligible], minlength=k)
        assert (counts >= q).all(), (trial, counts, q)
        idx = torch.nonzero(eligible).flatten().tolist()
        best = min(
            sum(float(cost[i, a]) for i, a in zip(idx, combo, strict=True))
            for combo in itertools.product(range(k), repeat=n)
            if min(np.bincount(combo, minlength=k)) >= q
        )
        assert sum(float(cost[i, got[i]]) for i in idx) == pytest.approx(best)


def test_lateral_weight_scales_the_plans_lateral_error():
    pred = torch.zeros(1, 2, 4, 3)
    pred[0, 0, :, 1] = 1.0  # plan 0 is 1 m off sideways
    pred[0, 1, :, 0] = 1.5  # plan 1 is 1.5 m off lengthwise
    tgt, mask = torch.zeros(1, 4, 3), torch.ones(1, 4, dtype=torch.bool)
    plain = imitation_cost(pred, tgt, mask)
    weighted = imitation_cost(pred, tgt, mask, torch.tensor([1.0, 2.0, 1.0]))
    assert plain.tolist() == [[1.0, 1.5]] and weighted.tolist() == [[2.0, 1.5]]


def test_loss_on_a_hand_computed_case():
    # one sample, two plans of two steps; one agent with two modes of one step
    plans = torch.zeros(1, 2, 2, 5)
    plans[0, 0, :, 0] = torch.tensor([1.0, 2.0])  # x of plan 0
    plans[0, 1, :, 0] = torch.tensor([0.0, 0.0])  # plan 1 stays
    out = {
        "plans": plans,
        "controls": torch.zeros(1, 2, 2, 2),
        "plan_logits": torch.tensor([[0.0, math.log(3.0)]]),  # p = 0.25, 0.75
        "agents": torch.tensor([[[[[0.0, 0.0, 0.0]], [[1.0, 1.0, 0.0]]]]]),  # (1, 1, 2, 1, 3)
        "agent_logits": torch.zeros(1, 1, 2),  # q = 0.5, 0.5
    }
    batch = {
        "sdv_target": torch.tensor([[[1.0, 0.0, 0.0], [2.5, 0.0, 0.0]]]),
        "sdv_target_mask": torch.ones(1, 2, dtype=torch.bool),
        "agent_target": torch.tensor([[[[0.8, 1.0, 0.0]]]]),
        "agent_target_mask": torch.ones(1, 1, 1, dtype=torch.bool),
        "agent_valid": torch.ones(1, 1, dtype=torch.bool),
    }
    res = safepathnet_loss(out, batch, LossConfig())
    # SDV: IL = [0 + 0.5, 1 + 2.5] / 2 steps = [0.25, 1.75]; + 1 * (1 - p) = [1.0, 2.0] -> plan 0
    sdv = 0.25 + 1.0 * -math.log(0.25)
    # agent: IL = [0.8 + 1.0, 0.2 + 0] = [1.8, 0.2] -> mode 1; loss 0.2 + 0.04 * log 2
    agent = 0.2 + 0.04 * math.log(2.0)
    assert float(res["sdv"]) == pytest.approx(sdv, rel=1e-6)
    assert float(res["agent"]) == pytest.approx(agent, rel=1e-6)
    assert float(res["loss"]) == pytest.approx(sdv + 10 * agent, rel=1e-6)
    assert res["winner"].tolist() == [0] and res["winner_by_il"].tolist() == [0]
    # relaxed WTA: the winner's imitation weighs 1 - r, every plan's r / N
    relaxed = safepathnet_loss(out, batch, LossConfig(relax_sdv=0.5))
    il = 0.5 * 0.25 + 0.5 * (0.25 + 1.75) / 2
    assert float(relaxed["sdv"]) == pytest.approx(il - math.log(0.25), rel=1e-6)


def _feats(s, frame):
    f = featurize(s, frame, CFG)
    return f, targets(s, frame, f)


def test_moving_the_whole_scene_leaves_inputs_unchanged():
    s = scene(0)
    moved = transform_scene(s, 1.234, np.array([-530.0, 2211.0]))
    for frame in (15, 100):
        a, ta = _feats(s, frame)
        b, tb = _feats(moved, frame)
        for f in ("sdv", "agents", "map", "sdv_state"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=2e-4, err_msg=f)
        np.testing.assert_array_equal(a.agent_index, b.agent_index)
        np.testing.assert_allclose(ta.sdv, tb.sdv, atol=1e-3)
        np.testing.assert_allclose(ta.agents, tb.agents, atol=1e-3)


def test_permuting_agents_permutes_outputs():
    torch.manual_seed(0)
    model = SafePathNet(get_config("small")).eval()
    for p in model.parameters():  # break the zero-initialised heads
        p.data.add_(0.02 * torch.randn_like(p))
    f, _ = _feats(scene(5), 60)
    batch = collate([f])
    perm = torch.randperm(batch["agents"].shape[1])
    pb = dict(batch)
    for k in ("agents", "agents_mask", "agent_valid"):
        pb[k] = batch[k][:, perm]
    with torch.no_grad():
        o, po = model(batch), model(pb)
    torch.testing.assert_close(po["agents"], o["agents"][:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(po["agent_logits"], o["agent_logits"][:, perm], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(po["plans"], o["plans"], atol=1e-4, rtol=1e-4)


def test_scene_without_agents_or_map_works():
    s = scene(2)
    no_agents = s.replace(agents=s.agents.select(np.zeros(0, np.int64)))
    no_map = s.replace(map=MapData.empty(), route=np.zeros((0, 2)))
    model = SafePathNet(get_config("small")).eval()
    for sc in (no_agents, no_map):
        sc.validate()
        f, t = _feats(sc, 40)
        b = collate([f], [t])
        with torch.no_grad():
            out = model(b)
        assert torch.isfinite(out["plans"]).all()
        assert torch.isfinite(safepathnet_loss(out, b, LossConfig())["loss"])
    assert _feats(no_agents, 40)[0].agents.shape[0] == 0
    assert _feats(no_map, 40)[0].map.shape[0] == 0


def test_batch_invariance():
    """A sample's outputs do not depend on what else is in its batch (padding is masked)."""
    model = SafePathNet(get_config("small")).eval()
    for p in model.parameters():
        p.data.add_(0.02 * torch.randn_like(p))
    fa, _ = _feats(scene(6), 50)
    fb, _ = _feats(scene(7), 50)
    with torch.no_grad():
        alone = model(collate([fa]))
        both = model(collate([fa, fb]))
    a = fa.agents.shape[0]
    torch.testing.assert_close(both["plans"][:1], alone["plans"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(both["agents"][:1, :a], alone["agents"][:, :a], atol=1e-4, rtol=1e-4)


def test_checkpoint_round_trip(tmp_path):
    model = SafePathNet(get_config("small"))
    for p in model.parameters():
        p.data.add_(0.01 * torch.randn_like(p))
    path = save_checkpoint(tmp_path / "m.safetensors", model, {"trained_on": "synth:0..1"})
    loaded, meta = load_model(path)
    assert meta["trained_on"] == "synth:0..1" and loaded.cfg == model.cfg
    for (k, v), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    assert (tmp_path / "m.json").exists()
    with pytest.raises(CheckpointError, match="does not match the requested"):
        load_model(path, get_config("paper"))


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch /tmp/spn_viz_pwned",))


def test_pickles_are_refused_and_never_run(tmp_path):
    import os

    marker = "/tmp/spn_viz_pwned"
    if os.path.exists(marker):
        os.remove(marker)
    p1 = tmp_path / "evil.safetensors"
    p1.write_bytes(pickle.dumps(_Evil()))
    p2 = tmp_path / "torch.safetensors"
    torch.save({"w": torch.zeros(2)}, p2)
    for p in (p1, p2):
        with pytest.raises(
            CheckpointError, match="pickle / torch.save file; spn-viz loads safetensors only"
        ):
            load_model(p)
    assert not os.path.exists(marker)


def test_corrupt_and_mismatched_checkpoints(tmp_path):
    model = SafePathNet(get_config("small"))
    path = save_checkpoint(tmp_path / "m.safetensors", model)
    data = path.read_bytes()
    bad = tmp_path / "cut.safetensors"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt safetensors"):
        load_model(bad)
    garbage = tmp_path / "g.safetensors"
    garbage.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    with pytest.raises(CheckpointError, match="bad header|corrupt"):
        load_model(garbage)
    # weights of one config under another config's name
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    import json

    save_file(
        {k: v.contiguous() for k, v in model.state_dict().items()},
        str(other),
        metadata={"spn_viz": json.dumps({"config": dataclasses.asdict(get_config("paper"))})},
    )
    with pytest.raises(CheckpointError, match="(do not match|has shape)"):
        load_model(other)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "none.safetensors")


def test_tracks_select_keeps_shapes():
    tr: Tracks = scene(1).agents
    sub = tr.select(np.array([2, 0]))
    assert sub.xy.shape == (2, tr.num_frames, 2) and list(sub.ids) == [tr.ids[2], tr.ids[0]]


def test_agent_extent_is_the_boxes_lateral_bounds():
    """`agent_extent` from the features against shapely's bounds of each agent's box, built
    from the scene in the SDV's frame at that frame (an independent path: the scene's poses
    and sizes, not the feature columns)."""
    from shapely import affinity
    from shapely.geometry import box

    from core.model import EXTENT_CLIP, agent_extent

    checked = 0
    for seed, frame in ((4, 40), (1, 90), (7, 20)):
        s = scene(seed)
        f, _ = _feats(s, frame)
        got = agent_extent(torch.from_numpy(f.agents))[:, 0].numpy() * 2.0  # metres
        x0, y0, yaw0 = f.pose
        c, sn = math.cos(-yaw0), math.sin(-yaw0)
        for i, j in enumerate(f.agent_index):
            if not f.agents_mask[i, 0]:
                np.testing.assert_array_equal(got[i], 0.0)
                continue
            length, width = s.agents.size[j]
            (x, y), yaw = s.agents.xy[j, frame], s.agents.yaw[j, frame]
            poly = box(-length / 2, -width / 2, length / 2, width / 2)
            poly = affinity.rotate(poly, yaw - yaw0, use_radians=True)
            poly = affinity.translate(
                poly, c * (x - x0) - sn * (y - y0), sn * (x - x0) + c * (y - y0)
            )
            want = np.clip([poly.bounds[1], poly.bounds[3]], -EXTENT_CLIP, EXTENT_CLIP)
            np.testing.assert_allclose(got[i], want, atol=2e-3)
            checked += 1
    assert checked >= 5


def test_a_network_widened_with_the_extent_inputs_computes_what_it_did():
    from core.model import widened_state

    torch.manual_seed(1)
    small = SafePathNet(get_config("small")).eval()
    for p in small.parameters():
        p.data.add_(0.02 * torch.randn_like(p))
    wide = SafePathNet(get_config("small-extent")).eval()
    wide.load_state_dict(widened_state(small, wide.cfg))
    batch = collate([_feats(scene(4), 40)[0], _feats(scene(3), 60)[0]])
    with torch.no_grad():
        a, b = small(batch), wide(batch)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0)
    # once the new columns move, the extent reaches the plans
    with torch.no_grad():
        wide.enc_actor.mlp[0].weight[:, -2:].normal_(0, 0.5)
        assert (wide(batch)["plans"] - a["plans"]).abs().max() > 1e-4
    for bad in (get_config("paper"), dataclasses.replace(get_config("small-extent"), heads=2)):
        with pytest.raises(ValueError, match="cannot be widened"):
            widened_state(small, bad)
    with pytest.raises(ValueError, match="cannot be widened"):
        widened_state(wide, wide.cfg)


def test_route_lights_put_the_sdvs_own_light_on_its_route():
    """With `route_lights`, the route's pieces that pass the SDV's stop line (the lit lane's
    end the log drives through) carry that light, and no other light (the far side's stop
    lines, which the route passes within a few metres, are not taken); the input then
    differs between every light red and every light green on those pieces; without it the
    route carries no light, as before."""
    from core.features import F_MAP, ROUTE, FeatureConfig, featurize, map_pieces
    from core.scene import LightState
    from core.synth import generate

    sc = generate(0)  # a signalised intersection
    m, xy = sc.map, sc.sdv.xy[0]
    ends = {row: [m.polyline(e)[-1] for e in np.flatnonzero(m.lane_id == lane)]
            for row, lane in enumerate(sc.lights.lane_ids)}  # fmt: skip
    near = {
        row: min(np.linalg.norm(xy - p, axis=1).min() for p in pts) for row, pts in ends.items()
    }
    own = min(near, key=near.get)
    assert near[own] < 1.0 and sorted(near.values())[1] > 2.0  # the log drives through one
    on, off = (FeatureConfig(max_map=96, route_lights=r) for r in (True, False))
    pieces = map_pieces(sc, on)
    rows = pieces.light_row[pieces.kind == ROUTE]
    assert set(rows[rows >= 0].tolist()) == {own}
    assert (map_pieces(sc, off).light_row[map_pieces(sc, off).kind == ROUTE] == -1).all()

    def lights(state):
        st = np.full_like(sc.lights.state, int(state))
        return sc.replace(lights=dataclasses.replace(sc.lights, state=st))

    frame = 10
    red, green = (
        featurize(lights(s), frame, on, pieces) for s in (LightState.RED, LightState.GREEN)
    )
    route = pieces.kind[red.map_index] == ROUTE
    lit_route = route & (pieces.light_row[red.map_index] == own)
    assert lit_route.any(), "the route piece with the light is in the input"
    col = F_MAP - len(LightState)
    assert (red.map[lit_route, :, col + LightState.RED] == 1).all()
    assert (green.map[lit_route, :, col + LightState.GREEN] == 1).all()
    assert np.array_equal(red.map[route & ~lit_route], green.map[route & ~lit_route])
