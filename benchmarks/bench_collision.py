"""SAT collision check: N = 10 plans x T = 45 steps x A = 50 agents (22,500 box pairs), ours
against shapely.intersects over vectorised polygon arrays of the same pairs, in one run.

    python benchmarks/bench_collision.py
"""

from __future__ import annotations

import numpy as np
import shapely
from timing import median_ms

from core.collision import box_corners, boxes_overlap, first_collision


def main() -> None:
    rng = np.random.default_rng(0)
    n, t, a = 10, 45, 50
    plans = np.zeros((n, t, 5))
    plans[..., 0] = np.linspace(0, 40, t)[None] + rng.normal(0, 1, (n, 1))
    plans[..., 1] = rng.normal(0, 2, (n, 1)) * np.linspace(0, 1, t)[None]
    plans[..., 3:] = (4.9, 2.0)
    agents = np.zeros((a, t, 5))
    # a busy street: agents spread over the 50 m the plans cover, moving
    agents[..., 0] = rng.uniform(-10, 50, (a, 1)) + np.linspace(0, 1, t)[None] * rng.uniform(
        -20, 20, (a, 1)
    )
    agents[..., 1] = rng.uniform(-12, 12, (a, 1))
    agents[..., 2] = rng.uniform(-np.pi, np.pi, (a, 1))
    agents[..., 3:] = (4.5, 1.9)
    valid = np.ones((a, t), bool)
    ours = median_ms(lambda: first_collision(plans, agents, valid), 200)
    pa = np.broadcast_to(plans[:, None], (n, a, t, 5)).reshape(-1, 5)
    pb = np.broadcast_to(agents[None], (n, a, t, 5)).reshape(-1, 5)
    polys_a = shapely.polygons(box_corners(pa))
    polys_b = shapely.polygons(box_corners(pb))
    prebuilt = median_ms(lambda: shapely.intersects(polys_a, polys_b), 20)

    def from_boxes():  # like for like: both start from (x, y, yaw, length, width) arrays
        shapely.intersects(shapely.polygons(box_corners(pa)), shapely.polygons(box_corners(pb)))

    built = median_ms(from_boxes, 10)
    assert (boxes_overlap(pa, pb) == shapely.intersects(polys_a, polys_b)).all()
    near = int(boxes_overlap(pa, pb).sum())
    print(
        f"collision: {n * t * a} box pairs ({near} overlapping): first_collision {ours:.2f} ms "
        f"(target <= 1.5 ms: {'PASS' if ours <= 1.5 else 'FAIL'})"
    )
    print(
        f"  shapely.intersects from the same box arrays {built:.1f} ms: {built / ours:.0f}x "
        f"(target >= 30x: {'PASS' if built / ours >= 30 else 'FAIL'}); on prebuilt polygons alone "
        f"{prebuilt:.2f} ms ({prebuilt / ours:.1f}x)"
    )


if __name__ == "__main__":
    main()
