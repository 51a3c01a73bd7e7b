"""Acting with a policy: observations to tensors, deterministic (or hybrid) action chunks, and how many
steps of a chunk run before re-planning. The trainer, the evaluator, the server and the env tools all
act through these (a layer below them)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from mosar.policy.device import autocast, policy_device, to_device
from mosar.policy.interface import sample_actions, sample_actions_hybrid


def obs_to_torch(obs: dict, cameras: Sequence[str], index: np.ndarray | None = None) -> tuple[dict, torch.Tensor]:
    sel = slice(None) if index is None else index
    images = {c: torch.from_numpy(np.ascontiguousarray(obs[c][sel])) for c in cameras}
    return images, torch.from_numpy(np.ascontiguousarray(obs["state"][sel]))


@torch.no_grad()
def policy_actions(
    policy,
    obs: dict,
    prompts: list[str],
    generator,
    num_steps: int,
    index: np.ndarray | None = None,
    noise: torch.Tensor | None = None,
    sde: tuple[int, float] | None = None,
) -> np.ndarray:
    """Deterministic (Euler) action chunks ``(B, H, D)`` for the selected envs, clipped to [-1, 1].
    ``generator`` is one ``torch.Generator`` for the batch or a list with one per selected env;
    ``noise`` (B, H, D), when given, is the x_1 instead. A remote policy (``mosar.serve.RemotePolicy``)
    gets the same x_1 sent along with each observation. ``sde`` = (J, nu): the chunks come from the
    rollouts' hybrid ODE-SDE sampler instead (App. B.3; a diagnostic, the paper evaluates with Euler),
    its step index and Gaussian draw taken from each env's own generator after x_1."""
    shape = (policy.chunk_horizon, policy.action_dim)
    b = len(prompts)
    gens = generator if isinstance(generator, (list, tuple)) else None
    if noise is None:
        if gens is not None:
            noise = torch.stack([torch.randn(shape, generator=g) for g in gens])
        else:
            noise = torch.randn((b, *shape), generator=generator)
    if sde is not None:
        if getattr(policy, "is_remote", False) or gens is None:
            raise ValueError("the hybrid sampler needs a local policy and one generator per env")
        window = int(sde[0])
        step_index = torch.cat([torch.randint(0, window, (1,), generator=g) for g in gens])
        xi = torch.stack([torch.randn(shape, generator=g) for g in gens])
    if getattr(policy, "is_remote", False):
        sel = slice(None) if index is None else index
        return policy.remote_actions({k: obs[k][sel] for k in (*policy.cfg.cameras, "state")}, prompts, noise.numpy())
    device = policy_device(policy)
    images, state, noise = to_device(
        *obs_to_torch(obs, policy.cfg.cameras, index), noise, device=device
    )  # one transfer in
    with autocast(device):
        prefix = policy.encode_prefix(policy.encode_vision(images), state, prompts)
        if sde is None:
            actions = sample_actions(policy, prefix, noise, num_steps)
        else:
            actions = sample_actions_hybrid(
                policy, prefix, noise, num_steps, window, float(sde[1]), step_index=step_index, xi=xi.to(device)
            ).actions
    return actions.float().clamp(-1, 1).cpu().numpy()


def executed_steps(policy, override: int | None = None) -> int:
    """How many steps of each chunk run before the policy re-plans (the open-loop horizon): the
    override, else the policy's own (``open_loop_steps``), else the whole chunk H."""
    h = int(policy.chunk_horizon)
    k = int(override) if override else int(getattr(policy, "open_loop_steps", h) or h)
    if not 1 <= k <= h:
        raise ValueError(f"open-loop steps must be in [1, H={h}], got {k}")
    return k
