"""The SafePathNet network: PointNet-like element encoders, a transformer encoder-decoder
with DETR-like learnable queries, and FFN heads; the SDV head's jerk and curvature go
through the unicycle kinematic decoder.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from core.features import AGENT_HORIZON, F_AGENT, F_MAP, F_SDV, SDV_HORIZON
from core.kinematics import unicycle_rollout

DT = 0.1  # s between predicted steps


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the network. `paper` is the paper's (5.7 M parameters); `small` trains on a CPU."""

    name: str = "paper"
    point_dim: int = 128  # PointNet width
    point_layers: int = 3
    d_model: int = 256
    heads: int = 8
    ffn: int = 1024
    enc_layers: int = 3
    dec_layers: int = 3
    head_hidden: int = 512
    num_plans: int = 10  # N
    num_modes: int = 5  # M
    sdv_horizon: int = SDV_HORIZON
    agent_horizon: int = AGENT_HORIZON
    prob_head: bool = True  # False: the ablation without the probability head
    # the plans' logits from a head of their own (as DETR's class head beside its box head),
    # not as the 91st output of the head that also emits the 45 x 2 controls, whose
    # gradients swamp the logit's in the shared hidden layer
    separate_prob_head: bool = False
    max_jerk: float = 10.0  # m/s^3, the SDV head's output bound
    max_curvature: float = 0.25  # 1/m
    max_speed: float = 40.0  # m/s, the kinematic decoder's speed bound
    # each agent point also carries its box's lateral extent in the SDV frame (`agent_extent`):
    # how far a parked truck reaches into the lane, stated in metres rather than left to the
    # network to compute from the centre (scaled by 1/20), heading and width
    agent_extent: bool = False

    def __post_init__(self):
        """Every field typed and bounded (`core.limits`), so a config read from a file cannot
        build an absurd network."""
        from core import limits

        bounds = {
            "point_dim": limits.MAX_MODEL_WIDTH,
            "d_model": limits.MAX_MODEL_WIDTH,
            "ffn": limits.MAX_MODEL_WIDTH,
            "head_hidden": limits.MAX_MODEL_WIDTH,
            "point_layers": limits.MAX_MODEL_LAYERS,
            "enc_layers": limits.MAX_MODEL_LAYERS,
            "dec_layers": limits.MAX_MODEL_LAYERS,
            "heads": limits.MAX_MODEL_HEADS,
            "num_plans": limits.MAX_MODEL_OUTPUTS,
            "num_modes": limits.MAX_MODEL_OUTPUTS,
        }
        if not isinstance(self.name, str):
            raise ValueError(f"ModelConfig name must be a string, got {self.name!r}")
        for key, hi in bounds.items():
            v = getattr(self, key)
            if type(v) is not int or not 1 <= v <= hi:
                raise ValueError(
                    f"ModelConfig {self.name}: {key} must be an integer in 1..{hi}, got {v!r}"
                )
        for key, want in (("sdv_horizon", SDV_HORIZON), ("agent_horizon", AGENT_HORIZON)):
            if getattr(self, key) != want:
                raise ValueError(
                    f"ModelConfig {self.name}: {key} must be {want} (the features'), "
                    f"got {getattr(self, key)!r}"
                )
        for key in ("prob_head", "separate_prob_head", "agent_extent"):
            if type(getattr(self, key)) is not bool:
                raise ValueError(f"ModelConfig {self.name}: {key} must be true or false")
        for key in ("max_jerk", "max_curvature", "max_speed"):
            v = getattr(self, key)
            if type(v) not in (int, float) or not 0 < v < 1e3:
                raise ValueError(f"ModelConfig {self.name}: {key} must be a number in (0, 1000)")
        if self.d_model % self.heads:
            raise ValueError(f"ModelConfig {self.name}: d_model must be divisible by heads")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        names = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        return ModelConfig(**d)


CONFIGS = {
    "paper": ModelConfig(),
    "small": ModelConfig(
        name="small",
        point_dim=64,
        d_model=128,
        heads=4,
        ffn=256,
        enc_layers=2,
        dec_layers=2,
        head_hidden=256,
        separate_prob_head=True,
    ),
    "paper-no-prob": ModelConfig(name="paper-no-prob", prob_head=False),
    "paper-n1": ModelConfig(name="paper-n1", num_plans=1),
    "paper-m1": ModelConfig(name="paper-m1", num_modes=1),
}
# Table 2's ablations at `small` size (the studies train these: `core.study`)
CONFIGS["small-no-prob"] = dataclasses.replace(
    CONFIGS["small"], name="small-no-prob", prob_head=False
)
CONFIGS["small-n1"] = dataclasses.replace(CONFIGS["small"], name="small-n1", num_plans=1)
CONFIGS["small-m1"] = dataclasses.replace(CONFIGS["small"], name="small-m1", num_modes=1)
CONFIGS["small-extent"] = dataclasses.replace(
    CONFIGS["small"], name="small-extent", agent_extent=True
)


