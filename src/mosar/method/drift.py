"""How far an update moved the policy (issue 12, part 3): the deterministic policy's action drift
on a fixed probe set, and the update norm per parameter group.

The PPO ratio sees one stochastic transition among the first J denoising steps; evaluation and the
teacher targets use the deterministic Euler chain. The probe measures the latter directly: a fixed
set of stored observations (each task x condition of the first rollout batch) with fixed x_1, and
the mean squared change of the Euler action chunk ``pi(o, p; x_1)`` between two parameter settings.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mosar.flow.sampling import euler_sample
from mosar.policy.device import autocast


@dataclass
class Probe:
    """Fixed observations, prompts and noise; ``reference`` holds the actions they were last scored at."""

    vision: Tensor  # (P, T, d) cached vision tokens
    state: Tensor  # (P, S)
    prompts: list[str]
    cells: list[str]  # "task/condition" per sample
    x1: Tensor  # (P, H, D)
    initial: Tensor | None = None  # actions at the start of training
    reference: Tensor | None = None  # actions after the previous iteration

    @classmethod
    def from_batch(cls, batch, plans, tasks, per_cell: int, horizon: int, dim: int, seed: int) -> "Probe":
        """Up to ``per_cell`` samples of every (task, condition) of a rollout batch, evenly spread."""
        g = torch.Generator().manual_seed(seed)
        cells: dict[str, list[int]] = {}
        for i, e in enumerate(batch.env.tolist()):
            p = plans[e]
            cells.setdefault(f"{tasks[p.task]}/{p.condition}", []).append(i)
        idx, names = [], []
        for name, rows in sorted(cells.items()):
            take = torch.linspace(0, len(rows) - 1, min(per_cell, len(rows))).round().long().tolist()
            idx += [rows[j] for j in take]
            names += [name] * len(take)
        ix = torch.tensor(idx)
        return cls(
            batch.vision[ix].clone(),
            batch.state[ix].clone(),
            [batch.prompts[i] for i in idx],
            names,
            torch.randn((len(idx), horizon, dim), generator=g).to(batch.vision.device),
        )

    @torch.no_grad()
    def actions(self, policy, num_steps: int) -> Tensor:
        with autocast(self.x1.device):
            prefix = policy.encode_prefix(self.vision, self.state, self.prompts)
            return euler_sample(lambda x, t: policy.velocity(prefix, x, t), self.x1, num_steps).float()

    def peek(self, policy, num_steps: int) -> float:
        """The drift since the last ``measure`` (the per-iteration drift so far), the reference left as it is."""
        a = self.actions(policy, num_steps)
        return 0.0 if self.reference is None else action_drift(a, self.reference)

    def measure(self, policy, num_steps: int) -> dict[str, float]:
        """``drift``: mean squared change of the Euler chunk since the last call (per iteration);
        ``drift_total``: since the first call; per cell as ``drift/<task>/<condition>``."""
        a = self.actions(policy, num_steps)
        if self.initial is None:
            self.initial = self.reference = a
        out = {"drift": action_drift(a, self.reference), "drift_total": action_drift(a, self.initial)}
        per = ((a - self.reference) ** 2).mean(dim=(1, 2))
        for name in dict.fromkeys(self.cells):
            m = torch.tensor([c == name for c in self.cells], device=per.device)
            out[f"drift/{name}"] = float(per[m].mean())
        self.reference = a
        return out

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("vision", "state", "prompts", "cells", "x1", "initial", "reference")}

    @classmethod
    def from_state(cls, state: dict) -> "Probe":
        return cls(**state)


def action_drift(actions: Tensor, reference: Tensor) -> float:
    """Mean squared change of action chunks, ``mean_{i,h,d} (a - a_ref)^2`` (normalised action units)."""
    if actions.shape != reference.shape:
        raise ValueError(f"action drift needs equal shapes, got {tuple(actions.shape)} and {tuple(reference.shape)}")
    return float(((actions.float() - reference.float()) ** 2).mean())


def snapshot(groups: dict[str, list[torch.nn.Parameter]]) -> dict[str, list[Tensor]]:
    return {name: [p.detach().clone() for p in params] for name, params in groups.items()}


@torch.no_grad()
def shrink_update(before: dict[str, list[Tensor]], groups: dict[str, list[torch.nn.Parameter]], alpha: float) -> None:
    """``theta <- theta_before + alpha (theta - theta_before)`` for every parameter of ``groups``, in place."""
    for name, params in groups.items():
        for p, b in zip(params, before[name]):
            p.copy_(b + alpha * (p - b))


def update_norms(before: dict[str, list[Tensor]], groups: dict[str, list[torch.nn.Parameter]]) -> dict[str, float]:
    """L2 norm of the parameter change per group, ``||theta_after - theta_before||_2``."""
    out = {}
    for name, params in groups.items():
        sq = sum(float(((p.detach() - b) ** 2).sum()) for p, b in zip(params, before[name]))
        out[name] = sq**0.5
    return out
