"""Which parameter group's post-training change costs a protocol (issue 12): the base with *one* group
taken from a trained run, evaluated on the same layouts, instructions and sampler noise as the base,
paired against it (and against the trained run when its evaluation is given).

    python benchmarks/group_swap.py results/study/runs/ppo_s0 --protocols ood trained \
        --base-eval results/study/eval/base --run-eval results/study/eval/ppo_s0
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from mosar.policy.checkpoint import packaged_base  # noqa: E402
from mosar.eval.run import evaluate  # noqa: E402
from mosar.eval.stats import compare, per_prompt_rates  # noqa: E402
from mosar.policy.checkpoint import load_policy, save_policy  # noqa: E402
from mosar.eval.study_report import pairing_key  # noqa: E402


def swapped(base: str, run: str, group: str, out: Path) -> Path:
    """``out``: the base checkpoint with ``group``'s parameters copied from ``run``."""
    pol, trained = load_policy(base), load_policy(run)
    theirs = dict(trained.named_parameters())
    names = {id(p): n for n, p in pol.named_parameters()}
    with torch.no_grad():
        for p in pol.parameter_groups()[group]:
            p.copy_(theirs[names[id(p)]])
    return save_policy(out, pol, {"group_swap": f"{base} with {group} from {run}"})


def rates(episodes: Path, protocol: str) -> dict:
    rows = [r | {"success": float(r["success"])} for r in csv.DictReader(episodes.open()) if r["protocol"] == protocol]
    return per_prompt_rates(rows, pairing_key(protocol))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", help="a mosar train run directory (its latest iteration) or a policy directory")
    ap.add_argument("--base", default=None, help="base checkpoint (default: the packaged base)")
    ap.add_argument("--groups", nargs="+", default=["language_lora", "expert"])
    ap.add_argument("--protocols", nargs="+", default=["ood"])
    ap.add_argument("--base-eval", default=None, help="the base's evaluation directory (else it is evaluated here)")
    ap.add_argument("--run-eval", default=None, help="the trained run's evaluation directory (optional)")
    ap.add_argument("--out", default="runs/group_swap")
    args = ap.parse_args()
    base = args.base or str(packaged_base())
    out = Path(args.out)
    base_eval = Path(args.base_eval) if args.base_eval else out / "eval_base"
    if not args.base_eval:
        evaluate(base, tuple(args.protocols), str(base_eval))
    evals = {}
    for g in args.groups:
        ckpt = swapped(base, args.run, g, out / f"base+{g}")
        evaluate(str(ckpt), tuple(args.protocols), str(out / f"eval_{g}"))
        evals[f"base + run's {g}"] = out / f"eval_{g}" / "episodes.csv"
    if args.run_eval:
        evals["trained run"] = Path(args.run_eval) / "episodes.csv"
    print(f"\n{args.run}: base with one group from the run, paired against the base (points, paired t)\n")
    print(f"{'checkpoint':32s} " + " ".join(f"{p:>26s}" for p in args.protocols))
    for name, path in evals.items():
        cells = []
        for p in args.protocols:
            b, r = rates(base_eval / "episodes.csv", p), rates(path, p)
            c = compare(b, r)
            cells.append(
                f"{100 * sum(r.values()) / len(r):5.1f} % ({100 * c.mean_difference:+5.1f}, t {c.t_statistic:+.2f})"
            )
        print(f"{name:32s} " + " ".join(f"{c:>26s}" for c in cells))


if __name__ == "__main__":
    main()
