"""Paired comparison of evaluations on the same episode requests: each run against the first (the base),
per protocol, with the study's pairing (trained / unseen over prompts, the other protocols over episodes).

    python benchmarks/paired.py results/opsd_teacher/base results/opsd_teacher/opsd-s_s0 results/opsd_teacher/opsd-s-current_s0
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mosar.eval.stats import compare, per_prompt_rates
from mosar.eval.summary import read_episodes
from mosar.study import pairing_key


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", help="evaluation directory (or episodes.csv) everything is paired against")
    ap.add_argument("runs", nargs="+", help="evaluation directories (or episodes.csv)")
    a = ap.parse_args()
    csv = lambda p: Path(p) if p.endswith(".csv") else Path(p) / "episodes.csv"  # noqa: E731
    base = read_episodes(csv(a.base))
    for run in a.runs:
        rows = read_episodes(csv(run))
        for proto in sorted({r["protocol"] for r in rows} & {r["protocol"] for r in base}):
            b = per_prompt_rates([r for r in base if r["protocol"] == proto], pairing_key(proto))
            x = per_prompt_rates([r for r in rows if r["protocol"] == proto], pairing_key(proto))
            c = compare(b, x)
            common = sorted(set(b) & set(x))
            print(f"{run} {proto}: base {100 * np.mean([b[k] for k in common]):.1f} %, run {100 * np.mean([x[k] for k in common]):.1f} %, "
                  f"{100 * c.mean_difference:+.1f} points, paired t {c.t_statistic:.2f} over {c.prompts}")


if __name__ == "__main__":
    main()
