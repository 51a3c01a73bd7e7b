"""How a method shifts the episode outcomes against the base, paired: per outcome, the share in the base and
in the method (its runs = training seeds, pooled per prompt as the study does), the paired difference and t;
then where the base's episodes went (base outcome -> the method's outcome on the same episode request: same
task, prompt, layout seed and layout, summed over the runs).

    python benchmarks/outcome_shift.py results/study_premise/eval/base results/study_premise/eval/mosar_s0 \
        results/study_premise/eval/mosar_s1 --protocols unseen trained
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from mosar.envs.outcomes import OUTCOMES
from mosar.eval.stats import compare
from mosar.eval.summary import read_episodes
from mosar.eval.study_report import pooled_rates

EPISODE = ("task", "prompt", "seed", "layout")


def outcome_rates(rows: list[dict], protocol: str, outcome: str) -> dict[tuple, float]:
    """Per prompt (or episode, by the study's pairing) share of one run's episodes that ended in ``outcome``."""
    return pooled([rows], protocol, outcome)


def pooled(runs: list[list[dict]], protocol: str, outcome: str) -> dict[tuple, float]:
    """The share of ``outcome`` pooled over runs (training seeds) as the study pools success."""
    return pooled_rates(
        {i: [{**r, "success": int(r["outcome"] == outcome)} for r in rows] for i, rows in enumerate(runs)}, protocol
    )


def transitions(base: list[dict], runs: list[list[dict]], protocol: str) -> Counter:
    """(base outcome, run outcome) counts over episode requests both evaluated, summed over the runs."""
    b = {tuple(r[k] for k in EPISODE): r["outcome"] for r in base if r["protocol"] == protocol}
    out: Counter = Counter()
    for rows in runs:
        for r in rows:
            k = tuple(r[c] for c in EPISODE)
            if r["protocol"] == protocol and k in b:
                out[(b[k], r["outcome"])] += 1
    return out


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
