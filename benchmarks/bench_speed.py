"""Inference speed: the ONNX Runtime backend and the policies stepped together, beside the
torch path, every pair measured in this one run on this machine (#24's targets):

- one frame of the shipped planner (features, network, kinematic decoder, MinCostCC)
  <= 3 ms; the `paper` config's frame >= 2x faster than torch's;
- a 20 s scene closed loop <= 0.5 s;
- `spn-viz eval` 100 scenes x 2 policies `--jobs 2` <= 90 s;
- `spn-viz record --scenes` 100 scenes `--jobs 2` <= 90 s;
- the debugger's what-if re-prediction and Run on a 24 s scene.

Every figure with 2 threads (as the CLI runs). With `--old-tree PATH` (a checkout of the
code before this change, e.g. `git worktree add /tmp/old 21774c4`) the eval and record
commands are also timed with that code, today's path as the issue measured it.

    python benchmarks/bench_speed.py [--scenes 100] [--old-tree /tmp/old] [--skip-cli]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time

import torch

from core.features import FeatureConfig
from core.model import SafePathNet, get_config
from core.planner import Planner
from core.sim import simulate
from core.synth import generate


def interleaved(fns: dict, n: int = 40) -> dict[str, float]:
    """Median ms of each callable, the runs interleaved so that machine load hits all."""
    for f in fns.values():
        f()
    ts = {k: [] for k in fns}
    for _ in range(n):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            ts[k].append((time.perf_counter() - t) * 1e3)
    return {k: sorted(v)[len(v) // 2] for k, v in ts.items()}


def frames(torch_p: Planner, onnx_p: Planner) -> None:
    scene = generate(33, "curved_road")  # 80 agents
    f = 120
    ms = interleaved(
        {
            "torch": lambda: torch_p.plan(scene, f),
            "onnx": lambda: onnx_p.plan(scene, f),
        }
    )
    print(
        f"speed: shipped planner, one frame (features, network, decoder, MinCostCC), "
        f"{len(onnx_p.plan(scene, f).agent_ids)} agents: onnx {ms['onnx']:.2f} ms, torch "
        f"{ms['torch']:.2f} ms ({ms['torch'] / ms['onnx']:.1f}x); target <= 3 ms: "
        f"{'PASS' if ms['onnx'] <= 3 else 'FAIL'}"
    )
    wide = FeatureConfig(max_agents=50, max_map=150, agent_radius=500.0, map_radius=500.0)
    torch.manual_seed(0)
    net = SafePathNet(get_config("paper"))
    pt = Planner(net, features=wide, policy="mincost", backend="torch")
    t0 = time.perf_counter()
    po = Planner(net, features=wide, policy="mincost", backend="onnx")
    made = time.perf_counter() - t0
    ms = interleaved({"torch": lambda: pt.plan(scene, f), "onnx": lambda: po.plan(scene, f)}, 20)
    ratio = ms["torch"] / ms["onnx"]
    print(
        f"speed: paper config (5.7 M parameters), one frame: onnx {ms['onnx']:.1f} ms, torch "
        f"{ms['torch']:.1f} ms: {ratio:.1f}x; target >= 2x: {'PASS' if ratio >= 2 else 'FAIL'} "
        f"(its export and check: {made:.0f} s, once per set of weights)"
    )


def closed_loop(torch_p: Planner, onnx_p: Planner) -> None:
    scene = generate(200_006)  # stop-and-go, 20+ s
    for p in (torch_p, onnx_p):
        simulate(scene, p, "closed_loop", start=10, end=20)
    dt = {}
    for _ in range(2):
        for name, p in (("torch", torch_p), ("onnx", onnx_p)):
            t0 = time.perf_counter()
            run = simulate(scene, p, "closed_loop")
            dt[name] = min(dt.get(name, 1e9), time.perf_counter() - t0)
    secs = (len(run.frames) - 1) * scene.dt
    print(
        f"speed: {scene.id}, {len(run.frames)} frames ({secs:.1f} s) closed loop, MinCostCC: "
        f"onnx {dt['onnx']:.2f} s, torch {dt['torch']:.2f} s ({dt['torch'] / dt['onnx']:.1f}x); "
        f"target <= 0.5 s: {'PASS' if dt['onnx'] <= 0.5 else 'FAIL'}"
    )


def debugger(onnx_p: Planner, torch_p: Planner) -> None:
    """What the debugger does on a what-if drag (re-predict one frame of an edited scene)
    and on Run (a whole closed loop of a 24 s scene)."""
    from core.sources import load_scene

    scene = load_scene("synth:7")  # 25 s
    f = 100
    moved = scene.agents.xy.copy()
    moved[0, f] += 3.0
    edited = scene.replace(agents=dataclasses.replace(scene.agents, xy=moved))
    ms = interleaved(
        {"torch": lambda: torch_p.plan(edited, f), "onnx": lambda: onnx_p.plan(edited, f)}, 20
    )
    print(
        f"speed: debugger what-if re-prediction (one frame of an edited scene): onnx "
        f"{ms['onnx']:.1f} ms, torch {ms['torch']:.1f} ms"
    )
    dt = {}
    for name, p in (("torch", torch_p), ("onnx", onnx_p)):
        t0 = time.perf_counter()
        run = simulate(scene, p, "closed_loop")
        dt[name] = time.perf_counter() - t0
    print(
        f"speed: debugger Run, {scene.id} ({(len(run.frames) - 1) * scene.dt:.1f} s closed "
        f"loop): onnx {dt['onnx']:.2f} s, torch {dt['torch']:.2f} s"
    )


def cli(args, backend: str | None, tree: str | None, what: str) -> float:
    """Seconds for `spn-viz eval` or `record --scenes` on the benchmark's scenes."""
    scenes = f"synth:300000..{300000 + args.scenes}"
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree
    if backend:
        env["SPN_VIZ_BACKEND"] = backend
    cmd = [sys.executable, "-m", "spn_viz.cli"]
    with tempfile.TemporaryDirectory() as d:
        if what == "eval":
            cmd += ["eval", "--scenes", scenes, "--policies", "mincost,mincostcc", "--jobs", "2"]
            cmd += ["--json", os.path.join(d, "eval.json")]
        else:
            cmd += ["record", "--scenes", scenes, "--policy", "mincostcc", "--jobs", "2"]
            cmd += ["--out-dir", os.path.join(d, "rec")]
        t0 = time.perf_counter()
        subprocess.run(
            cmd, check=True, env=env, cwd=tree or None, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--old-tree", default=None, help="a checkout of the code before")
    ap.add_argument("--skip-cli", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch_p = Planner.from_pretrained("mincostcc", backend="torch")
    onnx_p = Planner.from_pretrained("mincostcc", backend="onnx")
    frames(torch_p, onnx_p)
    closed_loop(torch_p, onnx_p)
    debugger(onnx_p, torch_p)
    if args.skip_cli:
        return
    n = args.scenes
    for what, target in (("eval", 90), ("record", 90)):
        new = cli(args, None, None, what)
        tor = cli(args, "torch", None, what)
        line = (
            f"speed: spn-viz {what} {n} scenes{' x 2 policies' if what == 'eval' else ''}, "
            f"--jobs 2: {new:.0f} s (auto: onnx, policies in lockstep), {tor:.0f} s with "
            f"--backend torch"
        )
        if args.old_tree:
            old = cli(args, None, args.old_tree, what)
            line += f", {old:.0f} s with the code before ({old / new:.1f}x)"
        print(f"{line}; target <= {target} s: {'PASS' if new <= target else 'FAIL'}")


if __name__ == "__main__":
    main()
