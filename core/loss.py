"""The SafePathNet training loss (Eq. 2-3 and the appendix): winner-takes-all imitation
plus the winner's negative log-likelihood, for the SDV and, weighted by alpha, the agents."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from core.matcher import imitation_cost, match, match_with_floor


@dataclass(frozen=True)
class LossConfig:
    lambda_sdv: float = 1.0
    beta_sdv: float = 1.0
    lambda_agent: float = 0.04
    beta_agent: float = 0.0
    alpha: float = 10.0  # weight of the agent loss
    jerk_scale: float = 10.0  # m/s^3: L_reg = mean_t (j / jerk_scale)^2 + (k / curvature_scale)^2
    curvature_scale: float = 0.1  # 1/m
    # relaxed winner-takes-all (Rupprecht et al. 2017) for the SDV's plans: the winner's
    # imitation weighs 1 - relax and every plan's relax / N, so an expert that never wins
    # still drifts towards the data until it does (0: the paper's hard WTA)
    relax_sdv: float = 0.0
    # load balancing of the plans' experts: on the batch's samples at the log's own state
    # (`sdv_on_log`), every expert wins at least this share (`match_with_floor`; 0: off)
    min_winner_share: float = 0.0
    # weight of the lateral (y, SDV frame) error in the plans' L_IL, x and theta weigh 1:
    # lateral errors are metres small next to speed's, yet decide whether the SDV clears a
    # parked car (1: the paper's plain L1)
    lateral_weight_sdv: float = 1.0

    def __post_init__(self):
        if not 0.0 <= self.min_winner_share <= 0.1:
            raise ValueError(f"min_winner_share {self.min_winner_share}: must be in [0, 0.1]")
        if not 0.0 < self.lateral_weight_sdv <= 10.0:
            raise ValueError(f"lateral_weight_sdv {self.lateral_weight_sdv}: must be in (0, 10]")

    @property
    def mu_sdv(self) -> float:  # mu = lambda, as DETR
        return self.lambda_sdv

    @property
    def mu_agent(self) -> float:
        return self.lambda_agent


def sdv_regulariser(controls: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """controls (B, N, T, 2) jerk, curvature -> (B, N), averaged per step as L_IL is."""
    return (
        (controls[..., 0] / cfg.jerk_scale) ** 2 + (controls[..., 1] / cfg.curvature_scale) ** 2
    ).mean(-1)


def safepathnet_loss(out: dict, batch: dict, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Total loss and its parts. `out` from `SafePathNet.forward`, `batch` from `collate`
    with targets. Returns {"loss", "sdv", "agent", "sdv_nll", "agent_nll"} (scalars)."""
    # --- SDV
    plans = out["plans"][..., :3]  # (B, N, T, 3)
    weights = plans.new_tensor([1.0, cfg.lateral_weight_sdv, 1.0])
    il = imitation_cost(plans, batch["sdv_target"], batch["sdv_target_mask"], weights)  # (B, N)
    il = il + cfg.beta_sdv * sdv_regulariser(out["controls"], cfg)
    logp = torch.log_softmax(out["plan_logits"], -1)  # (B, N)
    probs = logp.exp()
    has = batch["sdv_target_mask"].any(-1).to(il.dtype)
    wta = match(il, probs, cfg.lambda_sdv)  # (B,)
    win = wta
    if cfg.min_winner_share > 0 and "sdv_on_log" in batch:
        cost = il.detach() + cfg.lambda_sdv * (1.0 - probs.detach())
        floored = match_with_floor(cost, batch["sdv_on_log"] & (has > 0), cfg.min_winner_share)
        win = wta if floored is None else floored
    il_win = il.gather(1, win[:, None])[:, 0]
    if cfg.relax_sdv > 0:
        il_win = (1 - cfg.relax_sdv) * il_win + cfg.relax_sdv * il.mean(-1)
    nll = -logp.gather(1, win[:, None])[:, 0]
    n = has.sum().clamp(min=1)
    sdv_loss = ((il_win + cfg.mu_sdv * nll) * has).sum() / n
    # --- agents
    pred = out["agents"]  # (B, A, M, T, 3)
    tgt, tm = batch["agent_target"], batch["agent_target_mask"]
    ail = imitation_cost(pred, tgt, tm)  # (B, A, M)
    alogp = torch.log_softmax(out["agent_logits"], -1)
    awin = match(ail, alogp.exp(), cfg.lambda_agent)  # (B, A)
    ail_win = ail.gather(-1, awin[..., None])[..., 0]
    anll = -alogp.gather(-1, awin[..., None])[..., 0]
    avalid = (tm.any(-1) & batch["agent_valid"]).to(ail.dtype)
    na = avalid.sum().clamp(min=1)
    agent_loss = ((ail_win + cfg.mu_agent * anll) * avalid).sum() / na
    return {
        "loss": sdv_loss + cfg.alpha * agent_loss,
        "sdv": sdv_loss.detach(),
        "agent": agent_loss.detach(),
        "sdv_nll": ((nll * has).sum() / n).detach(),
        "agent_nll": ((anll * avalid).sum() / na).detach(),
        "winner": torch.where(has > 0, win, -1).detach(),  # the one trained
        "winner_wta": torch.where(has > 0, wta, -1).detach(),  # the plain matcher's
        "winner_by_il": torch.where(has > 0, il.argmin(-1), -1).detach(),
        "plan_probs": probs.detach(),
    }
