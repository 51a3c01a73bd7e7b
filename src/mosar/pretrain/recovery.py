"""Recovery demonstrations (issue 12, part 4): the base policy acts for a while, then the scripted
expert takes over and finishes the episode; only the expert's part is kept.

Behaviour cloning from clean expert demonstrations never shows the policy how to get out of the
states it drifts into (a grasp that slid off, a gripper closed beside the bottle). Here a policy rolls
out under the task's teacher (specific) instruction with the deterministic sampler; the expert
shadows it from the first step (``act()`` is called every control step, so its phase follows the
state), and at a random control step ``T`` it takes control. The frames from ``T`` on are labelled with
the expert's own actions along the expert's own trajectory, so their H-step chunks are consistent
(a DAgger-style relabelling of the policy's states with the expert's future would not be). Episodes
the expert does not finish, or that end before ``T``, are dropped. Everything is a function of
(seed, task, env index)."""

from __future__ import annotations

import os

import numpy as np
import torch

from mosar.envs.scenes import TASKS
from mosar.policy.act import executed_steps, policy_actions
from mosar.policy.checkpoint import load_policy

FRAME_KEYS = ("external", "wrist", "state", "action")


def recovery_episode(
    env, expert, policy, prompt: str, takeover: int, generator: torch.Generator, num_steps: int
) -> dict | None:
    """One episode: ``policy`` acts (its open-loop steps of each chunk) until control step ``takeover``, then ``expert``.
    Returns the expert's frames from the takeover on, or None when the episode did not end in
    success after the takeover."""
    obs = env.reset(instruction=prompt)
    ep: dict[str, list] = {k: [] for k in FRAME_KEYS}
    step, done, chunk = 0, False, []
    while not done:
        label = expert.act()  # shadowing: the expert's phase follows the state even while the policy acts
        if step >= takeover:
            for k in ("external", "wrist", "state"):
                ep[k].append(obs[k])
            ep["action"].append(label.astype(np.float32))
            action = label
        else:
            if not chunk:
                batch = {k: obs[k][None] for k in ("external", "wrist", "state")}
                chunk = list(
                    policy_actions(policy, batch, [prompt], [generator], num_steps)[0][: executed_steps(policy)]
                )
            action = chunk.pop(0)
        obs, _, term, trunc, _ = env.step(action)
        step += 1
        done = term or trunc
    if not ep["action"] or not env.succeeded:
        return None
    return {k: np.stack(v) for k, v in ep.items()}


def policy_worker(task: str, cfg, policy_path: str):
    """A demonstration worker's set-up when a policy acts (recovery, DAgger): one thread, the policy in
    eval mode, the task's specific instruction, the env settings of the run."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    from mosar.envs.tabletop import EnvConfig  # startup: MuJoCo loads in the workers, not with the CLI

    policy = load_policy(policy_path)
    policy.eval()
    return (
        policy,
        TASKS[task].instructions["specific"],
        EnvConfig(image_size=cfg.vla.image_size, time_limit=cfg.demos.time_limit, suite=cfg.suite),
    )


def worker_share(task: str, frames: dict[str, list], lengths: list[int], tried: int) -> dict:
    """One worker's episodes as the arrays ``collect_demos`` merges."""
    out = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in frames.items()}
    out.update(task=task, lengths=np.asarray(lengths, dtype=np.int64), tried=tried)
    return out


def policy_rollouts(
    task: str,
    indices: list[int],
    cfg,
    policy_path: str,
    seed: int,
    salt: int,
    episode,
    keys: tuple[str, ...],
    successes_only: bool,
) -> dict:
    """A worker's share of a policy's rollouts (DAgger, self-imitation): for each env index, ``episode(env, make_env,
    policy, prompt, generator)`` returns the frames under ``keys`` and ``success`` (``env`` is that index's env,
    seed ``seed``, closed afterwards; ``make_env(render)`` makes another; the generator is seeded from
    ``(seed, index, salt)``). The frames of
    every episode are kept, or of the successful ones alone; every episode's success is returned."""
    policy, prompt, env_cfg = policy_worker(task, cfg, policy_path)
    from mosar.envs.tabletop import TabletopEnv  # startup: MuJoCo loads in the workers

    frames: dict[str, list] = {key: [] for key in keys}
    lengths, successes = [], []
    for i in indices:
        make = lambda render=True, i=i: TabletopEnv(task, env_cfg, seed=seed, env_index=i, render=render)
        gen = torch.Generator().manual_seed(int(np.random.default_rng([seed, i, salt]).integers(0, 2**31)))
        env = make()
        try:
            ep = episode(env, make, policy, prompt, gen)
        finally:
            env.close()
        successes.append(ep["success"])
        if ep["success"] or not successes_only:
            for key in keys:
                frames[key].append(ep[key])
            lengths.append(len(ep["action"]))
    return {**worker_share(task, frames, lengths, len(indices)), "episode_success": np.asarray(successes, dtype=bool)}


def collect_recovery_job(args) -> dict:
    """A worker's share of the recovery demonstrations: ``(task, env indices, PretrainConfig)``."""
    task, indices, cfg = args
    policy, prompt, env_cfg = policy_worker(task, cfg, cfg.recovery.recovery_policy or cfg.init)
    from mosar.envs.expert import ScriptedExpert  # startup
    from mosar.envs.tabletop import TabletopEnv  # startup

    frames: dict[str, list] = {k: [] for k in FRAME_KEYS}
    lengths = []
    for i in indices:
        env = TabletopEnv(task, env_cfg, seed=cfg.recovery.recovery_seed, env_index=i)
        rng = np.random.default_rng([cfg.recovery.recovery_seed, i, 11])
        takeover = int(rng.integers(0, cfg.recovery.recovery_max_takeover + 1))
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**31)))
        ep = recovery_episode(env, ScriptedExpert(env), policy, prompt, takeover, gen, cfg.recovery.recovery_num_steps)
        env.close()
        if ep is not None:
            for k in FRAME_KEYS:
                frames[k].append(ep[k])
            lengths.append(len(ep["action"]))
    return worker_share(task, frames, lengths, len(indices))
