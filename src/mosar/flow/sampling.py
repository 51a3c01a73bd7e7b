"""Flow-matching samplers: the deterministic Euler sampler (Eq. A1), the SDE transition (Eq. A2),
its Gaussian log-likelihood (Eq. A3) and the hybrid ODE-SDE rollout sampler (App. B.3).

Convention (openpi / pi0): t = 1 is noise, t = 0 is the action,
``x_t = t * eps + (1 - t) * a`` and the velocity regresses ``eps - a``. Euler integrates from
t = 1 down to t = 0 in N steps of size ``delta = 1 / N``; step ``n`` (0-based) starts at
``t_n = 1 - n / N``.

Shapes: actions and denoising states are ``(B, H, D)``; times are ``(B,)``. Log-probabilities are
*summed* over the H x D dimensions of a chunk (the joint density of the transition, as Eq. A3 writes
it) and always computed in float32, whatever the model's dtype. Summing, not averaging, keeps the
PPO ratio the ratio of transition densities, so the clip range means what Eq. A4 says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

#: ``velocity_fn(x_t: (B, H, D), t: (B,)) -> v: (B, H, D)``
VelocityFn = Callable[[Tensor, Tensor], Tensor]


def interpolate(actions: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """The flow path ``x_t = t * eps + (1 - t) * a`` (Sec. 3, Eq. 2); ``t`` has shape ``(B,)``."""
    tt = t.reshape(-1, *([1] * (actions.dim() - 1))).to(actions.dtype)
    return tt * noise + (1.0 - tt) * actions


def flow_target(actions: Tensor, noise: Tensor) -> Tensor:
    """The velocity regression target ``eps - a`` (Eq. 2, App. B.1)."""
    return noise - actions


def step_times(num_steps: int) -> list[float]:
    """Grid times ``t_n = 1 - n / N`` at which the N Euler steps of Eq. A1 start (1, ..., 1/N)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    return [1.0 - n / num_steps for n in range(num_steps)]


def euler_step(x_t: Tensor, v: Tensor, delta: float) -> Tensor:
    """One deterministic Euler step, ``x_{t-delta} = x_t - delta * v`` (Eq. A1)."""
    return x_t - delta * v


def euler_sample(velocity_fn: VelocityFn, x1: Tensor, num_steps: int) -> Tensor:
    """Deterministic sampler (Eq. A1): integrate the field from ``x_1`` at t = 1 to ``a = x_0``."""
    delta = 1.0 / num_steps
    x = x1
    batch = x1.shape[0]
    for t in step_times(num_steps):
        v = velocity_fn(x, torch.full((batch,), t, dtype=x1.dtype, device=x1.device))
        x = euler_step(x, v, delta)
    return x


def sde_sigma(t: Tensor, noise_level: float, delta: float) -> Tensor:
    """Noise scale ``sigma_t = nu * sqrt(t / (1 - t))`` of Eq. A2.

    At the first grid time t = 1 the ratio is undefined; there (and only there) the denominator
    uses the next grid time ``t - delta`` (App. B.3), so ``sigma_1 = nu * sqrt(N)`` for
    ``delta = 1 / N``.
    """
    t = t.to(torch.float32)
    denom = torch.where(t >= 1.0 - 1e-6, 1.0 - (t - delta), 1.0 - t)
    return noise_level * torch.sqrt(t / denom)


def sde_mean_std(x_t: Tensor, v: Tensor, t: Tensor, delta: float, noise_level: float) -> tuple[Tensor, Tensor]:
    """Mean and std of the Euler-Maruyama transition of Eq. A2 (float32).

    ``mu = x_t - delta * [v + sigma_t^2 / (2 t) * (x_t + (1 - t) v)]`` and
    ``std = sigma_t * sqrt(delta)``; the std has shape ``(B,)``, broadcast over H x D.
    """
    x_t = x_t.to(torch.float32)
    v = v.to(torch.float32)
    t = t.to(torch.float32)
    sigma = sde_sigma(t, noise_level, delta)
    shape = (-1, *([1] * (x_t.dim() - 1)))
    tt, ss = t.reshape(shape), sigma.reshape(shape)
    mean = x_t - delta * (v + ss.pow(2) / (2.0 * tt) * (x_t + (1.0 - tt) * v))
    std = sigma * math.sqrt(delta)
    return mean, std


