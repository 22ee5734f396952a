"""SAT box overlap against shapely, the independent oracle."""

import numpy as np
import shapely
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.collision import box_corners, boxes_overlap, first_collision

coord = st.floats(-6, 6, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
side = st.floats(0.05, 6, allow_nan=False)
box = st.tuples(coord, coord, angle, side, side)


def _shapely(a, b):
    pa = shapely.polygons(box_corners(a))
    pb = shapely.polygons(box_corners(b))
    return shapely.intersects(pa, pb)


def _margin(a, b):
    """Distance from the decision boundary of SAT, to skip numerically touching pairs."""
    pa = shapely.polygons(box_corners(a))
    pb = shapely.polygons(box_corners(b))
    d = shapely.distance(pa, pb)
    inter = shapely.area(shapely.intersection(pa, pb))
    return np.maximum(d, inter)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.large_base_example])
@given(st.lists(st.tuples(box, box), min_size=40, max_size=40))
def test_agrees_with_shapely_on_random_pairs(pairs):
    """500 examples x 40 pairs = 20,000 random pairs (rotated, nested, disjoint, near)."""
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    ours = boxes_overlap(a, b)
    ref = _shapely(a, b)
    clear = _margin(a, b) > 1e-9
    assert (ours[clear] == ref[clear]).all()


@st.composite
def nested_or_touching(draw):
    """A box and a second one inside it, or placed edge to edge along one of its axes."""
    a = np.array(draw(box))
    u = draw(st.floats(-0.45, 0.45))
    if draw(st.booleans()):  # nested: a smaller, arbitrarily rotated box well inside
        r = min(a[3], a[4]) / 4
        c, s_ = np.cos(a[2]), np.sin(a[2])
        off = np.array([c, s_]) * u * (a[3] / 2 - r) * 0.9
        return a, np.array([a[0] + off[0], a[1] + off[1], draw(angle), r, r]), True
    else:  # touching: same yaw, shifted by the sum of half-lengths along its axis
        lb = draw(side)
        c, s_ = np.cos(a[2]), np.sin(a[2])
        d = (a[3] + lb) / 2
        n = np.array([-s_, c]) * u * a[4]
        return a, np.array([a[0] + c * d + n[0], a[1] + s_ * d + n[1], a[2], lb, draw(side)]), False


@settings(max_examples=500, deadline=None)
@given(nested_or_touching())
def test_nested_boxes_overlap_and_touching_boxes_agree(pair):
    a, b, nested = pair
    ours = bool(boxes_overlap(a, b))
    if nested:
        assert ours and _shapely(a, b)
    else:  # touching within rounding: SAT says overlap, or the gap is at rounding level
        pa, pb = shapely.polygons(box_corners(a)), shapely.polygons(box_corners(b))
        assert ours or shapely.distance(pa, pb) < 1e-9


def test_nested_and_touching_and_disjoint():
    big = np.array([0, 0, 0.3, 10, 8])
    small = np.array([0.5, 0.2, 1.0, 1, 1])
    assert boxes_overlap(big, small) and boxes_overlap(small, big)
    a = np.array([0, 0, 0, 2, 2])
    touch = np.array([2, 0, 0, 2, 2])  # shares the edge x = 1
    assert boxes_overlap(a, touch) and _shapely(a, touch)
    far = np.array([2.001, 0, 0, 2, 2])
    assert not boxes_overlap(a, far) and not _shapely(a, far)
    # corner-to-corner diagonal, no overlap although the circles overlap
    diag = np.array([2.2, 2.2, np.pi / 4, 2, 2])
    assert boxes_overlap(a, diag) == _shapely(a, diag)


def test_broadcasting_and_torch():
    rng = np.random.default_rng(0)
    a = np.concatenate(
        [
            rng.uniform(-5, 5, (7, 1, 2)),
            rng.uniform(-3, 3, (7, 1, 1)),
            rng.uniform(0.5, 4, (7, 1, 2)),
        ],
        -1,
    )
    b = np.concatenate(
        [
            rng.uniform(-5, 5, (1, 9, 2)),
            rng.uniform(-3, 3, (1, 9, 1)),
            rng.uniform(0.5, 4, (1, 9, 2)),
        ],
        -1,
    )
    out = boxes_overlap(a, b)
    assert out.shape == (7, 9)
    ref = _shapely(
        np.broadcast_to(a, (7, 9, 5)).reshape(-1, 5), np.broadcast_to(b, (7, 9, 5)).reshape(-1, 5)
    )
    assert (out.reshape(-1) == ref).all()
    assert (boxes_overlap(torch.tensor(a), torch.tensor(b)).numpy() == out).all()


def test_first_collision_brute_force():
    rng = np.random.default_rng(1)
    n, t, a = 6, 20, 8
    plans = np.concatenate(
        [
            np.cumsum(rng.uniform(-1, 1, (n, t, 2)), 1),
            rng.uniform(-3, 3, (n, t, 1)),
            np.full((n, t, 1), 4.0),
            np.full((n, t, 1), 2.0),
        ],
        -1,
    )
    agents = np.concatenate(
        [rng.uniform(-6, 6, (a, t, 2)), rng.uniform(-3, 3, (a, t, 1)), np.full((a, t, 2), 2.0)], -1
    )
    valid = rng.uniform(size=(a, t)) < 0.7
    step, agent = first_collision(plans, agents, valid)
    for i in range(n):
        want_s, want_a = t, -1
        for k in range(t):
            hits = [j for j in range(a) if valid[j, k] and _shapely(plans[i, k], agents[j, k])]
            if hits:
                want_s, want_a = k, hits[0]
                break
        assert (step[i], agent[i]) == (want_s, want_a)
    ts, ta = first_collision(torch.tensor(plans), torch.tensor(agents), torch.tensor(valid))
    assert (ts.numpy() == step).all() and (ta.numpy() == agent).all()
    s0, a0 = first_collision(plans, agents[:0], valid[:0])
    assert (s0 == t).all() and (a0 == -1).all()