def get_config(name: str) -> ModelConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown model config {name!r} (known: {', '.join(CONFIGS)})")
    return CONFIGS[name]


EXTENT_CLIP = 6.0  # m, lateral edges beyond this are as far as it
F_EXTENT = 2  # the box's right and left edge (min and max y), metres / 2


def agent_extent(agents: torch.Tensor) -> torch.Tensor:
    """(..., F_AGENT) agent points -> (..., 2) the box's lateral edges in the SDV frame: the
    least and greatest y of its four corners, clipped to +-`EXTENT_CLIP` m and halved. A padded
    point (all zeros) gives zeros."""
    from core.features import XY_SCALE

    y = agents[..., 1] / XY_SCALE
    half = 0.5 * (
        agents[..., 3].abs() * agents[..., 5] * 5.0 + agents[..., 2].abs() * agents[..., 6] * 2.0
    )
    edges = torch.stack([y - half, y + half], -1).clamp(-EXTENT_CLIP, EXTENT_CLIP)
    return edges / 2.0


class PointNet(nn.Module):
    """Set of points -> one vector: a per-point MLP (`layers` linear layers of `dim`, ReLU),
    then a max-pool over the set's valid points."""

    def __init__(self, in_dim: int, dim: int, layers: int):
        super().__init__()
        mods: list[nn.Module] = []
        for k in range(layers):
            mods += [nn.Linear(in_dim if k == 0 else dim, dim), nn.ReLU()]
        self.mlp = nn.Sequential(*mods[:-1])

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (..., P, F), mask (..., P) -> (..., dim); all-masked sets give zeros."""
        h = self.mlp(x)
        out = torch.where(mask[..., None], h, torch.finfo(h.dtype).min).amax(dim=-2)
        return torch.where(mask.any(-1, keepdim=True), out, torch.zeros_like(out))


def _ffn(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, d_out))


class SafePathNet(nn.Module):
    """Inputs: a `core.features.collate` batch. Outputs (all SDV frame, metres, radians):
    plans (B, N, T_s, 5) x, y, theta, v, a; controls (B, N, T_s, 2) jerk, curvature;
    plan_logits (B, N); agents (B, A, M, T_a, 3) x, y, theta; agent_logits (B, A, M).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg
        # two PointNets as the paper: one for road actors (the SDV's features in slots of
        # their own after the agents'), one for map elements
        self.extra = F_EXTENT if c.agent_extent else 0  # inputs after the SDV's slots
        self.enc_actor = PointNet(F_AGENT + F_SDV + self.extra, c.point_dim, c.point_layers)
        self.enc_map = PointNet(F_MAP, c.point_dim, c.point_layers)
        self.proj = nn.Linear(c.point_dim, c.d_model)
        self.type_emb = nn.Embedding(3, c.d_model)  # sdv, agent, map
        enc = nn.TransformerEncoderLayer(
            c.d_model, c.heads, c.ffn, dropout=0.0, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(enc, c.enc_layers, enable_nested_tensor=False)
        # bias-free decoder layers (as nanoGPT's bias=False) keep the paper config at 5.7 M +- 5 %
        dec = nn.TransformerDecoderLayer(
            c.d_model, c.heads, c.ffn, dropout=0.0, batch_first=True, norm_first=True, bias=False
        )
        self.decoder = nn.TransformerDecoder(dec, c.dec_layers)
        self.plan_queries = nn.Embedding(c.num_plans, c.d_model)
        self.mode_queries = nn.Embedding(c.num_modes, c.d_model)
        self.sdv_head = _ffn(
            c.d_model, c.head_hidden, c.sdv_horizon * 2 + (0 if c.separate_prob_head else 1)
        )
        if c.separate_prob_head:
            self.plan_prob_head = _ffn(c.d_model, c.head_hidden, 1)
        self.agent_head = _ffn(c.d_model, c.head_hidden, c.agent_horizon * 3 + 1)
        # start from "keep going straight at constant speed" and "stay put"
        for head in (self.sdv_head, self.agent_head):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = self.heads(batch)
        out["plans"] = decode_plans(batch["sdv_state"], out["controls"], self.cfg.max_speed)
        return out

    def heads(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The network up to the kinematic decoder: every output but `plans` (which
        `decode_plans` rolls out of the controls). Its graph has no data-dependent branch,
        so it exports to ONNX with dynamic batch, agent and map sizes (`core.backend`)."""
        c = self.cfg
        pad = torch.nn.functional.pad
        sdv_in = pad(batch["sdv"], (F_AGENT, self.extra))
        ag_in = pad(batch["agents"], (0, F_SDV))
        if c.agent_extent:
            ag_in = torch.cat([ag_in, agent_extent(batch["agents"])], -1)
        sdv = self.enc_actor(sdv_in, batch["sdv_mask"])  # (B, 1, P)
        ag = self.enc_actor(ag_in, batch["agents_mask"])  # (B, A, P)
        mp = self.enc_map(batch["map"], batch["map_mask"])  # (B, E, P)
        b, a = ag.shape[:2]
        tokens = self.proj(torch.cat([sdv, ag, mp], 1))  # (B, 1 + A + E, D)
        kinds = torch.cat(
            [
                torch.zeros(1, dtype=torch.long),
                torch.ones(a, dtype=torch.long),
                torch.full((mp.shape[1],), 2, dtype=torch.long),
            ]
        ).to(tokens.device)
        tokens = tokens + self.type_emb(kinds)[None]
        valid = torch.cat(
            [
                torch.ones(b, 1, dtype=torch.bool, device=tokens.device),
                batch["agent_valid"],
                batch["map_valid"],
            ],
            1,
        )
        memory = self.encoder(tokens, src_key_padding_mask=~valid)
        # DETR-like queries: the element's encoding plus a learnable embedding per expert / mode
        q_sdv = memory[:, :1] + self.plan_queries.weight[None]  # (B, N, D)
        q_ag = memory[:, 1 : 1 + a, None] + self.mode_queries.weight[None, None]  # (B, A, M, D)
        queries = torch.cat([q_sdv, q_ag.reshape(b, a * c.num_modes, -1)], 1)
        q_valid = torch.cat(
            [
                torch.ones(b, c.num_plans, dtype=torch.bool, device=tokens.device),
                batch["agent_valid"].repeat_interleave(c.num_modes, 1),
            ],
            1,
        )
        out = self.decoder(
            queries, memory, tgt_key_padding_mask=~q_valid, memory_key_padding_mask=~valid
        )
        h_sdv, h_ag = out[:, : c.num_plans], out[:, c.num_plans :].reshape(b, a, c.num_modes, -1)

        s = self.sdv_head(h_sdv)  # (B, N, 2 T [+ 1])
        ctrl = s[..., : 2 * c.sdv_horizon].reshape(b, c.num_plans, c.sdv_horizon, 2)
        jerk = c.max_jerk * torch.tanh(ctrl[..., 0] / c.max_jerk)
        curv = c.max_curvature * torch.tanh(ctrl[..., 1] / c.max_curvature)
        logit = self.plan_prob_head(h_sdv)[..., 0] if c.separate_prob_head else s[..., -1]
        plan_logits = logit if c.prob_head else torch.zeros_like(logit)
        g = self.agent_head(h_ag)  # (B, A, M, 3 T + 1)
        # agent trajectories relative to the agent's current pose (in the SDV frame)
        cur = batch["agents"][:, :, 0]  # (B, A, F) at the current step
        from core.features import XY_SCALE

        cxy = cur[..., :2] / XY_SCALE
        cyaw = torch.atan2(cur[..., 3], cur[..., 2])
        local = g[..., :-1].reshape(b, a, c.num_modes, c.agent_horizon, 3)
        cs, sn = torch.cos(cyaw)[..., None, None], torch.sin(cyaw)[..., None, None]
        ax = cxy[..., 0, None, None] + cs * local[..., 0] - sn * local[..., 1]
        ay = cxy[..., 1, None, None] + sn * local[..., 0] + cs * local[..., 1]
        ath = cyaw[..., None, None] + local[..., 2]
        agents = torch.stack([ax, ay, ath], -1)
        return {
            "controls": torch.stack([jerk, curv], -1),
            "plan_logits": plan_logits,
            "agents": agents,
            "agent_logits": g[..., -1],
        }


def decode_plans(sdv_state, controls, max_speed: float):
    """The kinematic decoder: (B, 5) x, y, theta, v, a and (B, N, T, 2) jerk, curvature ->
    (B, N, T, 5) plans (SDV frame), torch or numpy alike (`unicycle_rollout`)."""
    n = controls.shape[1]
    if isinstance(controls, torch.Tensor):
        state0 = sdv_state[:, None].expand(-1, n, 5)
    else:
        state0 = np.broadcast_to(sdv_state[:, None], (len(sdv_state), n, 5))
    return unicycle_rollout(state0, controls[..., 0], controls[..., 1], DT, max_speed)


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def widened_state(model: SafePathNet, cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """`model`'s weights for a network of `cfg`, which differs from `model.cfg` only in adding
    the agent-extent inputs: the first actor layer's new input columns start at zero, so the
    wider network computes exactly what `model` does until training moves them (a fine-tune
    from a checkpoint without the inputs)."""
    src = model.cfg
    same = dataclasses.replace(src, name=cfg.name, agent_extent=cfg.agent_extent)
    if same != cfg or src.agent_extent or not cfg.agent_extent:
        raise ValueError(f"config {src.name!r} cannot be widened to {cfg.name!r}")
    state = {k: v.clone() for k, v in model.state_dict().items()}
    w = state["enc_actor.mlp.0.weight"]  # (P, F_AGENT + F_SDV)
    state["enc_actor.mlp.0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], F_EXTENT)], 1)
    return state
