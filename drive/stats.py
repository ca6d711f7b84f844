"""Interval estimates shared by benchmarks, evaluation and reports: Wilson for rates, bootstrap for means."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np


def wilson_interval(successes: int, n: int, confidence_z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial rate (95% by default); (0, 1) when n is 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = confidence_z**2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = confidence_z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(
    values: np.ndarray, *, rng: np.random.Generator, n_resamples: int = 2000, confidence: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over independent samples (episodes)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return math.nan, math.nan
    means = values[rng.integers(0, len(values), size=(n_resamples, len(values)))].mean(axis=1)
    alpha = (1 - confidence) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


def paired_bootstrap(
    differences: np.ndarray, *, rng: np.random.Generator, n_resamples: int = 2000, confidence: float = 0.95
) -> tuple[float, float, float]:
    """Percentile bootstrap interval of a mean paired difference (per-seed differences between two policies
    on the same seeds) and its two-sided p-value for "no difference": twice the share of resampled means on
    the far side of zero, at most 1."""
    differences = np.asarray(differences, dtype=float)
    if len(differences) == 0:
        return math.nan, math.nan, math.nan
    means = differences[rng.integers(0, len(differences), size=(n_resamples, len(differences)))].mean(axis=1)
    alpha = (1 - confidence) / 2
    p = min(1.0, 2 * min(float(np.mean(means <= 0)), float(np.mean(means >= 0))))
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha)), p


def mcnemar_p(only_first: int, only_second: int) -> float:
    """Exact two-sided McNemar test of paired yes/no outcomes (did the policy crash on this seed): the
    binomial test of `only_first` (seeds where only the first policy's outcome is yes) out of the discordant
    seeds at 1/2, as statsmodels' `mcnemar(exact=True)` computes it. 1 when no seed is discordant."""
    n = only_first + only_second
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(only_first, only_second) + 1))
    return min(1.0, 2 * tail / 2**n)


def episodes_to_separate(rate_a: float, rate_b: float, *, power: float = 0.8, alpha: float = 0.05) -> int:
    """Episodes per policy for a two-sided test at level `alpha` to tell binomial rates `rate_a` and `rate_b`
    apart with probability `power`: the normal approximation for two independent samples, unpooled variance,
    no continuity correction. Paired seeds (McNemar) need at most about as many."""
    normal = NormalDist()
    z = normal.inv_cdf(1 - alpha / 2) + normal.inv_cdf(power)
    variance = rate_a * (1 - rate_a) + rate_b * (1 - rate_b)
    return math.ceil(z * z * variance / (rate_a - rate_b) ** 2)
