"""One training iteration of MOSAR against PPO on the same rollout, with the time split.

Both methods collect a rollout with the same seed from the same base (hence the same episodes),
then run their update phase; the script prints each split and the ratio MOSAR / PPO.
Target on this 2-core machine: MOSAR / PPO <= 1.5 (the paper's extra cost is the teacher targets
and the distillation steps).

Usage: .venv/bin/python benchmarks/iteration_cost.py --checkpoint runs/base/base [--preset cpu]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile


def main() -> None:
    from mosar.method.config import train_preset
    from mosar.method.trainer import Trainer

    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--workers", type=int, default=0)
    args = p.parse_args()
    base = train_preset(args.preset)
    rows = {}
    for method in ("ppo", "mosar"):
        out = tempfile.mkdtemp(prefix=f"iter_cost_{method}_")
        cfg = base.override(
            method=method,
            checkpoint=args.checkpoint,
            out=out,
            iterations=1,
            tensorboard=False,
            workers=args.workers,
        )
        tr = Trainer(cfg, progress=False)
        try:
            rows[method] = tr.iteration_step()
        finally:
            tr.close()
            shutil.rmtree(out, ignore_errors=True)
    keys = ("time/rollout", "time/rl", "time/teacher_targets", "time/distill", "time/total")
    print(
        f"preset {args.preset}: {base.rollout.envs_per_task * len(base.tasks)} envs, {base.rollout.episode_chunks} chunks, "
        f"{base.rl.epochs} epochs x {base.rl.num_minibatches} minibatches"
    )
    print(f"{'method':8s} {'samples':>8s} " + " ".join(f"{k.split('/')[1]:>16s}" for k in keys))
    for m, r in rows.items():
        print(f"{m:8s} {r['samples']:8d} " + " ".join(f"{r[k]:16.1f}" for k in keys))
    ratio = rows["mosar"]["time/total"] / rows["ppo"]["time/total"]
    upd = (rows["mosar"]["time/total"] - rows["mosar"]["time/rollout"]) / max(
        rows["ppo"]["time/total"] - rows["ppo"]["time/rollout"], 1e-9
    )
    print(f"MOSAR / PPO iteration time: {ratio:.2f} (target <= 1.5); update phase alone: {upd:.2f}")


if __name__ == "__main__":
    main()
