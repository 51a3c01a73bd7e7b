"""Statistics against hand-computed values."""

import math

import numpy as np
import pytest
from scipy import stats as sst

from mosar.eval.stats import bootstrap_ci, coefficient_of_variation, compare, paired_t, per_prompt_rates


def test_cv_uses_n_minus_one():
    r = [0.25, 0.5, 0.75, 1.0]
    mean = 0.625
    sd = math.sqrt(sum((x - mean) ** 2 for x in r) / 3)
    assert coefficient_of_variation(r) == pytest.approx(sd / mean)
    assert math.isnan(coefficient_of_variation([0.0, 0.0]))


def test_paired_t_matches_scipy_and_hand_value():
    a = np.array([0.25, 0.5, 0.0, 0.75, 0.5])
    b = np.array([0.5, 0.75, 0.25, 0.75, 1.0])
    d = b - a  # 0.25, 0.25, 0.25, 0, 0.5 -> mean 0.25, sd = sqrt(0.125/4)
    assert paired_t(d) == pytest.approx(0.25 / (math.sqrt(0.125 / 4) / math.sqrt(5)))
    assert paired_t(d) == pytest.approx(sst.ttest_rel(b, a).statistic)
    assert paired_t([0.1, 0.1]) == math.inf


def test_bootstrap_known_case():
    # a constant difference has a degenerate CI at that value
    assert bootstrap_ci([0.2] * 10) == pytest.approx((0.2, 0.2))
    # symmetric +-1 differences: the CI of the mean covers 0 and is about +-1.96/sqrt(n)
    d = [1.0, -1.0] * 50
    lo, hi = bootstrap_ci(d, resamples=20000)
    assert lo == pytest.approx(-1.96 / 10, abs=0.03) and hi == pytest.approx(1.96 / 10, abs=0.03)


def test_compare_and_per_prompt_rates():
    rows_a = [
        {"task": "T", "prompt": p, "success": s}
        for p, s in [("x", 1), ("x", 0), ("y", 0), ("y", 0), ("z", 1), ("z", 1)]
    ]
    rows_b = [
        {"task": "T", "prompt": p, "success": s}
        for p, s in [("x", 1), ("x", 1), ("y", 1), ("y", 0), ("z", 1), ("z", 0)]
    ]
    ra, rb = per_prompt_rates(rows_a), per_prompt_rates(rows_b)
    assert ra == {("T", "x"): 0.5, ("T", "y"): 0.0, ("T", "z"): 1.0}
    c = compare(ra, rb, resamples=2000)
    assert c.prompts == 3 and c.won == 2 and c.lost == 1 and c.tied == 0
    assert c.mean_difference == pytest.approx((0.5 + 0.5 - 0.5) / 3)
    with pytest.raises(ValueError, match="share no prompts"):
        compare(ra, {("U", "q"): 1.0})
