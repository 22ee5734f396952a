"""Domain randomisation toward real logs (`core.augment`): each transform keeps the log a
valid, collision-free drive, never touches what the SDV is trained to imitate but by the
time warp, and moves the statistics it is for toward the real samples'."""

import numpy as np
import pytest
from shapely.geometry import Polygon

from core.augment import RealismConfig, clutter, realistic, time_warp, tracker_noise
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
