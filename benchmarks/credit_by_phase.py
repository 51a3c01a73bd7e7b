"""Where a critic's per-chunk credit lands: on a ``grad_signal.py`` pool (base rollouts), the cross-fitted critic's
normalised GAE advantages by the chunk's distance to its episode's end and the episode's outcome, the share of the
positive advantage mass each phase holds, and the mean gripper command (+1 closed, -1 open) of the executed steps of
the chunks that the positive advantages pull toward, against all chunks'.

    python benchmarks/credit_by_phase.py runs/grad_signal_flow/pool_J3_euler_k8_w4x128.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from grad_signal import critic_advantages  # noqa: E402

from mosar.policy.checkpoint import load_policy, packaged_base  # noqa: E402

PHASES = (("last chunk", 0, 0), ("2nd-3rd from the end", 1, 2), ("4th-8th from the end", 3, 7), ("earlier", 8, 10**6))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pool", help="a pool file that benchmarks/grad_signal.py wrote")
    ap.add_argument("--checkpoint", default=None, help="the pool's base (default: the packaged one)")
    ap.add_argument("--critic-steps", type=int, default=2000)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--gae-lambda", type=float, default=0.95)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--executed", type=int, default=4, help="executed steps per chunk (the gripper's mean over them)")
    a = ap.parse_args()
    policy = load_policy(a.checkpoint or str(packaged_base()))
    policy.eval()
    pool = torch.load(a.pool, weights_only=False)
    adv, ev = critic_advantages(policy, pool, a.gamma, a.gae_lambda, a.critic_steps, a.seed)
    ep = pool["episode"].numpy()
    to_end = pool["chunks"][ep] - 1 - pool["chunk"].numpy()
    succ = pool["success"][ep] > 0.5
    grip = pool["actions"][:, : a.executed, -1].mean(1).numpy()
    adv = adv.numpy()
    pos = np.clip(adv, 0, None)
    print(f"pool: {len(pool['success'])} episodes, {len(adv)} chunks; critic explained variance {ev:.3f}")
    print("\n| episode | phase | chunks | mean advantage | share of the positive mass | mean gripper |")
    print("|---|---|---|---|---|---|")
    for label, ok in (("success", succ), ("failure", ~succ)):
        for name, lo, hi in PHASES:
            m = ok & (to_end >= lo) & (to_end <= hi)
            print(
                f"| {label} | {name} | {int(m.sum())} | {adv[m].mean():+.3f} | {pos[m].sum() / pos.sum():.1%} |"
                f" {grip[m].mean():+.3f} |"
            )
    w = pos / pos.sum()
    print(
        f"\nmean gripper command: all chunks {grip.mean():+.3f}; weighted by the positive advantages {float(w @ grip):+.3f}"
        f"; by the negative ones {float((np.clip(-adv, 0, None) / np.clip(-adv, 0, None).sum()) @ grip):+.3f}"
    )


if __name__ == "__main__":
    main()
