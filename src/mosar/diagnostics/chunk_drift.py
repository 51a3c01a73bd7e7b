"""Where does a policy's chunk move away from the base's? At the base's re-planning states (the base rolling
out deterministically on a task's evaluation layouts), the base's and each policy's deterministic chunks from
the same x_1, compared per action channel (x, y, z in cm, yaw in degrees, grip in command units), split by
whether the gripper holds the task's object. Driven by ``benchmarks/chunk_drift.py``; the states are also
``mosar.diagnostics.distill_drift``'s."""

from __future__ import annotations

import numpy as np
import torch

from mosar.data import task_prompts
from mosar.envs.outcomes import held
from mosar.envs.scenes import TASKS
from mosar.envs.tabletop import WORKSPACE_HIGH, WORKSPACE_LOW, TabletopEnv
from mosar.policy.act import executed_steps, policy_actions


CHANNELS = ("x cm", "y cm", "z cm", "yaw °", "grip")
#: normalised unit -> cm (x, y, z), degrees (yaw), command units (grip): the actions are absolute targets
SCALE = np.concatenate(
    [100 * (WORKSPACE_HIGH - WORKSPACE_LOW)[:3] / 2, [np.degrees((WORKSPACE_HIGH - WORKSPACE_LOW)[3] / 2), 1.0]]
)


def probe_states(
    policy, task: str, episodes: int, seed: int, num_steps: int, env_cfg
) -> tuple[list, list, list, list, np.ndarray]:
    """The base's re-planning states (observation batch of one, prompt, x_1), whether it held the object
    there, and the executed steps of the chunk it computed there (the reference the runs are compared with)."""
    prompts = [p.text for p in task_prompts(task).train]
    obs_list, prompt_list, noise_list, holding, executed = [], [], [], [], []
    k = executed_steps(policy)
    for i in range(episodes):
        prompt = prompts[i % len(prompts)]
        env = TabletopEnv(task, env_cfg, seed=seed, env_index=i)
        gen = torch.Generator().manual_seed(1000 * seed + i)
        try:
            obs, done = env.reset(instruction=prompt), False
            while not done:
                batch = {key: obs[key][None].copy() for key in ("external", "wrist", "state")}
                noise = torch.randn((1, policy.chunk_horizon, policy.action_dim), generator=gen)
                obs_list.append(batch), prompt_list.append(prompt), noise_list.append(noise)
                holding.append(any(held(env, n) for n in TASKS[task].pick))
                chunk = policy_actions(policy, batch, [prompt], gen, num_steps, noise=noise)[0][:k]
                executed.append(chunk)
                for a in chunk:
                    obs, _, term, trunc, _ = env.step(a)
                    done = term or trunc
                    if done:
                        break
        finally:
            env.close()
    return obs_list, prompt_list, noise_list, holding, np.stack(executed)


def chunks(policy, states, num_steps: int, prompt: str | None = None) -> np.ndarray:
    """The policy's executed steps at each state from its x_1, under the state's prompt (or ``prompt``)."""
    k = executed_steps(policy)
    return np.stack(
        [policy_actions(policy, o, [prompt or p], None, num_steps, noise=x)[0][:k] for o, p, x in zip(*states)]
    )


#: the row of the base under its task's teacher prompt (Table A4's specific instruction): the frozen teacher's target
TEACHER_ROW = "base, teacher prompt"


def drift_table(
    base,
    runs: dict,
    tasks,
    episodes: int,
    seed: int,
    num_steps: int,
    env_cfg,
    log=print,
    teacher_row: bool = False,
    instruction: str | None = None,
) -> dict:
    """{run: {"held" | "not held": per-channel mean |change| (SCALE units)}, plus "grip" at held states:
    (base's mean command, run's mean command, share of states where the run's opens by > 0.05)}.
    ``teacher_row`` adds the row ``TEACHER_ROW``: the base itself under the task's teacher prompt at the same
    states and x_1 (where distillation from the frozen base pulls the training prompts' chunks).
    ``instruction`` (a Table A4 key: vague, default, specific) compares the runs and the base under that
    instruction of the task instead of the episode's training prompt (OPSD-S distils the vague one)."""
    runs = {**runs, TEACHER_ROW: base} if teacher_row else dict(runs)
    per_run: dict[str, list] = {r: [] for r in runs}
    base_all, hold_all = [], []
    for task in tasks:
        states = probe_states(base, task, episodes, seed, num_steps, env_cfg)
        fixed = TASKS[task].instructions[instruction] if instruction else None
        # the reference: the base's chunks computed while it acted, or under the fixed instruction
        base_all.append(chunks(base, states[:3], num_steps, fixed) if fixed else states[4])
        hold_all.append(np.asarray(states[3]))
        for r, pol in runs.items():
            prompt = TASKS[task].instructions["specific"] if r == TEACHER_ROW else fixed
            per_run[r].append(chunks(pol, states[:3], num_steps, prompt))
        log(f"{task}: {len(states[3])} states, held at {100 * np.mean(states[3]):.0f} %")
    ref, hold = np.concatenate(base_all), np.concatenate(hold_all)
    table = {"states": len(hold), "held": int(hold.sum())}
    for r in runs:
        got = np.concatenate(per_run[r])
        row = {
            name: np.abs(got[sel] - ref[sel]).mean(axis=(0, 1)) * SCALE
            for name, sel in (("held", hold), ("not held", ~hold))
            if sel.any()
        }
        for name, sel in (("held, signed", hold), ("not held, signed", ~hold)):  # a direction shared by the states
            if sel.any():
                row[name] = (got[sel] - ref[sel]).mean(axis=(0, 1)) * SCALE
        if hold.any():
            row["grip"] = (
                float(ref[hold][..., 4].mean()),
                float(got[hold][..., 4].mean()),
                float(np.mean((ref[hold][..., 4] - got[hold][..., 4]) > 0.05)),
            )
        table[r] = row
    return table
