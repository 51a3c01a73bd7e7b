"""Behaviour check for refactors: two smoke iterations of every run label (and a few option combinations the
labels do not reach), their metrics without timings written to one JSON; ``--compare A B`` says which differ.

    python benchmarks/label_metrics.py --out /tmp/before.json      # at the old commit
    python benchmarks/label_metrics.py --out /tmp/after.json       # at the new one, same machine
    python benchmarks/label_metrics.py --compare /tmp/before.json /tmp/after.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import replace

from mosar.method.config import RUN_LABELS, train_preset
from mosar.method.trainer import Trainer

#: option combinations outside the labels: the milestone's GRPO, PPO's chunk options, controls
EXTRA = {
    "grpo-milestone": (
        "grpo",
        dict(
            shared_noise=True,
            drop_uniform_groups=True,
            baseline_controller=True,
            scale_max=10.0,
            rollout_waves=2,
            grasp_bonus=0.5,
            rl_freeze=("language_lora",),
            rl_prompts="train",
        ),
    ),
    "grpo-shuffle": ("grpo", dict(advantage_control="shuffle")),
    "ppo-random": ("ppo", dict(advantage_control="random", value_warmup=1)),
    "ppo-chunks": ("ppo", dict(noisy_chunks=1, logp_steps="executed", rollouts_per_state=2, grasp_bonus=0.5)),
    "ppo-negate-teacher": ("ppo", dict(advantage_control="negate", rl_prompts="teacher", probe_per_cell=2)),
    "grpo-fpo-euler": (
        "grpo",
        dict(rl_objective="flow", rollout_sampler="euler", logp_steps="executed", actor_weighting="episode"),
    ),
    "ppo-fpo-positive": ("ppo", dict(rl_objective="flow", flow_loss="mean", actor_advantages="positive")),
    "ppo-critic-crossfit-cap": (
        "ppo",
        dict(
            value_fit_steps=20,
            value_crossfit=True,
            rollouts_per_state=2,
            drift_cap=1e-7,
            baseline_controller=True,
            value_warmup=1,
        ),
    ),
}


def configs():
    """(name, config): the smoke preset at 6 iterations (the auto teacher explores for 3) with each label's method,
    ablation and overrides, then ``EXTRA``'s."""
    for label in RUN_LABELS:
        yield label, train_preset(f"smoke:{label}").override(iterations=6)
    for name, (label, over) in EXTRA.items():
        yield name, train_preset(f"smoke:{label}").override(iterations=6, **over)


def clean(m: dict) -> dict:
    return {k: v for k, v in m.items() if not k.startswith("time/")}


def run_all(out: str, only: list[str] | None) -> None:
    res = {}
    for name, cfg in configs():
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as d:
            tr = Trainer(replace(cfg, out=d, seed=3), progress=False)
            try:
                res[name] = [clean(tr.iteration_step()) for _ in range(2)]
            finally:
                tr.close()
        print(f"{name}: {len(res[name][-1])} keys, {time.perf_counter() - t0:.0f} s", flush=True)
    with open(out, "w") as f:
        json.dump(res, f, indent=1, default=str)


def same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b  # one machine, one commit pair: bit-identical
    return a == b


def compare(pa: str, pb: str) -> int:
    a, b = (json.load(open(p)) for p in (pa, pb))
    bad = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name}: only in {'B' if name not in a else 'A'}")
            bad += 1
            continue
        diffs = [
            f"it{i} {k}: {ma.get(k)!r} vs {mb.get(k)!r}"
            for i, (ma, mb) in enumerate(zip(a[name], b[name]))
            for k in sorted(set(ma) | set(mb))
            if not same(ma.get(k), mb.get(k))
        ]
        print(f"{name}: {'identical' if not diffs else 'DIFFERS'} ({len(a[name][-1])} keys)")
        for d in diffs[:10]:
            print("   ", d)
        bad += bool(diffs)
    print(f"{len(set(a) | set(b)) - bad} identical, {bad} differ")
    return int(bad > 0)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the metrics here")
    ap.add_argument("--only", nargs="*", help="these names only")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    a = ap.parse_args()
    if a.compare:
        sys.exit(compare(*a.compare))
    run_all(a.out, a.only)
