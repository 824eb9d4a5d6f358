"""Percentile-bootstrap intervals over seeds, for the sweep's tables and claims.

A run's seeds are the unit of replication: every interval resamples seeds with replacement
(``resamples`` times, from a fixed generator so a report redraws identically) and takes the
2.5th and 97.5th percentiles of the statistic (Efron and Tibshirani 1993, §13.3).

- ``interval(x, statistic)``: the statistic of one sample of seeds and its 95% interval.
- ``difference(a, b)``: mean(a) − mean(b) for two independent samples of seeds (two methods
  are trained from their own seeds, so nothing pairs them), each resampled on its own, and
  the verdict: ``holds`` when the interval lies above 0, ``fails`` when below, else
  ``undecided``.
- ``rank_test(a, b)``: the two-sided Mann–Whitney U test's p-value for two independent
  samples of seeds (exact for small samples without ties), a second opinion that does not
  assume the mean describes them: Hopper's seeds, for one, split into a group that learns
  and one that does not.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy import stats as scipy_stats

RESAMPLES = 10_000
LEVEL = 0.95


def _resampled(x: np.ndarray, statistic: Callable, resamples: int, rng: np.random.Generator) -> np.ndarray:
    picks = rng.integers(0, len(x), size=(resamples, len(x)))
    return statistic(x[picks], axis=1)


def interval(
    x: Sequence[float], statistic: Callable = np.mean, resamples: int = RESAMPLES, seed: int = 0
) -> tuple[float, float, float]:
    """(statistic(x), low, high): the percentile bootstrap's 95% interval over seeds."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0:
        raise ValueError(f"interval: expected a non-empty 1-D sample, got shape {x.shape}")
    boot = _resampled(x, statistic, resamples, np.random.default_rng(seed))
    tail = 100 * (1 - LEVEL) / 2
    return float(statistic(x)), float(np.percentile(boot, tail)), float(np.percentile(boot, 100 - tail))


def difference(
    a: Sequence[float], b: Sequence[float], resamples: int = RESAMPLES, seed: int = 0
) -> tuple[float, float, float, str]:
    """(mean(a) − mean(b), low, high, verdict) with a and b resampled independently."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("difference: both samples need at least one seed")
    rng = np.random.default_rng(seed)
    boot = _resampled(a, np.mean, resamples, rng) - _resampled(b, np.mean, resamples, rng)
    tail = 100 * (1 - LEVEL) / 2
    low, high = float(np.percentile(boot, tail)), float(np.percentile(boot, 100 - tail))
    return float(a.mean() - b.mean()), low, high, verdict(low, high)


def verdict(low: float, high: float) -> str:
    """``holds`` (interval above 0), ``fails`` (below 0) or ``undecided`` (it contains 0)."""
    if low > 0:
        return "holds"
    if high < 0:
        return "fails"
    return "undecided"


def rank_test(a: Sequence[float], b: Sequence[float]) -> float:
    """The two-sided Mann–Whitney U p-value, P(|U − nm/2| ≥ |u − nm/2|) under "a and b come
    from one distribution", U = #{(i, j): a_i > b_j} + ½·#{a_i = b_j}; SciPy's exact
    distribution where it applies (small samples, no ties), else its normal approximation."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("rank_test: both samples need at least one seed")
    return float(scipy_stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)
