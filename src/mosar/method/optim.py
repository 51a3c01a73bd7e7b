"""The two AdamW optimizers of Eq. 11 (App. A.3, Table A1): ``psi_R`` for the RL step and
``psi_D`` for the distillation step, over the same parameters with separate moment estimates."""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
from torch import nn

from mosar.constants import AdamWConfig
from mosar.rl.schedule import cosine_factor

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
    """The AdamW states of ``Trainer`` and the step sizes of each iteration (a mixin): MOSAR's two
    separate states psi_R / psi_D (Alg. 1), or one shared (App. C.1), or a baseline's one."""

    def _groups(self):
        pol = [p for n, p in self.policy.named_parameters() if p.requires_grad and not n.startswith("value_head.")]
        val = list(self.policy.value_head.parameters())
        return pol, val

    def _build_optimizers(self) -> None:
        cfg = self.cfg
        pol, val = self._groups()
        adam = AdamWConfig(max_grad_norm=cfg.max_grad_norm)
        kept_out = {id(p) for g in cfg.rl_freeze for p in self.policy.parameter_groups()[g]}
        rl_groups = [
            {"params": [p for p in pol if id(p) not in kept_out], "lr_scale": 1.0}
        ]  # rl_freeze: not moved by U_R
        if cfg.uses_value:
            rl_groups.append(
                {"params": val, "lr_scale": cfg.value_lr / (cfg.eta_0 if cfg.method == "mosar" else cfg.baseline_lr)}
            )
        self.opt_r = self.opt_d = None
        if cfg.method == "mosar":
            if cfg.uses_rl:
                self.opt_r = make_adamw(rl_groups, cfg.eta_0, adam)
            if cfg.ablation == "shared-optimizer":
                self.opt_d = self.opt_r  # one AdamW state fed by both steps (App. C.1)
            else:
                self.opt_d = make_adamw([{"params": pol}], cfg.eta_0, adam)
        elif cfg.method in ("ppo", "grpo"):
            self.opt_r = make_adamw(rl_groups, cfg.baseline_lr, adam)
        else:  # opsd-s / opsd-m
            self.opt_d = make_adamw([{"params": pol}], cfg.baseline_lr, adam)

    def _set_rates(self) -> dict:
        """The step sizes of this iteration. MOSAR: eta_R = s eta_0 (controller), eta_D = 0.55 c_i eta_0
        with c_i a cosine over ``cosine_iterations`` scheduled iterations (App. A.3); the
        shared-optimizer ablation: eta_0 and 0.55 eta_0, no controller (App. C.1). Baselines: one rate,
        a cosine from ``baseline_lr`` over the run's own ``iterations`` (App. A.5: "a cosine learning
        rate starting from 5e-6" for the 20 iterations they train); with ``baseline_controller``, s ``baseline_lr``
        (the controller sets the rate, as it sets MOSAR's eta_R: a cosine under it would halve the mean step and
        leave a tenth at the end, where the controller's cap stops it making up the loss)."""
        cfg, i = self.cfg, self.iteration
        if cfg.method == "mosar":
            c = cosine_factor(i, cfg.cosine_iterations, cfg.cosine_floor)
            if cfg.ablation == "shared-optimizer":
                eta_r, eta_d = cfg.eta_0, cfg.distill_lr_scale * cfg.eta_0
            else:
                eta_r, eta_d = self.scale * cfg.eta_0, cfg.distill_lr_scale * c * cfg.eta_0
        elif (
            cfg.uses_controller
        ):  # baseline_controller: s baseline_lr, the controller in place of the cosine (as eta_R)
            c = 1.0
            eta_r = eta_d = cfg.baseline_lr * self.scale
        else:
            c = cosine_factor(i, cfg.iterations, cfg.cosine_floor)
            eta_r = eta_d = cfg.baseline_lr * c
        self.step_sizes = {
            "eta_R": eta_r if self.opt_r is not None else 0.0,
            "eta_D": eta_d if self.opt_d is not None else 0.0,
            "cosine": c,
        }
        return self.step_sizes
