"""How a method shifts the episode outcomes against the base: per-prompt outcome shares pooled over a
method's runs (training seeds) as the study pools success, and the base -> method outcome transitions on
the same episode requests. Driven by ``benchmarks/outcome_shift.py``."""

from __future__ import annotations

from collections import Counter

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
