"""A critic fitted to Monte-Carlo returns: the value head regressed on fixed prefix features (not in the paper, whose
critic learns only through the PPO value loss; issue 43: that loss's few steps per iteration leave a critic that
explains little, so GAE's per-chunk credit is mostly noise)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from mosar.rl.advantages import gae


def discounted_returns(rewards: Tensor, terminated: Tensor, truncated: Tensor, gamma: float) -> Tensor:
    """The Monte-Carlo return of every chunk, ``G_t = r_t + gamma (1 - done_t) G_{t+1}`` over ``(T, B)`` arrays
    (``done`` = terminated or truncated: nothing is bootstrapped, the time limit ends the task), float32:
    GAE(gamma, lambda = 1) with every value 0 (App. B.3's ``gae``)."""
    zeros = torch.zeros(rewards.shape, dtype=torch.float32)
    return gae(rewards.float(), zeros, zeros, terminated, truncated, gamma, 1.0)[0]


def fit_value_head(
    value: Callable[[Tensor], Tensor],
    params: list[nn.Parameter],
    features: Tensor,
    targets: Tensor,
    steps: int,
    lr: float,
    gen: torch.Generator,
    reduce_grads: Callable[[list[nn.Parameter]], None] | None = None,
    batch: int = 256,
) -> float:
    """``steps`` Adam steps (a fresh state, rate ``lr``) on ``params`` of the squared error ``(value(f) - G)^2`` over
    minibatches of ``batch`` rows of ``features`` (N, d) drawn with ``gen``; ``reduce_grads`` (e.g. the mean over
    ranks) runs on the gradients before each step. Trains in place; returns the last minibatch's loss."""
    if features.shape[0] != targets.shape[0] or features.shape[0] == 0:
        raise ValueError(f"fit_value_head: {features.shape[0]} feature rows for {targets.shape[0]} targets")
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.zeros(())
    with torch.enable_grad():
        for _ in range(steps):
            mb = torch.randint(features.shape[0], (min(batch, features.shape[0]),), generator=gen).to(features.device)
            loss = (value(features[mb]).float() - targets[mb]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if reduce_grads is not None:
                reduce_grads(params)
            opt.step()
    return float(loss.detach())
