"""Training: samples from synthetic scenes, SafetyNet-style perturbations, Adam with a
cosine schedule, validation minADE, safetensors checkpoints, resumable, optional DDP."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from core.checkpoint import (
    load_optimizer_state,
    read_checkpoint,
    save_checkpoint,
    write_side_json,
)
from core.features import (
    FeatureConfig,
    Features,
    Targets,
    collate,
    featurize,
    map_pieces,
    sdv_state_at,
    targets,
)
from core.geometry import wrap_angle
from core.loss import LossConfig, safepathnet_loss
from core.model import SafePathNet, get_config
from core.scene import Scene


@dataclass(frozen=True)
class PerturbConfig:
    """SafetyNet-style perturbation of the SDV's current state (applied to a fraction of
    samples): pose, speed and acceleration; the target rejoins the log smoothly."""

    probability: float = 0.5  # of a pose and speed perturbation
    lateral: float = 1.0  # m, max lateral offset
    longitudinal: float = 1.0  # m
    heading: float = 0.15  # rad
    speed: float = 0.2  # fraction
    # every sample's current acceleration gets noise of this standard deviation (m/s^2):
    # else the current acceleration alone predicts the next seconds (a copycat shortcut),
    # and closed loop the plans keep whatever acceleration they start with
    accel: float = 2.0
    reconnect_steps: int = 20  # the target rejoins the log over this many steps (2 s)


@dataclass(frozen=True)
class TrainConfig:
    seeds: tuple[int, int] = (0, 800)  # synth seeds [lo, hi)
    val_seeds: tuple[int, int] = (100_000, 100_040)
    config: str = "small"
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    frame_stride: int = 5
    seed: int = 0
    init: str | None = None  # start from these weights (fine-tuning), with a fresh optimizer
    perturb: PerturbConfig | None = field(default_factory=PerturbConfig)
    features: FeatureConfig = field(
        default_factory=lambda: FeatureConfig(max_agents=32, max_map=96)
    )
    loss: LossConfig = field(default_factory=LossConfig)


def sample_frames(scene: Scene, stride: int, history: int = 10) -> list[int]:
    """Frames with a full second of history and 45 steps of future, every `stride`."""
    return list(range(history, scene.num_frames - 45, stride))


def perturbed_sample(
    scene: Scene,
    frame: int,
    fcfg: FeatureConfig,
    pieces,
    pcfg: PerturbConfig,
    rng: np.random.Generator,
    pose: bool = True,
) -> tuple[Features, Targets]:
    """Features with the SDV's current acceleration (and, with `pose`, its pose and speed)
    perturbed, and a target rejoining the log smoothly."""
    now = sdv_state_at(scene, frame)
    pert = now.copy()
    if pose:
        c, s = np.cos(now[2]), np.sin(now[2])
        dl, dlat = rng.uniform(-1, 1) * pcfg.longitudinal, rng.uniform(-1, 1) * pcfg.lateral
        pert[0] += c * dl - s * dlat
        pert[1] += s * dl + c * dlat
        pert[2] = wrap_angle(now[2] + rng.uniform(-1, 1) * pcfg.heading)
        pert[3] = max(0.0, now[3] * (1 + rng.uniform(-1, 1) * pcfg.speed))
    pert[4] = float(np.clip(now[4] + rng.normal(0.0, pcfg.accel), -6.0, 3.0))
    f = featurize(scene, frame, fcfg, pieces, sdv_now=pert)
    t = targets(scene, frame, f)
    # the logged current pose seen from the perturbed one: where the log "is" at step 0
    from core.features import to_frame

    log0 = np.array([*to_frame(now[:2], pert[:3]), wrap_angle(now[2] - pert[2])], np.float32)
    k = np.arange(1, t.sdv.shape[0] + 1) / pcfg.reconnect_steps
    w = np.clip(1 - k, 0, 1)
    w = (w * w * (3 - 2 * w))[:, None].astype(np.float32)  # smoothstep 1 -> 0
    sdv = t.sdv - w * log0[None]
    return f, Targets(sdv=sdv, sdv_mask=t.sdv_mask, agents=t.agents, agents_mask=t.agents_mask)


def build_samples(seeds: range, cfg: TrainConfig, rng: np.random.Generator | None, progress=None):
    from core.synth import generate

    out: list[tuple[Features, Targets]] = []
    for seed in seeds:
        scene = generate(seed)
        pieces = map_pieces(scene, cfg.features)
        for fr in sample_frames(scene, cfg.frame_stride):
            if rng is not None and cfg.perturb is not None:
                pose = bool(rng.uniform() < cfg.perturb.probability)
                out.append(
                    perturbed_sample(scene, fr, cfg.features, pieces, cfg.perturb, rng, pose)
                )
            else:
                f = featurize(scene, fr, cfg.features, pieces)
                out.append((f, targets(scene, fr, f)))
        if progress is not None:
            progress.update(1)
    return out


@torch.no_grad()
def evaluate(
    model: SafePathNet, samples, batch_size: int = 128, horizon: int = 30
) -> dict[str, float]:
    """minADE@3s (and the most probable plan's ADE, and constant velocity's) over `samples`."""
    model.eval()
    sd_min, sd_top, sd_cv, ag_min, ag_cv, n_s, n_a = 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0
    spread, n_fast = 0.0, 0
    for i in range(0, len(samples), batch_size):
        chunk = samples[i : i + batch_size]
        batch = collate([f for f, _ in chunk], [t for _, t in chunk])
        out = model(batch)
        gt = batch["sdv_target"][:, :horizon, :2]
        d = (out["plans"][:, :, :horizon, :2] - gt[:, None]).norm(dim=-1).mean(-1)  # (B, N)
        sd_min += d.min(1).values.sum().item()
        sd_top += d.gather(1, out["plan_logits"].argmax(1, keepdim=True)).sum().item()
        v = batch["sdv_state"][:, 3]
        tt = torch.arange(1, horizon + 1) * 0.1
        cv = torch.stack([v[:, None] * tt, torch.zeros_like(v[:, None] * tt)], -1)
        sd_cv += (cv - gt).norm(dim=-1).mean(-1).sum().item()
        n_s += len(chunk)
        fast = v > 5.0  # plan diversity: mean pairwise distance of the plans' end points
        if fast.any():
            end = out["plans"][fast][:, :, -1, :2]  # (F, N, 2)
            pd = (end[:, :, None] - end[:, None]).norm(dim=-1)
            n = end.shape[1]
            spread += (pd.sum((1, 2)) / max(n * (n - 1), 1)).sum().item()
            n_fast += int(fast.sum())
        tm = batch["agent_target_mask"][..., :horizon]
        full = tm.all(-1) & batch["agent_valid"]  # agents observed over the whole 3 s
        if full.any():
            ga = batch["agent_target"][..., :horizon, :2]
            da = (
                (out["agents"][..., :horizon, :2] - ga[:, :, None]).norm(dim=-1).mean(-1)
            )  # (B, A, M)
            ag_min += da.min(-1).values[full].sum().item()
            cur = batch["agents"][:, :, 0]
            from core.features import XY_SCALE

            p0 = cur[..., :2] / XY_SCALE
            p1 = batch["agents"][:, :, 1, :2] / XY_SCALE
            ok1 = batch["agents_mask"][:, :, 1]
            vel = torch.where(ok1[..., None], (p0 - p1) / 0.1, torch.zeros_like(p0))
            cva = p0[:, :, None] + vel[:, :, None] * tt[None, None, :, None]
            ag_cv += (cva - ga).norm(dim=-1).mean(-1)[full].sum().item()
            n_a += int(full.sum())
    model.train()
    return {
        "sdv_min_ade_3s": sd_min / max(n_s, 1),
        "sdv_top_ade_3s": sd_top / max(n_s, 1),
        "sdv_cv_ade_3s": sd_cv / max(n_s, 1),
        "agent_min_ade_3s": ag_min / max(n_a, 1),
        "agent_cv_ade_3s": ag_cv / max(n_a, 1),
        "sdv_endpoint_spread_m": spread / max(n_fast, 1),
        "samples": n_s,
        "agents": n_a,
    }


def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = True, log=print) -> dict:
    """Train and write `out_dir`/last.safetensors every epoch: weights, metadata and the
    optimizer's state in one file renamed into place (so a kill never leaves them out of
    step), plus a .json copy of the metadata."""
    from tqdm import tqdm

    ddp = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank, world = 0, 1
    if ddp:
        import torch.distributed as dist

        dist.init_process_group("gloo" if not torch.cuda.is_available() else "nccl")
        rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device(
        f"cuda:{rank % torch.cuda.device_count()}" if torch.cuda.is_available() else "cpu"
    )
    out = Path(out_dir)
    torch.manual_seed(cfg.seed)
    model = SafePathNet(get_config(cfg.config)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start_epoch, history = 0, []
    if cfg.init is not None:
        from core.checkpoint import load_model

        init_model, _ = load_model(cfg.init, model.cfg)
        model.load_state_dict(init_model.state_dict())
        log(f"initialised from {cfg.init}")
    last = out / "last.safetensors"
    if resume and last.exists():
        from core.checkpoint import load_model

        resumed, meta = load_model(last, model.cfg)  # checked against the config
        model.load_state_dict(resumed.state_dict())
        load_optimizer_state(last, opt, read_checkpoint(last)[0], meta)
        start_epoch, history = meta["epoch"], meta.get("history", [])
        side = last.with_suffix(".json")
        try:
            lagging = json.loads(side.read_text()).get("epoch") != start_epoch
        except (OSError, ValueError, AttributeError):
            lagging = True
        if lagging:  # a kill between the two renames: the weights' metadata is the truth
            write_side_json(last, meta)
            log(f"{side}: rewritten from {last} (it lagged behind the weights)")
        log(f"resumed from {last} at epoch {start_epoch}")
    t0 = time.time()
    lo, hi = cfg.seeds
    bar = tqdm(total=hi - lo, desc="scenes", disable=rank != 0)
    samples = build_samples(range(lo, hi), cfg, np.random.default_rng(cfg.seed), progress=bar)
    bar.close()
    val = build_samples(range(*cfg.val_seeds), cfg, None)
    log(
        f"{len(samples)} training samples, {len(val)} validation samples ({time.time() - t0:.0f} s)"
    )
    net = model
    if ddp:
        net = torch.nn.parallel.DistributedDataParallel(model)
    steps_per_epoch = math.ceil(len(samples) / (cfg.batch_size * world))
    total = steps_per_epoch * cfg.epochs
    warmup = min(300, total // 10 + 1)

    def lr_at(step: int) -> float:  # linear warm-up, then cosine decay to zero
        return (
            cfg.lr
            * min(1.0, (step + 1) / warmup)
            * 0.5
            * (1 + math.cos(math.pi * min(step, total) / total))
        )

    step = start_epoch * steps_per_epoch
    model.train()
    for epoch in range(start_epoch, cfg.epochs):
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        perm = torch.randperm(len(samples), generator=gen).tolist()
        perm = perm[: len(perm) - len(perm) % world][
            rank::world
        ]  # equal shares: DDP steps in lockstep
        bar = tqdm(
            range(0, len(perm), cfg.batch_size),
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            disable=rank != 0,
        )
        run = 0.0
        for k, i in enumerate(bar):
            chunk = [samples[j] for j in perm[i : i + cfg.batch_size]]
            batch = {
                key: v.to(device)
                for key, v in collate([f for f, _ in chunk], [t for _, t in chunk]).items()
            }
            res = safepathnet_loss(net(batch), batch, cfg.loss)
            opt.zero_grad(set_to_none=True)
            res["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            opt.step()
            step += 1
            run = res["loss"].item() if k == 0 else 0.95 * run + 0.05 * res["loss"].item()
            bar.set_postfix(
                loss=f"{run:.2f}",
                sdv=f"{res['sdv'].item():.1f}",
                agent=f"{res['agent'].item():.2f}",
            )
        if rank == 0:
            metrics = evaluate(model, val)
            history.append({"epoch": epoch + 1, "loss": run, **metrics, "time_s": time.time() - t0})
            log(json.dumps(history[-1]))
            info = {
                "epoch": epoch + 1,
                "history": history,
                "train": _cfg_json(cfg),
                "world_size": world,
                "features": asdict(cfg.features),
                "trained_on": f"synth:{lo}..{hi}",
                "val_on": f"synth:{cfg.val_seeds[0]}..{cfg.val_seeds[1]}",
            }
            save_checkpoint(last, model.cpu(), info, optimizer=opt)
            model.to(device)
    if ddp:
        import torch.distributed as dist

        dist.destroy_process_group()
    return {"history": history}


def _cfg_json(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    return json.loads(json.dumps(d))
