"""Domain randomisation toward real logs (`core.augment`): each transform keeps the log a
valid, collision-free drive, never touches what the SDV is trained to imitate but by the
time warp, and moves the statistics it is for toward the real samples'."""

import numpy as np
import pytest
from shapely.geometry import Polygon

from core.augment import (
    RealismConfig,
    bystanders,
    clutter,
    realistic,
    time_warp,
    tracker_noise,
)
from core.evaluation import log_run
from core.metrics import estimated_contacts
from core.scene import AgentKind
from tests.conftest import scene


def _box(x, y, yaw, length, width) -> Polygon:
    c, s = np.cos(yaw), np.sin(yaw)
    corners = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2)]  # fmt: skip
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_time_warp_slows_every_road_user_along_the_same_path(seed):
    sc = scene(seed)
    assert time_warp(sc, 1.0).sdv.xy == pytest.approx(sc.sdv.xy)
    k = 0.5
    w = time_warp(sc, k).validate()
    assert w.num_frames == sc.num_frames
    # frame 2j of the warped scene is frame j of the original, exactly
    j = np.arange(sc.num_frames // 2)
    assert w.sdv.xy[0, 2 * j] == pytest.approx(sc.sdv.xy[0, j])
    assert w.sdv.speed[0, 2 * j] == pytest.approx(k * sc.sdv.speed[0, j], abs=1e-9)
    both = w.agents.valid[:, 2 * j] & sc.agents.valid[:, j]
    assert np.allclose(w.agents.xy[:, 2 * j][both], sc.agents.xy[:, j][both])
    # the same order of events: a log without contacts stays without
    assert not estimated_contacts(log_run(w)).events
    with pytest.raises(ValueError):
        time_warp(sc, 1.5)


def test_tracker_noise_jitters_the_agents_at_its_level_and_never_the_sdv():
    sc = scene(2)
    cfg = RealismConfig(position_noise=0.05, heading_noise=0.01, dropout=0.5)
    noisy = tracker_noise(sc, np.random.default_rng(0), cfg).validate()
    assert np.array_equal(noisy.sdv.xy, sc.sdv.xy)
    assert np.array_equal(noisy.sdv.velocity, sc.sdv.velocity)
    both = noisy.agents.valid & sc.agents.valid
    err = np.linalg.norm(noisy.agents.xy - sc.agents.xy, axis=-1)[both]
    assert 0 < err.mean() < 3 * cfg.position_noise
    # tracks only ever lose frames (start late, end early), a fraction of them
    assert not (noisy.agents.valid & ~sc.agents.valid).any()
    lost = (sc.agents.valid & ~noisy.agents.valid).any(axis=1)
    assert 0 < lost.mean() < 0.8
    # standing agents still stand: no phantom speed from the jitter
    standing = sc.agents.speed < 0.3
    assert noisy.agents.speed[standing & noisy.agents.valid].max() < 0.5


@pytest.mark.parametrize("seed", [0, 4, 7])
def test_clutter_stands_off_every_road_users_path(seed):
    sc = scene(seed)
    rng = np.random.default_rng(seed)
    cl = clutter(sc, rng, RealismConfig(clutter_max=60)).validate()
    n0 = sc.agents.num_objects
    new = cl.agents.select(np.arange(n0, cl.agents.num_objects))
    assert new.num_objects > 0
    assert set(new.kind.tolist()) & {AgentKind.STATIC, AgentKind.UNKNOWN}
    assert np.all(new.speed == 0) and new.valid.all()
    assert np.array_equal(cl.agents.xy[:n0], sc.agents.xy)
    # shapely as the oracle: no added object overlaps the SDV or any agent at any frame
    added = [_box(*b) for b in new.boxes()[:, 0]]
    for tr in (sc.sdv, sc.agents):
        boxes = tr.boxes()
        for i in range(tr.num_objects):
            for f in np.flatnonzero(tr.valid[i])[::5]:
                p = _box(*boxes[i, f])
                assert not any(p.intersects(a) for a in added), (i, f)
    assert not estimated_contacts(log_run(cl)).events


def test_realistic_is_a_pure_function_of_its_generator():
    sc = scene(1)
    a = realistic(sc, np.random.default_rng(5), RealismConfig())
    b = realistic(sc, np.random.default_rng(5), RealismConfig())
    assert np.array_equal(a.agents.xy, b.agents.xy) and np.array_equal(a.sdv.xy, b.sdv.xy)
    assert np.array_equal(sc.agents.xy, scene(1).agents.xy)  # the input is untouched


BYSTANDERS = RealismConfig(
    warp_probability=0.0, noise_probability=0.0, clutter_probability=0.0, bystander_probability=1.0
)


def _added(before, after):
    n0 = before.agents.num_objects
    assert np.array_equal(after.agents.xy[:n0], before.agents.xy)
    assert np.array_equal(after.sdv.xy, before.sdv.xy)
    return after.agents.select(np.arange(n0, after.agents.num_objects))


@pytest.mark.parametrize("seed", [0, 4, 5])
def test_bystanders_stand_beside_the_sdvs_path_and_in_no_road_users_way(seed):
    sc = scene(seed)
    cfg = BYSTANDERS
    by = bystanders(sc, np.random.default_rng(seed), cfg).validate()
    new = _added(sc, by)
    assert new.num_objects > 0 and (new.kind == AgentKind.PEDESTRIAN).all() and new.valid.all()
    assert len(set(by.agents.ids.tolist())) == by.agents.num_objects
    # beside the SDV's route: within the offsets of its centreline (and their sway), at
    # every frame
    from shapely.geometry import LineString, Point

    route = LineString(sc.route)
    lo, hi = cfg.bystander_offset
    for i in range(new.num_objects):
        d = [route.distance(Point(*p)) for p in new.xy[i, ::10]]
        assert lo - 0.5 < min(d) and max(d) < hi + 2.0, d
    # shapely as the oracle: every added box, where it is at a frame, keeps the gap to every
    # road user's box (the SDV's log included) at every frame
    frames = range(0, sc.num_frames, 5)
    added = [[_box(*new.boxes()[i, f]) for f in frames] for i in range(new.num_objects)]
    for tr in (sc.sdv, sc.agents):
        boxes = tr.boxes()
        for j in range(tr.num_objects):
            logged = [_box(*boxes[j, f]) for f in np.flatnonzero(tr.valid[j])[::2]]
            for a in added:
                gap = min(p.distance(q) for p in logged for q in a)
                assert gap >= cfg.bystander_gap - 1e-6, (j, gap)
    assert not estimated_contacts(log_run(by)).events


def test_bystanders_sway_where_they_stand_as_the_real_samples_pedestrians_do():
    """The real samples' standing pedestrians move 0.03-0.16 m about where they stand at
    0.03-0.11 m/s (median per scene); the bystanders' velocities are their positions'
    derivative, not noise of their own."""
    sway, speed = [], []
    for seed in range(8):
        sc = scene(seed)
        new = _added(sc, bystanders(sc, np.random.default_rng(seed), BYSTANDERS))
        if not new.num_objects:
            continue
        assert new.velocity == pytest.approx(np.gradient(new.xy, sc.dt, axis=1), abs=1e-9)
        sway.append(np.median(new.xy.std(axis=1).max(-1)))
        speed.append(np.median(new.speed))
    assert len(sway) >= 6
    assert 0.03 <= np.median(sway) <= 0.16 and 0.02 <= np.median(speed) <= 0.12
    assert max(speed) < 0.5  # standing, never walking


def test_realistic_draws_bystanders_only_where_asked():
    sc = scene(2)
    plain = RealismConfig()
    assert plain.bystander_probability == 0.0  # --realism draws what it drew before them
    a = realistic(sc, np.random.default_rng(3), plain)
    b = realistic(sc, np.random.default_rng(3), plain)
    assert np.array_equal(a.agents.xy, b.agents.xy)
    only = _added(sc, realistic(sc, np.random.default_rng(3), BYSTANDERS))
    assert only.num_objects and (only.kind == AgentKind.PEDESTRIAN).all()
    for bad in ({"bystander_probability": 1.5}, {"bystander_offset": (3.0, 2.0)},
                {"clutter_probability": -0.1}):  # fmt: skip
        with pytest.raises(ValueError):
            RealismConfig(**bad)
