"""Does a run's gain follow how far its RL step moved? Per evaluated run: the action expert's path length
``sum_i |u_i|`` and random-walk distance ``sqrt(sum_i |u_i|^2)`` over its training log, its gain over the base
(paired per episode, the milestone's pairing) and, over the runs given, the Spearman rank correlation of gain with
path length with its exact permutation p-value. A hypothesis it tests (issue 43): if the update is a small signal
under much noise, the noise's damage grows with the squared step and the signal's gain with the step, so past some
step a smaller one gains more. A correlation over runs that differ in more than their step shows no cause.

    python benchmarks/step_vs_gain.py results/ppo_milestone/fpo_critic/{crossfit,mixed,mixed_probe}/eval/s*/none

Each directory holds ``episodes.csv`` and ``train_metrics.jsonl``; the base is ``../../base`` beside it unless
``--base`` names one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.stats import permutation_test, spearmanr

from mosar.diagnostics.milestone import protocol_rates, update_totals
from mosar.eval.stats import compare
from mosar.io import read_metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "runs", nargs="+", help="evaluation directories of trained runs (episodes.csv, train_metrics.jsonl)"
    )
    ap.add_argument("--base", default=None, help="the base's evaluation directory (default: RUN/../../base)")
    ap.add_argument("--protocol", default="trained", help="the evaluation protocol paired (default: trained)")
    a = ap.parse_args()
    runs = [Path(r).resolve() for r in a.runs]
    bases = [Path(a.base).resolve() if a.base else run.parents[1] / "base" for run in runs]
    for run, base in zip(runs, bases):  # every input checked before anything is printed
        for need in (run / "episodes.csv", run / "train_metrics.jsonl", base / "episodes.csv"):
            if not need.exists():
                raise SystemExit(f"{need} is missing: every run needs its episodes, its training log and a base")
    print(f"{'run':<58} {'iters':>5} {'sum|u|':>7} {'rms-walk':>8} {'gain':>6} {'t':>6} {'pairs':>5}")
    try:  # each base read once (the runs of one study share it)
        base_rates = {base: protocol_rates(base, a.protocol) for base in set(bases)}
        run_rates = [protocol_rates(run, a.protocol) for run in runs]
    except ValueError as e:
        raise SystemExit(str(e)) from None
    lengths, gains = [], []
    for run, base, x in zip(runs, bases, run_rates):
        b = base_rates[base]
        if set(b) != set(x):
            raise SystemExit(
                f"{run} and {base} do not hold the same {a.protocol} episodes ({len(x)} against {len(b)}, "
                f"{len(set(b) & set(x))} shared): not a paired evaluation"
            )
        records = read_metrics(run / "train_metrics.jsonl")
        path, walk = update_totals(records)
        c = compare(b, x)
        lengths.append(path)
        gains.append(100 * c.mean_difference)
        print(
            f"{str(run)[-58:]:<58} {len(records):>5} {path:>7.3f} {walk:>8.4f} {gains[-1]:>+6.1f} "
            f"{c.t_statistic:>6.2f} {c.prompts:>5}"
        )
    if len(gains) < 3 or len(set(lengths)) < 2 or len(set(gains)) < 2:
        print(f"no rank correlation: it needs >= 3 runs whose path lengths and gains vary (got {len(gains)})")
        return
    exact = len(gains) <= 8  # every pairing (8! = 40,320); beyond, 100,000 drawn ones
    test = permutation_test(
        (lengths,),
        lambda v: spearmanr(v, gains).statistic,
        permutation_type="pairings",
        n_resamples=np.inf if exact else 100_000,
        rng=np.random.default_rng(0),
    )
    print(
        f"Spearman rank correlation of gain with sum|u| over {len(gains)} runs: {test.statistic:+.2f} "
        f"({'exact' if exact else 'sampled'} permutation p {test.pvalue:.3f}, two-sided)"
    )


if __name__ == "__main__":
    main()
