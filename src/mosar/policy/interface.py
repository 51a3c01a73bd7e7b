"""The policy interface the trainer uses; the built-in VLA implements it and a pi0.5 adapter will.

A policy maps (observation, prompt) to a *prefix* once, then evaluates a differentiable velocity
field ``v(x_t, t | prefix)`` over action chunks ``(B, H, D)`` as many times as the sampler needs,
and a value ``V(prefix)``. Vision features can be computed separately and cached per stored sample
(the vision encoder is frozen in post-training).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import Tensor, nn

from mosar.flow.sampling import HybridSample, euler_sample, hybrid_sample


@dataclass
class Prefix:
    """Encoded (observation, prompt) context, reused across the N denoising steps."""

    tokens: Tensor  # (B, T, d) prefix features
    mask: Tensor  # (B, T) bool, True where a token is valid
    pooled: Tensor  # (B, d) pooled features for the value head
    cache: dict = field(default_factory=dict)  # per-layer keys / values of the action expert

    @property
    def batch(self) -> int:
        return self.tokens.shape[0]

    def detach(self) -> "Prefix":
        """The same features cut from the graph (a head trained on them leaves the encoder alone)."""
        return Prefix(self.tokens.detach(), self.mask, self.pooled.detach())

    def repeat(self, times: int) -> "Prefix":
        """The batch repeated ``times`` times along dim 0 (sample j of copy c is row c * B + j),
        cached tensors (e.g. a transformer's per-layer keys / values) with it."""
        return Prefix(
            self.tokens.repeat(times, 1, 1),
            self.mask.repeat(times, 1),
            self.pooled.repeat(times, 1),
            {k: _repeat_batch(v, times) for k, v in self.cache.items()},
        )

    def select(self, rows: Tensor) -> "Prefix":
        """The rows ``rows`` (int64 indices) of the batch, cached tensors with them."""
        return Prefix(
            self.tokens[rows],
            self.mask[rows],
            self.pooled[rows],
            {k: _select_batch(v, rows) for k, v in self.cache.items()},
        )


def _select_batch(value, rows: Tensor):
    """``value`` (a tensor, or lists / tuples of them) at the rows ``rows`` of dim 0."""
    if isinstance(value, Tensor):
        return value[rows.to(value.device)]
    if isinstance(value, (list, tuple)):
        return type(value)(_select_batch(v, rows) for v in value)
    return value


def _repeat_batch(value, times: int):
    """``value`` (a tensor, or lists / tuples of them) repeated ``times`` times along dim 0."""
    if isinstance(value, Tensor):
        return value.repeat(times, *([1] * (value.dim() - 1)))
    if isinstance(value, (list, tuple)):
        return type(value)(_repeat_batch(v, times) for v in value)
    return value


class Policy(Protocol):
    chunk_horizon: int  # H
    action_dim: int  # D

    def encode_vision(self, images: dict[str, Tensor]) -> Tensor: ...

    def encode_prefix(self, vision: Tensor, state: Tensor, prompts: list[str]) -> Prefix: ...

    def velocity(self, prefix: Prefix, x_t: Tensor, t: Tensor) -> Tensor: ...

    def value(self, prefix: Prefix) -> Tensor: ...

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]: ...


class GroupModes:
    """``set_mode`` / ``trainable_parameters`` from a policy's ``parameter_groups()`` and its
    ``TRAINABLE`` table (mode -> the groups that train in it)."""

    TRAINABLE: dict[str, tuple[str, ...]] = {}

    def set_mode(self, mode: str) -> None:
        if mode not in self.TRAINABLE:
            raise ValueError(f"unknown mode {mode!r}; modes: {', '.join(self.TRAINABLE)}")
        self.mode = mode
        for name, params in self.parameter_groups().items():
            for p in params:
                p.requires_grad_(name in self.TRAINABLE[mode])

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]


def sample_actions(policy: Policy, prefix: Prefix, noise: Tensor, num_steps: int) -> Tensor:
    """Deterministic chunk ``a = pi(o, p; x_1)`` by the Euler sampler (Eq. A1)."""
    return euler_sample(lambda x, t: policy.velocity(prefix, x, t), noise, num_steps)


def sample_actions_hybrid(
    policy: Policy,
    prefix: Prefix,
    noise: Tensor,
    num_steps: int,
    window: int,
    noise_level: float,
    generator: torch.Generator | None = None,
    step_index: Tensor | None = None,
    xi: Tensor | None = None,
    noisy: Tensor | None = None,
) -> HybridSample:
    """Rollout chunk with the hybrid ODE-SDE sampler (App. B.3); ``step_index`` / ``xi``: draws made elsewhere;
    ``noisy``: the rows that take a stochastic step (None: all)."""
    return hybrid_sample(
        lambda x, t: policy.velocity(prefix, x, t),
        noise,
        num_steps,
        window,
        noise_level,
        generator,
        step_index,
        xi,
        noisy,
    )
