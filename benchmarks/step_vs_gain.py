"""Does a run's gain follow how far its RL step moved? Per evaluated run: the action expert's path length
``sum_i |u_i|`` and random-walk distance ``sqrt(sum_i |u_i|^2)`` over its training log, its gain over the base
(paired per episode, the milestone's pairing) and, over the runs given, the Spearman rank correlation of gain with
path length. If the update is a small signal under much noise, the noise's damage grows with the squared step
and the signal's gain with the step, so past some step a smaller one gains more (issue 43).

    python benchmarks/step_vs_gain.py results/ppo_milestone/fpo_critic/{crossfit,mixed,mixed_probe}/eval/s*/none

Each directory holds ``episodes.csv`` and ``train_metrics.jsonl``; the base is ``../../base`` beside it unless
``--base`` names one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from scipy.stats import spearmanr

from mosar.diagnostics.milestone import episode_rates, update_totals
from mosar.eval.stats import compare
from mosar.eval.summary import read_episodes
from mosar.io import read_metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "runs", nargs="+", help="evaluation directories of trained runs (episodes.csv, train_metrics.jsonl)"
    )
    ap.add_argument("--base", default=None, help="the base's evaluation directory (default: RUN/../../base)")
    a = ap.parse_args()
    print(f"{'run':<58} {'iters':>5} {'sum|u|':>7} {'rms-walk':>8} {'gain':>6} {'t':>6}")
    lengths, gains = [], []
    for run in map(Path, a.runs):
        base = Path(a.base) if a.base else run.parents[1] / "base"
        for need in (run / "episodes.csv", run / "train_metrics.jsonl", base / "episodes.csv"):
            if not need.exists():
                raise SystemExit(f"{need} is missing: every run needs its episodes, its training log and a base")
        records = read_metrics(run / "train_metrics.jsonl")
        path, walk = update_totals(records)
        c = compare(
            episode_rates(read_episodes(base / "episodes.csv")), episode_rates(read_episodes(run / "episodes.csv"))
        )
        lengths.append(path)
        gains.append(100 * c.mean_difference)
        print(
            f"{str(run)[-58:]:<58} {len(records):>5} {path:>7.3f} {walk:>8.4f} {gains[-1]:>+6.1f} {c.t_statistic:>6.2f}"
        )
    if len(gains) >= 3:
        rho, p = spearmanr(lengths, gains)
        print(f"Spearman rank correlation of gain with sum|u| over {len(gains)} runs: {rho:+.2f} (p {p:.3f})")


if __name__ == "__main__":
    main()
