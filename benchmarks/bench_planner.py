"""Planner speed on 2 CPU threads: one frame (features + network + decode) with the paper
config at 50 agents and 150 map elements (target <= 35 ms median), the shipped `small`
planner (<= 10 ms), and batched open-loop prediction of every frame of a 20 s scene (<= 2 s).

    python benchmarks/bench_planner.py
"""

from __future__ import annotations

import torch
from timing import median_ms

from core.features import FeatureConfig
from core.model import SafePathNet, get_config
from core.planner import Planner
from core.synth import generate


def main() -> None:
    torch.set_num_threads(2)
    scene = generate(33, "curved_road")  # 80 agents, a long road with parked cars
    frame = 120
    wide = FeatureConfig(max_agents=50, max_map=150, agent_radius=500.0, map_radius=500.0)
    paper = Planner(SafePathNet(get_config("paper")), features=wide, policy="mincost")
    f = paper.predict(scene, [frame])[0]
    n_agents = len(f.agent_ids)
    from core.features import featurize

    n_map = featurize(scene, frame, wide, paper._pieces(scene)).map.shape[0]
    t_paper = median_ms(lambda: paper.predict(scene, [frame]), 30, warmup=3)
    print(
        f"paper config ({n_agents} agents, {n_map} map elements), one frame: {t_paper:.1f} ms median; "
        f"target <= 35 ms: {'PASS' if t_paper <= 35 else 'FAIL'}"
    )
    small = Planner.from_pretrained(policy="mincost")
    t_small = median_ms(lambda: small.predict(scene, [frame]), 30, warmup=3)
    print(
        f"shipped small planner, one frame: {t_small:.1f} ms median; "
        f"target <= 10 ms: {'PASS' if t_small <= 10 else 'FAIL'}"
    )
    s20 = generate(6)  # a stop-and-go scene
    frames = list(range(s20.num_frames))
    t_all = median_ms(lambda: small.plan_frames(s20, frames), 3) / 1e3
    print(
        f"shipped planner, every frame of a {s20.duration_s:.1f} s scene ({len(frames)} frames, "
        f"batched, with MinCost): {t_all:.2f} s; target <= 2 s: {'PASS' if t_all <= 2 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
