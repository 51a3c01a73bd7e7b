"""Where a base lets go of what it carries: the placement probe behind the bowl task's failures.

Teacher-prompt episodes of one task (deterministic sampler with an evaluation's Euler steps, the
checkpoint's own suite and open-loop horizon); for each, whether the weld ever engaged, and where the TCP was (x, y) when it first let go:
its distance to the goal object's position in that layout and to the goal object's default position.
A base that reads the scene places near the first; one that ignores it, near the second.

    python benchmarks/bowl_release.py --checkpoint runs/base_v7d/base --task BowlStackingLeftOnRight --episodes 20
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.envs.scenes import TASKS  # noqa: E402
from mosar.envs.tabletop import TabletopEnv, env_config_for  # noqa: E402
from mosar.eval.run import eval_settings  # noqa: E402
from mosar.policy.act import executed_steps, policy_actions  # noqa: E402
from mosar.policy.checkpoint import load_policy  # noqa: E402


def episode(
    policy, task: str, env_index: int, noise_seed: int, suite: str = "", seed: int = 7, num_steps: int = 10
) -> dict:
    spec = TASKS[task]
    goal = spec.goal.target
    env = TabletopEnv(task, env_config_for(policy, suite=suite), seed=seed, env_index=env_index)
    default = np.asarray(env.spec(goal).pos)
    obs = env.reset()
    start = env.object_position(goal)[:2].copy()
    gen = torch.Generator().manual_seed(noise_seed)
    k, done, held, released = executed_steps(policy), False, False, None
    while not done:
        chunk = policy_actions(
            policy,
            {c: np.asarray(obs[c])[None] for c in ("external", "wrist", "state")},
            [spec.instructions["specific"]],
            gen,
            num_steps,
        )[0]
        for a in chunk[:k]:
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
            if env.attached is not None:
                held = True
            elif held and released is None:
                released = env.tcp_position()[:2].copy()
            if done:
                break
    out = {
        "success": bool(env.succeeded),
        "grasped": held,
        "released": released is not None,
        "goal_offset": float(np.linalg.norm(start - default)),
    }
    if released is not None:
        out |= {
            "to_goal": float(np.linalg.norm(released - start)),
            "to_default": float(np.linalg.norm(released - default)),
        }
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", default="BowlStackingLeftOnRight")
    ap.add_argument("--episodes", type=int, default=20, help="env indices 0-9 in turn, noise seeds 0..N-1")
    ap.add_argument("--suite", default="", help="default: the checkpoint's own")
    ap.add_argument(
        "--seed", type=int, default=7, help="layout seed (7: the calibration's first; 1000: the demonstrations')"
    )
    a = ap.parse_args()
    if a.task not in TASKS:
        raise SystemExit(f"unknown task {a.task!r}; tasks: {', '.join(TASKS)}")
    torch.set_num_threads(1)
    policy = load_policy(a.checkpoint).eval()
    num_steps, _ = eval_settings(a.checkpoint, policy)  # the Euler steps an evaluation of it would use
    rows = [episode(policy, a.task, i % 10, i, a.suite, a.seed, num_steps) for i in range(a.episodes)]
    rel = [r for r in rows if r["released"]]
    print(
        f"{a.task}, {a.episodes} teacher episodes of {a.checkpoint} (layout seed {a.seed}): {sum(r['success'] for r in rows)} succeed, "
        f"{sum(not r['grasped'] for r in rows)} never grasp, {sum(r['grasped'] and not r['released'] for r in rows)} "
        f"grasp and never let go, {len(rel)} let go ({sum(r['success'] for r in rel)} of them succeed)"
    )
    if rel:
        print(
            f"  where they let go (TCP x, y): {100 * np.mean([r['to_goal'] for r in rel]):.1f} cm from the goal object, "
            f"{100 * np.mean([r['to_default'] for r in rel]):.1f} cm from its default position; the layouts move it "
            f"{100 * np.mean([r['goal_offset'] for r in rows]):.1f} cm from the default on average"
        )


if __name__ == "__main__":
    main()
