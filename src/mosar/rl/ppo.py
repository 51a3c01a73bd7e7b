"""PPO losses over the denoising MDP: the dual-clip actor surrogate (Eq. A4), the clipped value
loss and the diagnostics the step-size controller reads (clip fraction, approx-KL)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class ActorLoss:
    """Per-sample actor loss and its diagnostics (all float32)."""

    loss: Tensor  # (B,) l_A(z)
    ratio: Tensor  # (B,) rho_theta(z)
    clip_fraction: Tensor  # () share of samples with |rho - 1| > eps_c
    dual_clip_fraction: Tensor  # () share of A < 0 samples where the dual clip c_d * A is active
    approx_kl: Tensor  # () mean of (rho - 1) - log rho (the k3 estimator; >= 0)


def dual_clip_actor_loss(
    logp_new: Tensor, logp_old: Tensor, advantages: Tensor, clip_eps: float, dual_clip: float
) -> ActorLoss:
    """Dual-clipped PPO surrogate (Eq. A4; Ye et al. 2020).

    For ``A >= 0``: ``-min(rho A, clip(rho, 1-eps, 1+eps) A)``;
    for ``A < 0``:  ``-max(min(rho A, clip(rho, 1-eps, 1+eps) A), c_d A)``.
    ``rho = exp(logp_new - logp_old)`` computed in float32.
    """
    if dual_clip <= 1.0:
        raise ValueError(f"dual_clip must be > 1, got {dual_clip}")
    log_ratio = logp_new.to(torch.float32) - logp_old.to(torch.float32)
    ratio = torch.exp(log_ratio)
    adv = advantages.to(torch.float32)
    pg_unclipped = ratio * adv
    pg_clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv
    surrogate = torch.min(pg_unclipped, pg_clipped)
    dual = torch.max(surrogate, dual_clip * adv)
    loss = torch.where(adv >= 0, -surrogate, -dual)
    with torch.no_grad():
        clip_fraction = ((ratio - 1.0).abs() > clip_eps).float().mean()
        neg = adv < 0
        dual_active = neg & (dual_clip * adv > surrogate)
        dual_clip_fraction = dual_active.float().sum() / neg.float().sum().clamp(min=1.0)
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
    return ActorLoss(loss, ratio, clip_fraction, dual_clip_fraction, approx_kl)


def clipped_value_loss(values: Tensor, old_values: Tensor, returns: Tensor, value_clip: float) -> Tensor:
    """Clipped value loss (App. B.3, Table A1 value clip 0.2), as in PPO2 / CleanRL:
    ``0.5 * max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)``, per sample, float32."""
    v = values.to(torch.float32)
    v_old = old_values.to(torch.float32)
    ret = returns.to(torch.float32)
    v_clipped = v_old + torch.clamp(v - v_old, -value_clip, value_clip)
    return 0.5 * torch.max((v - ret).pow(2), (v_clipped - ret).pow(2))
