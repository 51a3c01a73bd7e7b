"""Prompt-level statistics (App. A.6 "Statistics", App. C.2): per-prompt success rates, the
coefficient of variation (Eq. A5), paired per-prompt differences with a paired t statistic,
prompts won / lost, and a bootstrap confidence interval of the mean difference."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np


def per_prompt_rates(rows: Iterable[dict], key: tuple[str, ...] = ("task", "prompt")) -> dict[tuple, float]:
    """``r_i = y_i / n_i`` per prompt (grouped by ``key``) from episode rows with a ``success`` field."""
    succ: dict[tuple, list[int]] = defaultdict(list)
    for r in rows:
        succ[tuple(r[k] for k in key)].append(int(r["success"]))
    return {k: sum(v) / len(v) for k, v in succ.items()}


def coefficient_of_variation(rates: Sequence[float]) -> float:
    """CV = s_r / r_bar with the N-1 standard deviation (Eq. A5). NaN when the mean is 0 or N < 2."""
    r = np.asarray(rates, dtype=np.float64)
    if r.size < 2 or r.mean() == 0:
        return float("nan")
    return float(r.std(ddof=1) / r.mean())


@dataclass
class PairedComparison:
    """Policy B minus policy A at the prompt level."""

    prompts: int
    mean_difference: float
    t_statistic: float
    won: int  # prompts where B > A
    lost: int  # prompts where B < A
    tied: int
    ci_low: float
    ci_high: float


def paired_t(differences: Sequence[float]) -> float:
    """Paired t statistic over prompts: ``mean(d) / (sd(d) / sqrt(n))`` with the N-1 sd;
    +-inf when every difference is equal and non-zero, NaN for n < 2 or all zero."""
    d = np.asarray(differences, dtype=np.float64)
    if d.size < 2:
        return float("nan")
    sd = d.std(ddof=1)
    if sd == 0:
        return float("nan") if d.mean() == 0 else math.copysign(math.inf, d.mean())
    return float(d.mean() / (sd / math.sqrt(d.size)))


def bootstrap_ci(
    differences: Sequence[float], confidence: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean difference, resampling prompts with replacement."""
    d = np.asarray(differences, dtype=np.float64)
    if d.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


def compare(rates_a: dict, rates_b: dict, resamples: int = 10_000, seed: int = 0) -> PairedComparison:
    """Pair two policies' per-prompt rates on their common prompts."""
    common = sorted(set(rates_a) & set(rates_b))
    if not common:
        raise ValueError("the two evaluations share no prompts; run them on the same protocol")
    d = np.array([rates_b[k] - rates_a[k] for k in common])
    lo, hi = bootstrap_ci(d, resamples=resamples, seed=seed)
    return PairedComparison(
        len(common), float(d.mean()), paired_t(d), int((d > 0).sum()), int((d < 0).sum()), int((d == 0).sum()), lo, hi
    )
