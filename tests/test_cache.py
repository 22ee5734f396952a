"""The caches that outlive a tab stay within their bounds (entries and bytes), keep the
newest entry, and evict the least recently used first."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spn_viz.cache import BoundedCache, nbytes


def test_nbytes_counts_each_array_once_through_containers():
    @dataclasses.dataclass(frozen=True)
    class Box:
        a: np.ndarray
        b: list

    x = np.zeros(1000, np.float64)  # 8,000 bytes
    box = Box(x, [x, {"y": np.zeros(10, np.uint8)}, (x, 3, "text")])
    assert nbytes(box) == 8000 + 10
    assert nbytes([box, box]) == 8010
    assert nbytes("nothing") == 0


def test_least_recently_used_goes_first_within_the_entry_bound():
    c = BoundedCache(3, 10**9)
    for k in "abc":
        c.put(k, np.zeros(1))
    assert c.get("a") is not None  # a is now the most recent
    c.put("d", np.zeros(1))
    assert "b" not in c and all(k in c for k in "acd") and len(c) == 3
    assert c.evictions == 1


def test_the_byte_budget_holds_and_the_newest_entry_is_always_kept():
    c = BoundedCache(100, 1000)
    for k in range(10):
        c.put(k, np.zeros(40, np.float64))  # 320 bytes each
        assert c.bytes <= 1000 and c.bytes == 320 * len(c)
    assert list(range(7, 10)) == [k for k in range(10) if k in c]
    big = np.zeros(500, np.float64)  # 4,000 bytes: over the budget alone, still kept
    assert c.put("big", big) is big and c.get("big") is big and len(c) == 1
    c.put("big", np.zeros(1, np.uint8))  # replacing an entry counts its new size only
    assert c.bytes == 1


def test_a_cache_holds_at_least_one_entry():
    with pytest.raises(ValueError):
        BoundedCache(0, 10)


def test_the_debuggers_run_and_scene_caches_stay_bounded_over_many_alphas_and_scenes():
    from core.planner import Planner
    from spn_viz.debugger import MAX_SCENES, SCENE_BYTES, Shared

    base = Planner.from_pretrained("mincost")
    planners = {}

    def planner_for(policy, label=None):
        return planners.setdefault(policy, base.with_policy(policy))

    shared = Shared({"a": "synth:1"}, planner_for)
    shared.runs = BoundedCache(3, 10**10)  # the bound under test, small enough to reach
    runs = [
        shared.run("synth:1", "closed_loop", f"mincostcc:{a}:0.1")
        for a in (0, 0.02, 0.05, 0.1, 0.5)
    ]
    assert len(shared.runs) == 3 and shared.runs.evictions == 2
    assert shared.run("synth:1", "closed_loop", "mincostcc:0.5:0.1") is runs[-1]  # a hit
    assert shared.cached_run("synth:1", "closed_loop", "mincostcc:0:0.1") is None  # evicted
    for seed in range(MAX_SCENES + 8):
        shared.scene(f"synth:{seed}")
    assert len(shared.scene_cache) == MAX_SCENES and shared.scene_cache.bytes <= SCENE_BYTES
    assert shared.scene("synth:39") is shared.scene("synth:39")
