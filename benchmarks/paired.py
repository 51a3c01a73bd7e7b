"""Paired comparison of evaluations on the same episode requests: each run against the first (the reference),
per protocol, with the study's pairing (trained / unseen over prompts, the other protocols over episodes).
A comma-joined list of evaluation directories is one method over its training seeds, pooled per prompt
(or episode) as the study pools them.

    python benchmarks/paired.py results/opsd_teacher/base results/opsd_teacher/opsd-s_s0 results/opsd_teacher/opsd-s-current_s0
    python benchmarks/paired.py E/ppo_s0,E/ppo_s1 E/mosar-no-rl_s0,E/mosar-no-rl_s1
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mosar.eval.stats import compare
from mosar.eval.summary import read_episodes
from mosar.eval.study_report import pooled_rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "base", help="evaluation directory (or episodes.csv; or A,B,...: pooled) everything is paired against"
    )
    ap.add_argument(
        "runs", nargs="+", help="evaluation directories (or episodes.csv; A,B,...: one method pooled over its seeds)"
    )
    a = ap.parse_args()
    csv = lambda p: Path(p) if p.endswith(".csv") else Path(p) / "episodes.csv"  # noqa: E731
    load = lambda arg: {i: read_episodes(csv(p)) for i, p in enumerate(arg.split(","))}  # noqa: E731
    base = load(a.base)
    for run in a.runs:
        rows = load(run)
        protocols = set.intersection(*({r["protocol"] for r in rs} for rs in [*base.values(), *rows.values()]))
        for proto in sorted(protocols):
            b, x = pooled_rates(base, proto), pooled_rates(rows, proto)
            c = compare(b, x)
            common = sorted(set(b) & set(x))
            print(
                f"{run} {proto}: reference {100 * np.mean([b[k] for k in common]):.1f} %, run {100 * np.mean([x[k] for k in common]):.1f} %, "
                f"{100 * c.mean_difference:+.1f} points, paired t {c.t_statistic:.2f} over {c.prompts}"
            )


if __name__ == "__main__":
    main()
