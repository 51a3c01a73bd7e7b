"""Success-filtered self-imitation for pretraining the built-in VLA (filtered behaviour cloning on the
policy's own successful rollouts: Oh et al. 2018, "Self-Imitation Learning"; the "filtered BC" of
Chen et al. 2021 and the grow-and-improve loop of ReST, Gulcehre et al. 2023).

The policy rolls out under the task's specific (teacher) instruction, its chunks drawn with the hybrid
ODE-SDE sampler of the rollouts (App. B.3: one stochastic step in the first ``window`` of ``num_steps``
Euler steps, noise level ``noise``), so that episodes differ from its deterministic behaviour. Only the
episodes that **succeed** are kept, every control step of them, labelled with the actions the env
executed (the H-step chunks are built from them as for expert demonstrations): training on them moves
the deterministic policy towards the variations that worked, at the states the policy itself visits
(behaviour cloning's compounding error lives there; DAgger relabels those states with the expert,
this keeps the policy's own successful actions). The frames carry the specific instruction, as
recovery and DAgger frames do. Every rollout's success is kept (``episode_success``): the collection
measures the exploring policy at no extra cost. Everything is a function of (seed, task, env index)."""

from __future__ import annotations

import numpy as np
import torch

from mosar.policy.act import executed_steps, policy_actions
from mosar.pretrain.recovery import policy_rollouts

FRAME_KEYS = ("external", "wrist", "state", "action")


def self_episode(
    env, policy, prompt: str, generator: torch.Generator, num_steps: int, window: int, noise: float
) -> dict:
    """One episode of ``policy`` (its open-loop steps of each chunk); ``noise`` 0 is the deterministic
    sampler, else the hybrid sampler with ``(window, noise)``. Returns every frame with the action
    executed there and ``success``."""
    obs = env.reset(instruction=prompt)
    k = executed_steps(policy)
    sde = (window, noise) if noise > 0 else None
    ep: dict[str, list] = {key: [] for key in FRAME_KEYS}
    done = False
    while not done:
        batch = {key: obs[key][None] for key in ("external", "wrist", "state")}
        chunk = policy_actions(policy, batch, [prompt], [generator], num_steps, sde=sde)[0][:k]
        for a in chunk:
            for key in ("external", "wrist", "state"):
                ep[key].append(obs[key])
            ep["action"].append(a.astype(np.float32))
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
            if done:
                break
    return {**{key: np.stack(v) for key, v in ep.items()}, "success": bool(env.succeeded)}


def collect_self_job(args) -> dict:
    """A worker's share of the self-imitation frames: ``(task, env indices, PretrainConfig)``; the
    successful episodes' frames, and every episode's success."""
    task, indices, cfg = args

    def episode(env, make_env, policy, prompt, gen):
        return self_episode(
            env,
            policy,
            prompt,
            gen,
            cfg.recovery.recovery_num_steps,
            cfg.self_imitation.self_window,
            cfg.self_imitation.self_noise,
        )

    return policy_rollouts(
        task,
        indices,
        cfg,
        cfg.self_imitation.self_policy or cfg.init,
        cfg.self_imitation.self_seed,
        17,
        episode,
        FRAME_KEYS,
        successes_only=True,
    )
