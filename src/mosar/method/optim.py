"""The two AdamW optimizers of Eq. 11 (App. A.3, Table A1): ``psi_R`` for the RL step and
``psi_D`` for the distillation step, over the same parameters with separate moment estimates."""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import nn

from mosar.constants import AdamWConfig

ParamGroups = Sequence[dict]


def make_adamw(
    param_groups: ParamGroups | Iterable[nn.Parameter], lr: float, config: AdamWConfig = AdamWConfig()
) -> torch.optim.AdamW:
    """One AdamW state with the Table A1 settings; ``param_groups`` may carry their own ``lr``."""
    return torch.optim.AdamW(param_groups, lr=lr, betas=config.betas, eps=config.eps, weight_decay=config.weight_decay)


def make_optimizer_pair(
    rl_groups: ParamGroups,
    distill_groups: ParamGroups,
    rl_lr: float,
    distill_lr: float,
    config: AdamWConfig = AdamWConfig(),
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


class Optimizers:
    """The AdamW states of a run and the step sizes of each iteration: MOSAR's two separate states psi_R / psi_D
    (Alg. 1), or one shared (App. C.1), or a baseline's one; which, and their rates, the method says
    (mosar.method.methods)."""

    def __init__(self, cfg, policy) -> None:
        self.cfg, self.method = cfg, cfg.training_method
        pol = [p for n, p in policy.named_parameters() if p.requires_grad and not n.startswith("value_head.")]
        val = list(policy.value_head.parameters())
        adam = AdamWConfig(max_grad_norm=cfg.step.max_grad_norm)
        kept_out = {id(p) for g in cfg.rl.rl_freeze for p in policy.parameter_groups()[g]}
        rl_groups = [
            {"params": [p for p in pol if id(p) not in kept_out], "lr_scale": 1.0}
        ]  # rl_freeze: not moved by U_R
        if cfg.uses_value:
            rl_groups.append({"params": val, "lr_scale": cfg.critic.value_lr / self.method.rl_rate})
        self.opt_r, self.opt_d = self.method.optimizers(rl_groups, pol, adam)
        self.step_sizes: dict[str, float] = {}

    def set_rates(self, iteration: int, scale: float) -> dict:
        """The step sizes of iteration ``iteration`` with the controller's ``scale``: ``eta_R``, ``eta_D`` (0 for a
        step the method does not take) and the cosine factor."""
        eta_r, eta_d, c = self.method.rates(iteration, scale)
        self.step_sizes = {
            "eta_R": eta_r if self.opt_r is not None else 0.0,
            "eta_D": eta_d if self.opt_d is not None else 0.0,
            "cosine": c,
        }
        return self.step_sizes

    @property
    def shared(self) -> bool:
        """One AdamW state serves both steps (the shared-optimizer ablation)."""
        return self.opt_r is not None and self.opt_r is self.opt_d

    def state_dict(self) -> dict:
        return {
            "opt_r": self.opt_r.state_dict() if self.opt_r is not None else None,
            "opt_d": self.opt_d.state_dict() if self.opt_d is not None and not self.shared else None,
        }

    def load_state_dict(self, state: dict) -> None:
        if state["opt_r"] is not None:
            self.opt_r.load_state_dict(state["opt_r"])
        if state["opt_d"] is not None:
            self.opt_d.load_state_dict(state["opt_d"])
