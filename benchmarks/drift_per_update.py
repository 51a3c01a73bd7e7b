"""How far each RL update moved the deterministic chunk for the size of the update: per iteration of a run's
training log, the probe's drift (before any ``--drift-cap``) over the squared norm of the action expert's update
(before the cap too). For a smooth policy the ratio stays put from update to update; a jump of 10x or more at an
ordinary update norm is the chunk flipping at some probe observation, not a larger step.

    python benchmarks/drift_per_update.py results/ppo_milestone/fpo_critic/*/eval/s*/*/train_metrics.jsonl
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from mosar.diagnostics.milestone import drift_ratios  # noqa: E402
from mosar.io import read_metrics  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", help="train_metrics.jsonl / metrics.jsonl files")
    ap.add_argument("--jump", type=float, default=10.0, help="a ratio this many times the run's median is a jump")
    a = ap.parse_args()
    print(f"{'run':<60} {'updates':>7} {'median':>7} {'max':>7} {'max/med':>7} {'jumps':>5}")
    for log in a.logs:
        ratios = np.array(drift_ratios(read_metrics(log)))
        if not len(ratios):
            print(f"{log:<60} no actor update logged")
            continue
        med = float(np.median(ratios))
        jumps = int((ratios > a.jump * med).sum())
        print(
            f"{log[-60:]:<60} {len(ratios):>7} {med:>7.2f} {ratios.max():>7.1f} {ratios.max() / med:>7.0f} {jumps:>5}"
        )


if __name__ == "__main__":
    main()
