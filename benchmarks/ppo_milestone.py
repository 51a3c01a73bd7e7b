"""Issue 12's first milestone: does PPO alone improve the policy on what it is trained on?

PPO on one task under its teacher prompt (``--rl-prompts teacher``), once with the true advantages and
once with each control (random / negated advantages, which must not help), every run from the same
base, seed and layouts; then the base and every run evaluated on the same teacher-prompt episodes
(same layouts and sampler noise) and paired per episode, with the deterministic sampler (the paper's
evaluation) and with the rollouts' hybrid ODE-SDE sampler (what PPO optimises; ``--samplers``). The
milestone: the true-advantage run >= 10 points above the base (deterministic sampler) within <= 30
iterations, the controls not. Printed side by side: rollout success over the first and last five
iterations, and the paired evaluations. Every stage resumes; ``--report-only`` re-prints the table from the
evaluations (which carry their training logs) alone, e.g. from the committed ``results/ppo_milestone/``.

    python benchmarks/ppo_milestone.py --task MustardInRightBin --iterations 30 --lr 2e-6
    python benchmarks/ppo_milestone.py --anchor 1 --expert-only     # the RL step anchored, the expert alone trained
    python benchmarks/ppo_milestone.py --out results/ppo_milestone/plain_s1 --seed 1 --controls random negate --report-only
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.policy.checkpoint import packaged_base  # noqa: E402
from mosar.eval.run import evaluate  # noqa: E402
from mosar.eval.stats import compare  # noqa: E402
from mosar.eval.summary import read_episodes  # noqa: E402
from mosar.method.config import CPU_TRAIN  # noqa: E402
from mosar.method.trainer import train_to_end  # noqa: E402
from mosar.study import pooled_rates  # noqa: E402


def rollout_success(eval_dir: Path) -> list[float]:
    """Rollout success per iteration, from the training log that travels with the evaluation."""
    rows = [json.loads(l) for l in (eval_dir / "train_metrics.jsonl").read_text().splitlines() if l.strip()]
    return [float(r["success"]) for r in rows]  # rollout success of the iteration (all PPO envs use the teacher prompt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="MustardInRightBin")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-6, help="PPO's AdamW rate (cosine over the run)")
    ap.add_argument("--controls", nargs="*", default=["random"], help="advantage controls run beside the true one")
    ap.add_argument("--anchor", type=float, default=0.0, help="rl_anchor beta (KL to the frozen base; 0: none)")
    ap.add_argument("--expert-only", action="store_true", help="the RL step trains the action expert only (rl_freeze language_lora)")
    ap.add_argument("--trials", type=int, default=100, help="teacher-prompt evaluation episodes")
    ap.add_argument("--samplers", nargs="+", default=["euler", "hybrid"], choices=["euler", "hybrid"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=None, help="base (default: the packaged one)")
    ap.add_argument("--out", default="runs/ppo_milestone")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--report-only", action="store_true", help="print the table from OUT's episode files and training logs alone")
    a = ap.parse_args()
    base = a.checkpoint or str(packaged_base())
    extra = {"rl_freeze": ("language_lora",)} if a.expert_only else {}
    if a.anchor:
        extra |= {"rl_anchor": a.anchor, "anchor_scope": "expert" if a.expert_only else "all"}
    root = Path(a.out)
    controls = ["none", *a.controls]
    cfgs = {c: replace(CPU_TRAIN, method="ppo", tasks=(a.task,), envs_per_task=a.envs, rl_prompts="teacher", iterations=a.iterations,
                       baseline_lr=a.lr, advantage_control=c, seed=a.seed, checkpoint=base, out=str(root / c), tensorboard=False,
                       **extra) for c in controls}  # every config validated before any training
    ev = {"euler": root / "eval", "hybrid": root / "eval_hybrid"}
    kw = dict(trials=a.trials, tasks=(a.task,), progress=not a.no_progress, stochastic_window=CPU_TRAIN.stochastic_window,
              noise_level=CPU_TRAIN.noise_level)
    for smp in [] if a.report_only else a.samplers:
        evaluate(base, ["teacher"], str(ev[smp] / "base"), num_steps=CPU_TRAIN.num_denoise_steps, sampler=smp, **kw)
    for c, cfg in {} if a.report_only else cfgs.items():
        train_to_end(cfg, not a.no_progress)
        for smp in a.samplers:
            evaluate(cfg.out, ["teacher"], str(ev[smp] / c), sampler=smp, **kw)
            shutil.copyfile(Path(cfg.out) / "metrics.jsonl", ev[smp] / c / "train_metrics.jsonl")  # the log travels with it
    print(f"\n{a.task}, teacher prompt, {a.iterations} iterations x {a.envs} envs, lr {a.lr:g}, anchor {a.anchor:g}, "
          f"{'expert only' if a.expert_only else 'LoRA + expert'}, seed {a.seed}")
    rates = {smp: {c: pooled_rates({0: read_episodes(ev[smp] / c / "episodes.csv")}, "teacher") for c in ["base", *controls]}
             for smp in a.samplers}
    print(f"{'advantages':<10} {'rollout it 0-4':>15} {'last 5':>8}" + "".join(f" | {smp + ' eval %':>14} {'vs base':>8} {'t':>6}" for smp in a.samplers))
    for c in ["base", *controls]:
        s = rollout_success(ev[a.samplers[0]] / c) if c != "base" else []
        line = f"{'true' if c == 'none' else c:<10} {np.mean(s[:5]) if s else float('nan'):>15.2f} {np.mean(s[-5:]) if s else float('nan'):>8.2f}"
        for smp in a.samplers:
            b, x = rates[smp]["base"], rates[smp][c]
            d = compare(b, x)
            line += f" | {100 * np.mean(list(x.values())):>14.1f} {100 * d.mean_difference:>+8.1f} {d.t_statistic:>6.2f}"
        print(line)
    print(f"(each evaluation: {len(rates[a.samplers[0]]['base'])} teacher-prompt episodes, paired per episode with the base)")


if __name__ == "__main__":
    main()
