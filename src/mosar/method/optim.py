"""The two AdamW optimizers of Eq. 11 (App. A.3, Table A1): ``psi_R`` for the RL step and
``psi_D`` for the distillation step, over the same parameters with separate moment estimates."""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import nn

from mosar.constants import AdamWConfig

ParamGroups = Sequence[dict]


def make_adamw(param_groups: ParamGroups | Iterable[nn.Parameter], lr: float, config: AdamWConfig = AdamWConfig()) -> torch.optim.AdamW:
    """One AdamW state with the Table A1 settings; ``param_groups`` may carry their own ``lr``."""
    return torch.optim.AdamW(param_groups, lr=lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay)


def make_optimizer_pair(
    rl_groups: ParamGroups, distill_groups: ParamGroups, rl_lr: float, distill_lr: float, config: AdamWConfig = AdamWConfig()
) -> tuple[torch.optim.AdamW, torch.optim.AdamW]:
    """``(psi_R, psi_D)``: two AdamW instances, hence two moment estimates per parameter (Eq. 11).

    Both cover the policy parameters; the RL groups may add the value head at its own rate. A
    parameter with no gradient in a step (the value head in a distillation step) is skipped by
    AdamW, weight decay included.
    """
    opt_r = make_adamw(rl_groups, rl_lr, config)
    opt_d = make_adamw(distill_groups, distill_lr, config)
    return opt_r, opt_d


def clipped_step(optimizer: torch.optim.Optimizer, max_grad_norm: float = 1.0) -> float:
    """Clip the gradient of the optimizer's parameters to ``max_grad_norm`` (total L2 norm),
    step, and zero the gradients (App. A.3: "gradient clipping ... applied by each step").
    Returns the pre-clip gradient norm; a non-finite norm raises instead of stepping."""
    params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
    norm = float(torch.nn.utils.clip_grad_norm_(params, max_grad_norm)) if params else 0.0
    if params and not torch.isfinite(torch.tensor(norm)):
        optimizer.zero_grad(set_to_none=True)
        raise FloatingPointError(f"non-finite gradient norm {norm}; step skipped")
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return norm


def set_lr(optimizer: torch.optim.Optimizer, lr: float, lr_scale_key: str = "lr_scale") -> None:
    """Set every group's rate to ``lr * group.get(lr_scale_key, 1)`` (used for eta_R = s eta_0 with
    the value head at its own multiple)."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get(lr_scale_key, 1.0)


def rms_gradient(optimizer: torch.optim.AdamW) -> float:
    """Root-mean-square gradient seen by an Adam state, ``sqrt(mean(v_hat))`` over its parameters
    (App. C.1 compares this between the RL and the distillation state)."""
    total, count = 0.0, 0
    for group in optimizer.param_groups:
        beta2 = group["betas"][1]
        for p in group["params"]:
            st = optimizer.state.get(p)
            if not st or "exp_avg_sq" not in st:
                continue
            step = float(st["step"])
            v_hat = st["exp_avg_sq"] / (1.0 - beta2**step)
            total += float(v_hat.sum())
            count += v_hat.numel()
    return (total / count) ** 0.5 if count else 0.0
