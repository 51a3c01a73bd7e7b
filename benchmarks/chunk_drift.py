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

import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.diagnostics.chunk_drift import CHANNELS, TEACHER_ROW, drift_table  # noqa: E402
from mosar.envs.scenes import TASKS  # noqa: E402
from mosar.eval.run import eval_settings  # noqa: E402
from mosar.policy.checkpoint import load_policy, packaged_base  # noqa: E402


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
