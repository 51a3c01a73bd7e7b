"""What one iteration carries: each env's plan, the raw rollouts (per sample and per chunk x env) and the flat batch B the updates
read; rollout waves joined into one rollout."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor


@dataclass
class EnvPlan:
    """What one env does this iteration."""

    task: int  # index into cfg.tasks
    prompt: str
    is_student: bool  # its samples are distilled (and alpha_S-scaled in the actor term)
    condition: str  # teacher | student | rl | opsd-a | opsd-b ...


@dataclass
class Rollout:
    """One iteration's rollouts: per sample (one chunk's stochastic transition, flat over envs and chunks)
    what the RL step replays, and per chunk x env (``(L, n_env)``) what GAE needs."""

    vision: Tensor
    state: Tensor
    x_t: Tensor
    x_next: Tensor
    t: Tensor
    actions: Tensor  # the sampler's chunks (before clamping), (samples, H, D)
    logp: Tensor
    value: Tensor
    env: Tensor  # the env of each sample
    chunk: Tensor  # its chunk index
    rewards: np.ndarray  # (L, n_env)
    term: np.ndarray
    trunc: np.ndarray
    valid: np.ndarray
    values: np.ndarray
    final_value: np.ndarray  # (n_env,): V of the last observation after a time-limit truncation
    success: np.ndarray  # (n_env,)
    outcome: np.ndarray | None = None  # (n_env,) object: each episode's outcome (mosar.envs.outcomes; "" if none)
    noisy: Tensor | None = None  # per sample: its chunk took the stochastic step (noisy_chunks; None: every one)

    def __post_init__(self) -> None:
        if self.outcome is None:  # a backend or a test that reports none: every episode a plain one
            self.outcome = np.full(len(self.success), "", dtype=object)
        if self.noisy is None:
            self.noisy = torch.ones(len(self.env), dtype=torch.bool)


@dataclass
class Batch:
    """The rollout batch B, flat over samples (one sample = one chunk's stochastic transition)."""

    vision: Tensor
    state: Tensor
    prompts: list[str]
    task: Tensor
    is_student: Tensor
    x_t: Tensor
    x_next: Tensor
    t: Tensor
    actions: Tensor  # the chunk the sampler returned (before clamping), (B, H, D)
    logp: Tensor
    value: Tensor
    returns: Tensor
    actor_adv: Tensor
    env: Tensor
    noisy: Tensor | None = None  # the sample's chunk took the stochastic step (the actor loss runs on these; None: all)
    flow_eps: Tensor | None = (
        None  # rl_objective flow: each sample's fixed draws (S, M, H, D) and (S, M) (mosar.rl.fpo)
    )
    flow_t: Tensor | None = None
    mc_returns: Tensor | None = None  # value_fit_steps: each sample's Monte-Carlo discounted return (mosar.rl.critic)

    def __post_init__(self) -> None:
        if self.noisy is None:
            self.noisy = torch.ones(len(self.task), dtype=torch.bool)

    def __len__(self) -> int:
        return self.task.shape[0]

    def subset(self, keep: Tensor) -> "Batch":
        """The samples where the bool ``keep`` is true (the rest freed)."""
        idx = torch.nonzero(keep).squeeze(1)
        return Batch(
            **{
                f.name: (
                    v if v is None else [v[i] for i in idx.tolist()] if isinstance(v, list) else v[idx.to(v.device)]
                )
                for f in fields(self)
                for v in [getattr(self, f.name)]
            }
        )


def concat_rollouts(waves: list[Rollout], n_env: int) -> Rollout:
    """Rollout waves of the same ``n_env`` envs as one rollout of ``len(waves) * n_env`` episodes: wave w's env e
    becomes env ``w * n_env + e`` (a group of k adjacent envs stays a group)."""
    per_sample = ("vision", "state", "x_t", "x_next", "t", "actions", "logp", "value", "chunk", "noisy")
    out = {k: torch.cat([getattr(r, k) for r in waves]) for k in per_sample}
    out["env"] = torch.cat([r.env + w * n_env for w, r in enumerate(waves)])
    for k in ("rewards", "term", "trunc", "valid", "values"):  # (L, n_env) each
        out[k] = np.concatenate([getattr(r, k) for r in waves], axis=1)
    for k in ("final_value", "success"):
        out[k] = np.concatenate([getattr(r, k) for r in waves])
    out["outcome"] = np.concatenate([r.outcome for r in waves])
    return Rollout(**out)
