"""The built-in synthetic scenes: deterministic, valid, physically plausible, collision free."""

import numpy as np
import pytest

from core.collision import boxes_overlap
from core.scene import AgentKind, LightState, PolylineKind
from core.synth import ALL_FAMILIES, EXTRA_FAMILIES, FAMILIES, family_of, generate
from tests.conftest import scene

SEEDS = range(20)


def _arrays(s):
    out = {"route": s.route, "lights.state": s.lights.state, "lights.lane_ids": s.lights.lane_ids}
    for name in ("sdv", "agents"):
        for f in ("ids", "kind", "xy", "yaw", "velocity", "size", "valid"):
            out[f"{name}.{f}"] = getattr(getattr(s, name), f)
    for f in ("points", "starts", "kind", "lane_id", "successors", "obstacles"):
        out[f"map.{f}"] = getattr(s.map, f)
    return out


def test_same_seed_same_scene_bit_for_bit():
    for seed in (0, 5, 13):
        a, b = generate(seed), generate(seed)
        assert a.id == b.id
        for k, x in _arrays(a).items():
            y = _arrays(b)[k]
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k


def test_different_seeds_differ():
    assert not np.array_equal(generate(8).sdv.xy, generate(16).sdv.xy)


def test_seed_cycles_families_and_family_override():
    assert [family_of(i) for i in range(8)] == list(FAMILIES)
    assert generate(3, "crosswalk").id == "synth-000003-crosswalk"
    # the families outside the cycle are reached by name only
    assert not set(EXTRA_FAMILIES) & {family_of(i) for i in range(64)}
    assert generate(3, "parking_lot").id == "synth-000003-parking_lot"


def _log_collisions(s):
    """(i, j, frame) triples of overlapping valid boxes, SDV = -1, map obstacles included."""
    boxes = np.concatenate([s.sdv.boxes(), s.agents.boxes()])
    valid = np.concatenate([s.sdv.valid, s.agents.valid])
    obs = s.map.obstacles
    if len(obs):
        t = s.num_frames
        boxes = np.concatenate([boxes, np.repeat(obs[:, None], t, 1)])
        valid = np.concatenate([valid, np.ones((len(obs), t), bool)])
    a = len(boxes)
    i, j = np.triu_indices(a, 1)
    hit = boxes_overlap(boxes[i], boxes[j]) & valid[i] & valid[j]  # (pairs, T)
    return [(int(i[p]) - 1, int(j[p]) - 1, int(f)) for p, f in zip(*np.nonzero(hit))]


@pytest.mark.parametrize("family", list(ALL_FAMILIES))
def test_family_over_20_seeds(family):
    for seed in SEEDS:
        s = scene(seed, family)
        s.validate()
        assert s.id == f"synth-{seed:06d}-{family}"
        assert 201 <= s.num_frames <= 251 and s.dt == 0.1
        assert s.agents.num_objects > 0
        assert not _log_collisions(s), f"{s.id}: collision in the log"
        # the map around the SDV spans at least ~200 m
        ext = s.map.points.max(0) - s.map.points.min(0)
        assert ext.max() >= 150.0, s.id
        _check_physics(s)


def _check_physics(s):
    dt = s.dt
    moving = np.concatenate([s.sdv.speed, s.agents.speed])
    valid = np.concatenate([s.sdv.valid, s.agents.valid])
    kinds = np.concatenate([[AgentKind.VEHICLE], s.agents.kind])
    both = valid[:, 1:] & valid[:, :-1]
    acc = np.diff(moving, axis=1) / dt
    veh = np.isin(kinds, [AgentKind.VEHICLE, AgentKind.CYCLIST])
    # |a| <= 4 except emergency braking to 8 (plus rounding of the logged speeds)
    assert (acc[veh][both[veh]] <= 4.0 + 0.05).all(), s.id
    assert (acc[veh][both[veh]] >= -8.0 - 0.05).all(), s.id
    # curvature consistent with speed: lateral acceleration within a few m/s^2
    yaw = np.unwrap(np.concatenate([s.sdv.yaw, s.agents.yaw]), axis=1)
    rate = np.abs(np.diff(yaw, axis=1)) / dt
    lat = rate * moving[:, 1:]
    fast = both & veh[:, None] & (moving[:, 1:] > 3.0)
    assert (lat[fast] <= 3.5).all(), (s.id, float(lat[fast].max()))
    # the logged SDV's position follows its velocity
    v_fd = np.diff(s.sdv.xy[0], axis=0) / dt
    err = np.linalg.norm(v_fd - s.sdv.velocity[0, 1:], axis=-1)
    assert np.median(err) < 0.5, s.id


