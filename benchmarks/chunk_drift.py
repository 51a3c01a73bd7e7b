"""Where does an RL-trained policy's chunk move away from the base's? Per action channel, split by
whether the gripper holds the task's object.

The base rolls out deterministically (Euler, its open-loop steps) on a task's evaluation layouts under
its training prompts; at every re-planning state, the base's and each run's deterministic chunk are
computed from the same x_1. Printed per run: the mean |change| and the signed mean of the executed steps' targets per channel
(x, y, z in cm, yaw in degrees, grip in command units of [-1, 1]) at states where the object is held and not,
and at held states the base's and the run's mean gripper command with the share of states where the
run's command opens by more than 0.05 (the study's RL runs drop more objects: is it the grip?).

    python benchmarks/chunk_drift.py --runs runs/study_v9/runs/ppo_s0 runs/study_v9/runs/opsd-s_s0 --episodes 8
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.data import task_prompts  # noqa: E402
from mosar.envs.outcomes import held  # noqa: E402
from mosar.envs.scenes import TASKS  # noqa: E402
from mosar.envs.tabletop import WORKSPACE_HIGH, WORKSPACE_LOW, TabletopEnv  # noqa: E402
from mosar.eval.run import eval_settings  # noqa: E402
from mosar.policy.act import executed_steps, policy_actions  # noqa: E402
from mosar.policy.checkpoint import load_policy, packaged_base  # noqa: E402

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default=str(packaged_base()))
    ap.add_argument("--runs", nargs="*", default=[], help="policy or training-run directories to compare")
    ap.add_argument("--teacher-row", action="store_true", help="add the base under each task's teacher prompt as a row")
    ap.add_argument(
        "--instruction",
        choices=["vague", "default", "specific"],
        default=None,
        help="compare under this Table A4 instruction of each task (default: the base's training prompt of the episode)",
    )
    ap.add_argument(
        "--tasks",
        nargs="+",
        default=["SauceBottlesCrate", "MustardInRightBin", "LargerObjectRaisinBoxInBin", "BowlStackingLeftOnRight"],
    )
    ap.add_argument("--episodes", type=int, default=8, help="base episodes per task (layouts 0..N-1 of --seed)")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    if not args.runs and not args.teacher_row:
        raise SystemExit("nothing to compare: give --runs and/or --teacher-row")
    for t in args.tasks:
        if t not in TASKS:
            raise SystemExit(f"unknown task {t!r}")
    torch.set_num_threads(1)
    base = load_policy(args.base).eval()
    runs = {r: load_policy(r).eval() for r in args.runs}  # every path fails now, before any rollout
    num_steps, env_cfg = eval_settings(args.base, base)
    table = drift_table(
        base,
        runs,
        args.tasks,
        args.episodes,
        args.seed,
        num_steps,
        env_cfg,
        log=lambda m: print(m, flush=True),
        teacher_row=args.teacher_row,
        instruction=args.instruction,
    )
    under = (
        f"under each task's {args.instruction} instruction"
        if args.instruction
        else "under the episode's training prompt"
    )
    print(
        f"\n{table['states']} states ({table['held']} held); mean |change| of the executed steps' targets per channel, {under}"
    )
    print(f"{'run':<40} {'state':<16} " + " ".join(f"{c:>6}" for c in CHANNELS) + "   grip base -> run   opens > 0.05")
    for r in [*runs, *([TEACHER_ROW] if args.teacher_row else [])]:
        for name in ("held", "held, signed", "not held", "not held, signed"):
            if name in table[r]:
                line = f"{r[-40:]:<40} {name:<16} " + " ".join(
                    f"{v:+6.3f}" if "signed" in name else f"{v:6.3f}" for v in table[r][name]
                )
                if name == "held":
                    gb, gr, opens = table[r]["grip"]
                    line += f"   {gb:+.3f} -> {gr:+.3f}   {100 * opens:.1f} %"
                print(line)


if __name__ == "__main__":
    main()
