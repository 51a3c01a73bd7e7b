"""How much of an RL gradient is signal: the split-half cosine of advantage-weighted score gradients.

Split a batch's groups (k rollouts of one initial state) into two random halves and compute each half's
policy gradient ``g_h = sum_{e in h} sum_t A_{e,t} grad log p_{e,t}``. If the batch held only signal, the two
halves would point the same way (cosine 1); if only noise, they are independent (cosine ~0). With a
per-episode signal-to-noise energy ratio ``r = |s|^2 / E|n_e|^2`` and ``n`` episodes per half,
``E cos ~ n r / (n r + 1)`` (``split_half_snr`` inverts it). The null is the same statistic with the
advantages' link to the episodes broken (shuffled within groups, or random signs). Not an equation of the
paper: a diagnostic (issue 43) for choosing the RL settings before a long run.

Per-episode gradients of a ~1.5 M-parameter policy are kept as count sketches (Charikar et al. 2002): each
coordinate added with a random sign into one of ``m`` buckets; inner products, hence cosines, are preserved
in expectation with an error ~ 1 / sqrt(m).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor


class CountSketch:
    """A fixed random map R^P -> R^m: bucket ``h(i)`` and sign ``s(i)`` per coordinate."""

    def __init__(self, dim: int, buckets: int, seed: int = 0) -> None:
        if dim < 1 or buckets < 1:
            raise ValueError(f"CountSketch needs dim >= 1 and buckets >= 1, got {dim}, {buckets}")
        g = torch.Generator().manual_seed(seed)
        self.index = torch.randint(0, buckets, (dim,), generator=g)
        self.sign = torch.randint(0, 2, (dim,), generator=g).float() * 2 - 1
        self.buckets = buckets

    def __call__(self, v: Tensor) -> Tensor:
        if v.shape != self.index.shape:
            raise ValueError(f"CountSketch of dim {self.index.numel()} got a vector of shape {tuple(v.shape)}")
        return torch.zeros(self.buckets, dtype=torch.float32).index_add_(0, self.index, self.sign * v.float())


def cosine(a: Tensor, b: Tensor) -> float:
    den = float(a.norm() * b.norm())
    return float(a @ b) / den if den > 0 else 0.0


def split_half_cosines(
    vectors: Tensor | Callable[[], Tensor],
    groups: np.ndarray,
    groups_per_draw: int,
    draws: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Per draw: ``groups_per_draw`` groups picked at random (without replacement), split into two random
    halves of equal size; the cosine between the sums of the halves' per-episode vectors ``vectors (E, m)``.
    ``groups (E,)`` names each episode's group. ``vectors`` may be a function drawing fresh vectors per draw
    (a null: advantages shuffled anew each time, so the draws sample the null's spread, not one realisation)."""
    ids = np.unique(groups)
    if groups_per_draw < 2 or groups_per_draw > len(ids):
        raise ValueError(f"groups_per_draw must be in [2, {len(ids)}], got {groups_per_draw}")
    out = []
    for _ in range(draws):
        v = vectors() if callable(vectors) else vectors
        pick = rng.permutation(ids)[: groups_per_draw - groups_per_draw % 2]
        half = len(pick) // 2
        a = torch.from_numpy(np.isin(groups, pick[:half]))
        b = torch.from_numpy(np.isin(groups, pick[half:]))
        out.append(cosine(v[a].sum(0), v[b].sum(0)))
    return np.asarray(out)


def split_half_snr(mean_cosine: float, episodes_per_half: float) -> float:
    """The per-episode signal-to-noise energy ratio r that gives ``E cos = n r / (n r + 1)`` (a cosine <= 0:
    no measurable signal, 0)."""
    c = min(mean_cosine, 0.999)
    return max(c, 0.0) / (1.0 - c) / episodes_per_half


def episodes_for_cosine(snr: float, target: float = 0.5) -> float:
    """Episodes per update (two halves) at which the split-half cosine reaches ``target`` for a per-episode
    ratio ``snr``: ``2 n`` with ``n r / (n r + 1) = target``; infinite when no signal was measured."""
    return 2 * target / (1 - target) / snr if snr > 0 else float("inf")


def group_sums(vectors: Tensor, groups: np.ndarray) -> Tensor:
    """Per group the sum of its episodes' vectors: ``(M, m)`` for the M distinct ``groups`` (sorted)."""
    _, inverse = np.unique(groups, return_inverse=True)
    idx = torch.from_numpy(inverse.astype(np.int64))
    return torch.zeros(int(idx.max()) + 1, vectors.shape[1], dtype=torch.float64).index_add_(0, idx, vectors.double())


def pairwise_signal(sums: Tensor) -> float:
    """The share of a group gradient's energy that the other groups share:
    ``rho = sum_{a != b} g_a . g_b / ((M - 1) sum_a |g_a|^2)`` over the M group sums ``(M, m)``. With
    ``g_a = s + n_a`` (a common signal, independent zero-mean noise) ``E rho ~ |s|^2 / (|s|^2 + E|n_a|^2)``;
    pure noise gives 0 on average. It uses every pair of groups of the batch at once (the split-half cosine
    uses one split per draw), so one batch gives one number and a permutation test its p-value."""
    m = sums.shape[0]
    if m < 2:
        raise ValueError(f"pairwise_signal needs >= 2 groups, got {m}")
    own = float((sums * sums).sum())
    total = sums.sum(0)
    return (float(total @ total) - own) / ((m - 1) * own) if own > 0 else 0.0


def permutation_signal(vectors: Tensor, null: Callable[[], Tensor], groups: np.ndarray, perms: int) -> dict:
    """``pairwise_signal`` of ``vectors (E, m)`` grouped by ``groups``, against ``perms`` draws of ``null()``
    (the same with the advantages' link to the episodes broken, drawn afresh each time). Returns rho, the
    null's mean and sd, and the one-sided permutation p-value ``(1 + #{null >= rho}) / (1 + perms)``."""
    rho = pairwise_signal(group_sums(vectors, groups))
    nulls = np.array([pairwise_signal(group_sums(null(), groups)) for _ in range(perms)])
    return {
        "rho": rho,
        "null_mean": float(nulls.mean()),
        "null_sd": float(nulls.std(ddof=1)),
        "p": float((1 + (nulls >= rho).sum()) / (1 + perms)),
    }


def snr_from_rho(rho: float, episodes_per_group: float) -> float:
    """The per-episode signal-to-noise energy ratio r behind ``rho`` for groups of k episodes
    (``rho = k r / (k r + 1)``; rho <= 0: no measurable signal, 0)."""
    c = min(rho, 0.999)
    return max(c, 0.0) / (1.0 - c) / episodes_per_group


def group_outcome_spread(scores: np.ndarray, k: int) -> dict:
    """How much of the episodes' score variance lies within groups of ``k`` rollouts of one initial state (adjacent
    episodes): ``mixed`` the share of groups whose scores are not all equal (the groups with an actor signal under
    group advantages), ``within`` the mean within-group variance over the total variance (population variances).
    With x_1 shared in a group (``shared_noise``), ``within`` is the share of the outcome the sampler's stochastic
    steps decide; drawn afresh, x_1 decides the rest, and the RL step's score gradient does not see it."""
    s = np.asarray(scores, dtype=np.float64)
    if k < 1 or len(s) % k:
        raise ValueError(f"{len(s)} episodes do not split into groups of {k}")
    g = s.reshape(-1, k)
    total = s.var()
    return {
        "mixed": float((g.max(1) > g.min(1)).mean()),
        "within": float(g.var(1).mean() / total) if total > 0 else float("nan"),
    }
