"""Does the RL step climb on a clean reward? PPO and GRPO beside their random-advantage controls.

The trainer's own iteration on real benchmark observations with a synthetic one-chunk reward
(``mosar.method.sanity``: success = the first action's x above the base's 70th percentile at that
observation, so the base scores ~30 %), at the ``cpu`` preset's step size; success scored with the
deterministic sampler. The RL maths is right when true advantages reach >= 90 % within 10 iterations and
random ones stay near the base. Prints one row per iteration and run.

    python benchmarks/rl_sanity.py                      # grpo and ppo, true and random, 16 states x 8, 10 iterations
    python benchmarks/rl_sanity.py --methods grpo --controls none negate --envs 64
    python benchmarks/rl_sanity.py --methods grpo --objectives chain flow   # FPO's ratio from Euler rollouts beside
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.method.config import CPU_TRAIN  # noqa: E402
from mosar.method.sanity import climb  # noqa: E402
from mosar.policy.checkpoint import packaged_base  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="LargerObjectRaisinBoxInBin")
    ap.add_argument("--checkpoint", default=None, help="base (default: the packaged one)")
    ap.add_argument("--methods", nargs="+", default=["grpo", "ppo"], choices=["grpo", "ppo"])
    ap.add_argument("--controls", nargs="+", default=["none", "random"], choices=["none", "random", "negate"])
    ap.add_argument("--envs", type=int, default=128, help="chunks per iteration (states x 8 rollouts)")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/rl_sanity")
    ap.add_argument(
        "--objectives",
        nargs="+",
        default=["chain"],
        choices=["chain", "flow"],
        help="the ratio's likelihood (flow: FPO, from Euler rollouts)",
    )
    a = ap.parse_args()
    print(
        "| method | ratio | advantages | iteration 0 | 2 | 4 | 6 | 8 | 10 | max approx KL | max clip fraction | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for method, objective, control in itertools.product(a.methods, a.objectives, a.controls):
        groups = dict(grpo_group_size=8) if method == "grpo" else dict(rollouts_per_state=8)
        cfg = CPU_TRAIN.override(
            method=method,
            tasks=(a.task,),
            envs_per_task=a.envs,
            advantage_control=control,
            checkpoint=a.checkpoint or str(packaged_base()),
            seed=a.seed,
            out=os.path.join(a.out, f"{method}_{objective}_{control}"),
            rl_objective=objective,
            rollout_sampler="euler" if objective == "flow" else "hybrid",
            **groups,
        )
        t0 = time.perf_counter()
        rows = climb(cfg, a.iterations)
        s = [f"{100 * r['success']:.1f}" for r in rows]
        kl = max(r["approx_kl"] for r in rows[1:])
        cf = max(r["clip_fraction"] for r in rows[1:])
        print(
            f"| {method} | {objective} | {'true' if control == 'none' else control} | {' | '.join(s[0:11:2])} | {kl:.1e} | {cf:.3f} | "
            f"{time.perf_counter() - t0:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