def test_families_have_their_features():
    sig = scene(0, "signalised_intersection")
    assert sig.lights.lane_ids.size == 4
    assert {LightState.RED, LightState.GREEN} <= set(np.unique(sig.lights.state).tolist())
    stop = scene(0, "stop_intersection")
    assert (stop.agents.kind == AgentKind.PEDESTRIAN).any()
    truck = [scene(s, "parked_truck") for s in range(5)]
    assert any(len(t.map.obstacles) for t in truck)
    parked = scene(0, "curved_road")
    still = (parked.agents.speed.max(1) == 0) & parked.agents.valid.all(1)
    assert still.sum() >= 3


def test_parking_lot_is_an_aisle_between_rows_of_parked_cars():
    """The parking lot: no lane boundary or road edge (as nuScenes 0916), standing vehicles
    in rows on both sides of the SDV's route, people walking, everyone slow; some aisles
    turn."""
    turns = 0
    for seed in range(8):
        s = scene(seed, "parking_lot")
        kinds = set(s.map.kind.tolist())
        assert not kinds & {PolylineKind.LANE_BOUNDARY, PolylineKind.ROAD_EDGE}, s.id
        ag = s.agents
        parked = (ag.kind == AgentKind.VEHICLE) & (ag.speed.max(1) == 0) & ag.valid.all(1)
        assert parked.sum() >= 40, s.id
        # each parked car's signed distance from the SDV's route (left > 0), at the route's
        # point nearest to it (the aisle may turn)
        car = ag.xy[parked, 0]
        r = s.route
        near = np.linalg.norm(car[:, None] - r[None], axis=-1).argmin(1)
        d = r[np.minimum(near + 1, len(r) - 1)] - r[np.maximum(near - 1, 0)]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        rel = car - r[near]
        side = d[:, 0] * rel[:, 1] - d[:, 1] * rel[:, 0]
        assert (side > 3.0).sum() >= 15 and (side < -3.0).sum() >= 15, s.id
        assert np.abs(side).min() > 3.0, s.id  # none in the aisle
        assert (ag.kind == AgentKind.PEDESTRIAN).any(), s.id
        assert s.sdv.speed.max() <= 8.0 and ag.speed.max() <= 8.0, s.id
        yaw = np.unwrap(s.sdv.yaw[0])
        turns += abs(yaw[-1] - yaw[0]) > 1.2  # the SDV's logged drive took the turn
    assert 2 <= turns <= 7


def test_sdv_driver_profiles_differ_across_scenes():
    """The same family is driven differently: SDV cruising speeds spread across seeds."""
    top = [scene(s, "lead_vehicle_brakes").sdv.speed[0].max() for s in SEEDS]
    assert np.std(top) > 0.8


def test_agents_choose_routes_at_intersections():
    """Turning and going straight both occur among intersection agents (multimodal futures)."""
    turns = []
    for seed in range(5):
        s = scene(seed, "signalised_intersection")
        veh = (s.agents.kind == AgentKind.VEHICLE) & (s.agents.valid.sum(1) > 100)
        for a in np.flatnonzero(veh):
            y = np.unwrap(s.agents.yaw[a][s.agents.valid[a]])
            turns.append(round((y[-1] - y[0]) / (np.pi / 2)))
    assert {-1, 0, 1} <= set(turns)