def gaussian_logprob(x_next: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Log-density of an isotropic Gaussian transition, summed over the chunk (Eq. A3).

    ``log N(x'; mu, s^2 I) = -||x' - mu||^2 / (2 s^2) - (HD / 2) log(2 pi s^2)`` with ``s^2 =
    delta * sigma_t^2``; ``std`` is ``(B,)``. Returns ``(B,)`` in float32.
    """
    x_next = x_next.to(torch.float32)
    mean = mean.to(torch.float32)
    var = std.to(torch.float32).pow(2)
    dims = x_next[0].numel()
    sq = (x_next - mean).pow(2).flatten(1).sum(-1)
    return -sq / (2.0 * var) - 0.5 * dims * torch.log(2.0 * math.pi * var)


@dataclass
class HybridSample:
    """What a hybrid rollout keeps per chunk so PPO can recompute the transition's log-prob.

    Attributes:
        actions: ``(B, H, D)`` the executed action ``x_0``.
        x_t: ``(B, H, D)`` denoising state entering the stochastic step.
        x_next: ``(B, H, D)`` state the stochastic step produced (the MDP "action").
        step_index: ``(B,)`` int64, 0-based index of the stochastic step among the N steps.
        t: ``(B,)`` float32 time at which that step started.
        logp: ``(B,)`` float32 log-prob of ``x_next`` under the rollout policy (Eq. A3).
    """

    actions: Tensor
    x_t: Tensor
    x_next: Tensor
    step_index: Tensor
    t: Tensor
    logp: Tensor


def hybrid_sample(
    velocity_fn: VelocityFn,
    x1: Tensor,
    num_steps: int,
    stochastic_window: int,
    noise_level: float,
    generator: torch.Generator | None = None,
    step_index: Tensor | None = None,
    xi: Tensor | None = None,
    noisy: Tensor | None = None,
) -> HybridSample:
    """Hybrid ODE-SDE sampling for rollouts (App. B.3).

    For each chunk one step index is drawn uniformly among the first ``J = stochastic_window`` of
    the ``N = num_steps`` steps; that step follows the SDE of Eq. A2, all others follow Eq. A1.
    ``step_index`` ``(B,)`` and ``xi`` ``(B, H, D)`` (standard normal), when given, are those draws
    made elsewhere (evaluation draws them per episode) instead of from ``generator``.
    ``noisy`` ``(B,)`` bool, when given: the rows where it is False take no stochastic step (Eq. A1 at
    every step, the deterministic chunk; not in the paper, ``--noisy-chunks``); they come back with
    ``step_index`` -1, ``logp`` 0 and zero ``x_t`` / ``x_next`` / ``t``.
    """
    if not 1 <= stochastic_window <= num_steps:
        raise ValueError(f"stochastic_window must be in [1, {num_steps}], got {stochastic_window}")
    batch = x1.shape[0]
    delta = 1.0 / num_steps
    draw = generator.device if generator is not None else x1.device  # a CPU generator serves a GPU chain too
    if step_index is None:
        step_index = torch.randint(0, stochastic_window, (batch,), generator=generator, device=draw)
    elif step_index.shape != (batch,) or int(step_index.min()) < 0 or int(step_index.max()) >= stochastic_window:
        raise ValueError(f"step_index must be ({batch},) in [0, {stochastic_window}), got {tuple(step_index.shape)}")
    step_index = step_index.to(x1.device)
    if noisy is not None:
        if noisy.shape != (batch,) or noisy.dtype != torch.bool:
            raise ValueError(f"noisy must be a ({batch},) bool tensor, got {tuple(noisy.shape)} {noisy.dtype}")
        step_index = torch.where(noisy.to(x1.device), step_index, torch.full_like(step_index, -1))
    x = x1
    x_before = torch.zeros_like(x1, dtype=torch.float32)
    x_after = torch.zeros_like(x1, dtype=torch.float32)
    logp = torch.zeros(batch, dtype=torch.float32, device=x1.device)
    t_stoch = torch.zeros(batch, dtype=torch.float32, device=x1.device)
    for n, t in enumerate(step_times(num_steps)):
        t_vec = torch.full((batch,), t, dtype=x1.dtype, device=x1.device)
        v = velocity_fn(x, t_vec)
        x_next = euler_step(x, v, delta)
        chosen = step_index == n
        if chosen.any():
            idx = chosen.nonzero(as_tuple=True)[0]
            mean, std = sde_mean_std(x[idx], v[idx], t_vec[idx], delta, noise_level)
            if xi is None:
                z = torch.randn(mean.shape, generator=generator, device=draw, dtype=torch.float32).to(mean.device)
            else:
                z = xi[idx.to(xi.device)].to(device=mean.device, dtype=torch.float32)
            sampled = mean + std.reshape(-1, *([1] * (mean.dim() - 1))) * z
            logp[idx] = gaussian_logprob(sampled, mean, std)
            x_before[idx] = x[idx].to(torch.float32)
            x_after[idx] = sampled
            t_stoch[idx] = t
            x_next = x_next.clone()
            x_next[idx] = sampled.to(x_next.dtype)
        x = x_next
    return HybridSample(actions=x, x_t=x_before, x_next=x_after, step_index=step_index, t=t_stoch, logp=logp)


def transition_logprob(
    velocity_fn: VelocityFn,
    x_t: Tensor,
    x_next: Tensor,
    t: Tensor,
    num_steps: int,
    noise_level: float,
    steps: int | None = None,
) -> Tensor:
    """Re-evaluate the log-prob (Eq. A3) of a stored stochastic transition under the current
    velocity field; differentiable in the field's parameters. Returns ``(B,)`` float32.

    ``steps``: the density of the first ``steps`` control steps of the chunk only (its marginal, the
    transition being isotropic): the steps the env executes before re-planning; None: all H (Eq. A3)."""
    delta = 1.0 / num_steps
    v = velocity_fn(x_t, t)
    mean, std = sde_mean_std(x_t, v, t, delta, noise_level)
    if steps is not None:
        if not 1 <= steps <= x_next.shape[1]:
            raise ValueError(f"steps must be in [1, H={x_next.shape[1]}], got {steps}")
        x_next, mean = x_next[:, :steps], mean[:, :steps]
    return gaussian_logprob(x_next, mean, std)
