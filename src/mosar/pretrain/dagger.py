"""DAgger with action chunks (Ross, Gordon & Bagnell 2011) for pretraining the built-in VLA.

The policy rolls out (its open-loop steps of each chunk, deterministic sampler, under the task's specific
instruction); at every state where it re-plans, the scripted expert labels the H-step chunk it would
execute from there: a shadow env is made a copy of the state (``TabletopEnv.copy_state_from``, i.e.
``mj_copyData``), an expert resumes there (``ScriptedExpert.resume``: carrying what is held,
approaching otherwise) and runs closed-loop for H control steps, its actions being the label. The policy's
own chunk is what the real env executes, so the labelled states are the ones the policy visits —
behaviour cloning's compounding error is what DAgger trains away. Each frame carries its own chunk
label (``dagger_chunk``); the frames are labelled with the specific instruction, as recovery frames are.
Everything is a function of (seed, task, env index)."""

from __future__ import annotations


import numpy as np
import torch

from mosar.policy.act import executed_steps, policy_actions
from mosar.pretrain.recovery import policy_rollouts

FRAME_KEYS = ("external", "wrist", "state", "action", "dagger_chunk")


def expert_chunk(shadow, env, horizon: int) -> np.ndarray:
    """The expert's next ``horizon`` actions from ``env``'s current state, run in ``shadow`` (``env`` is
    left as it is); after the episode would end, its last action repeats."""
    from mosar.envs.expert import ScriptedExpert  # startup: MuJoCo loads in the workers

    shadow.copy_state_from(env)
    expert = ScriptedExpert.resume(shadow)
    out = []
    for _ in range(horizon):
        a = expert.act()
        out.append(a)
        if shadow.succeeded or shadow.steps >= shadow.config.time_limit:
            break
        _, _, term, trunc, _ = shadow.step(a, render=False)
        if term or trunc:
            break
    while len(out) < horizon:
        out.append(out[-1])
    return np.stack(out).astype(np.float32)


def dagger_episode(env, shadow, policy, prompt: str, generator: torch.Generator, num_steps: int) -> dict:
    """One episode of the policy; every re-planning state labelled with the expert's chunk. ``success``:
    whether the policy's own episode succeeded (DAgger's rollouts are teacher-instruction rollouts of the
    policy, so each round measures the policy it labels at no extra cost)."""
    obs = env.reset(instruction=prompt)
    k = executed_steps(policy)
    ep: dict[str, list] = {key: [] for key in FRAME_KEYS}
    done = False
    while not done:
        label = expert_chunk(shadow, env, policy.chunk_horizon)
        for key in ("external", "wrist", "state"):
            ep[key].append(obs[key])
        ep["action"].append(label[0])
        ep["dagger_chunk"].append(label)
        batch = {key: obs[key][None] for key in ("external", "wrist", "state")}
        chunk = policy_actions(policy, batch, [prompt], [generator], num_steps)[0][:k]
        obs, _, term, trunc, _ = env.step_chunk(chunk)
        done = term or trunc
    return {**{key: np.stack(v) for key, v in ep.items()}, "success": bool(env.succeeded)}


def collect_dagger_job(args) -> dict:
    """A worker's share of the DAgger frames: ``(task, env indices, PretrainConfig)``."""
    task, indices, cfg = args

    def episode(env, make_env, policy, prompt, gen):
        return dagger_episode(env, make_env(render=False), policy, prompt, gen, cfg.recovery.recovery_num_steps)

    return policy_rollouts(
        task,
        indices,
        cfg,
        cfg.dagger.dagger_policy or cfg.init,
        cfg.dagger.dagger_seed,
        13,
        episode,
        FRAME_KEYS,
        successes_only=False,
    )
