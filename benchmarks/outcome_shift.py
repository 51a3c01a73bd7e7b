"""How a method shifts the episode outcomes against the base, paired: per outcome, the share in the base and
in the method (its runs = training seeds, pooled per prompt as the study does), the paired difference and t;
then where the base's episodes went (base outcome -> the method's outcome on the same episode request: same
task, prompt, layout seed and layout, summed over the runs).

    python benchmarks/outcome_shift.py results/study_premise/eval/base results/study_premise/eval/mosar_s0 \
        results/study_premise/eval/mosar_s1 --protocols unseen trained
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mosar.diagnostics.outcome_shift import outcome_rates, pooled, transitions
from mosar.envs.outcomes import OUTCOMES
from mosar.eval.stats import compare
from mosar.eval.summary import read_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", help="evaluation directory (or episodes.csv) of the base")
    ap.add_argument("runs", nargs="+", help="evaluation directories of one method (its training seeds)")
    ap.add_argument("--protocols", nargs="+", default=["unseen", "trained"])
    a = ap.parse_args()
    csv = lambda p: Path(p) if p.endswith(".csv") else Path(p) / "episodes.csv"  # noqa: E731
    base = read_episodes(csv(a.base))
    runs = [read_episodes(csv(r)) for r in a.runs]
    for proto in a.protocols:
        print(f"## {proto}: outcome shares (%), method pooled over {len(runs)} run(s), paired with the base")
        for o in OUTCOMES:
            b, x = outcome_rates(base, proto, o), pooled(runs, proto, o)
            common = sorted(set(b) & set(x))
            if not common:
                continue
            c = compare(b, x)
            print(
                f"  {o:16s} base {100 * np.mean([b[k] for k in common]):5.1f}  method {100 * np.mean([x[k] for k in common]):5.1f}  "
                f"{100 * c.mean_difference:+6.1f} points (paired t {c.t_statistic:6.2f}, n {c.prompts})"
            )
        moves = transitions(base, runs, proto)
        print(f"## {proto}: base outcome -> the method's outcome on the same episode (counts over the runs)")
        for bo in OUTCOMES:
            row = sorted(((ro, n) for (x, ro), n in moves.items() if x == bo), key=lambda kv: -kv[1])
            if row:
                print(f"  {bo:16s} ({sum(n for _, n in row):4d}) -> " + ", ".join(f"{ro} {n}" for ro, n in row))


if __name__ == "__main__":
    main()
