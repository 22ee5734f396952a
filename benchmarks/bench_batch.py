"""What stepping K scenes together would buy (#24's "scenes stepped together"), measured
before building it: the network's forward per frame at batch K = 1, 2, 4, 8, the K frames
drawn from K different scenes (each batch padded to its largest agent and map counts, as a
lockstep of K scenes would be), ONNX Runtime and torch, 1 and 2 threads, interleaved.

A worker of `spn-viz eval --jobs 2` runs one thread; stepping its scenes together pays
only where the per-frame forward at K > 1 is below the one at K = 1 by more than the
padding and the bookkeeping cost.

    python benchmarks/bench_batch.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from core.backend import onnx_heads
from core.checkpoint import PRETRAINED, load_model
from core.features import FeatureConfig, collate, featurize
from core.synth import generate

KS = (1, 2, 4, 8)


def main() -> None:
    model, meta = load_model(PRETRAINED)
    cfg = FeatureConfig(**meta.get("features", {}))
    feats = []
    for seed in range(940_000, 940_016):  # every family twice
        sc = generate(seed)
        feats.append(featurize(sc, 60, cfg))
    for threads in (1, 2):
        torch.set_num_threads(threads)
        ort = onnx_heads(model, cfg, threads=threads)
        batches = {k: [collate(feats[i : i + k]) for i in range(0, 16, k)] for k in KS}
        fns = {
            (name, k): (lambda b=b, h=h: [h(x) for x in b])
            for k, b in batches.items()
            for name, h in (("onnx", ort), ("torch", model.heads))
        }
        with torch.no_grad():
            for f in fns.values():
                f()
            ts = {key: [] for key in fns}
            for _ in range(15):
                for key, f in fns.items():
                    t = time.perf_counter()
                    f()
                    ts[key].append((time.perf_counter() - t) * 1e3 / 16)  # per frame
        med = {key: float(np.median(v)) for key, v in ts.items()}
        for name in ("onnx", "torch"):
            row = "  ".join(f"K={k}: {med[(name, k)]:5.2f} ms" for k in KS)
            gain = med[(name, 1)] / min(med[(name, k)] for k in KS[1:])
            print(
                f"{threads} thread(s), {name:5s} forward per frame  {row}  (best K>1: {gain:.2f}x K=1)"
            )


if __name__ == "__main__":
    main()
