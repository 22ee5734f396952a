"""Training runs end to end: deterministic for a seed, resumable, and under DDP (gloo)."""

import os
import subprocess
import sys

import numpy as np
import torch

from core.checkpoint import load_model, read_checkpoint
from core.features import FeatureConfig
from core.training import TrainConfig, perturbed_sample, train
from tests.conftest import scene

TINY = dict(
    seeds=(0, 2),
    val_seeds=(100_000, 100_001),
    epochs=1,
    batch_size=32,
    frame_stride=10,
    features=FeatureConfig(max_agents=16, max_map=48),
)


def _weights(path):
    tensors, _ = read_checkpoint(path)
    return tensors


def test_training_is_deterministic_and_resumable(tmp_path):
    train(TrainConfig(**TINY), tmp_path / "a", log=lambda *_: None)
    train(TrainConfig(**TINY), tmp_path / "b", log=lambda *_: None)
    wa, wb = (
        _weights(tmp_path / "a" / "last.safetensors"),
        _weights(tmp_path / "b" / "last.safetensors"),
    )
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # resuming for a second epoch continues from the first
    two = dict(TINY, epochs=2)
    train(TrainConfig(**two), tmp_path / "a", log=lambda *_: None)
    model, meta = load_model(tmp_path / "a" / "last.safetensors")
    assert meta["epoch"] == 2 and len(meta["history"]) == 2
    assert meta["trained_on"] == "synth:0..2"
    assert not all(torch.equal(wa[k], model.state_dict()[k]) for k in wa)


def test_perturbed_target_rejoins_the_log():
    s = scene(2)
    cfg = TrainConfig()
    rng = np.random.default_rng(0)
    from core.features import map_pieces, targets

    pieces = map_pieces(s, cfg.features)
    f, t = perturbed_sample(s, 50, cfg.features, pieces, cfg.perturb, rng)
    # starts at the perturbed pose (the origin of its frame) ...
    assert np.linalg.norm(t.sdv[0, :2]) < 0.5 + s.sdv.speed[0, 50] * 0.1
    # ... and from step 20 on it is the log, seen from the perturbed frame
    log = targets(s, 50, f)
    np.testing.assert_allclose(t.sdv[20:], log.sdv[20:], atol=1e-5)
    assert np.abs(np.diff(t.sdv[:, :2], axis=0)).max() < 3.0  # no jump


def test_ddp_two_processes_gloo(tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29533",
        "-m",
        "spn_viz.cli",
        "train",
        "--scenes",
        "synth:0..2",
        "--val-scenes",
        "synth:100000..100001",
        "--epochs",
        "1",
        "--batch-size",
        "16",
        "--out",
        str(out),
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    model, meta = load_model(out / "last.safetensors")
    assert meta["epoch"] == 1 and meta["world_size"] == 2
