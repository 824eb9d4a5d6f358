"""experiments.stats: the percentile bootstrap against SciPy's, and the verdicts."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as scipy_stats

from experiments import stats

SAMPLE = np.random.default_rng(7).normal(1000.0, 300.0, size=12)


@pytest.mark.parametrize("statistic", [np.mean, np.median])
def test_interval_matches_scipys_percentile_bootstrap(statistic):
    value, low, high = stats.interval(SAMPLE, statistic, resamples=20_000)
    reference = scipy_stats.bootstrap(
        (SAMPLE,), statistic, n_resamples=20_000, method="percentile", rng=np.random.default_rng(1)
    ).confidence_interval
    assert value == pytest.approx(statistic(SAMPLE))
    spread = SAMPLE.std()
    assert low == pytest.approx(reference.low, abs=0.05 * spread)
    assert high == pytest.approx(reference.high, abs=0.05 * spread)
    assert low < value < high


def test_difference_matches_scipys_two_sample_bootstrap_and_gives_verdicts():
    b = SAMPLE[:6] - 400.0
    diff, low, high, verdict = stats.difference(SAMPLE[6:], b, resamples=20_000)
    reference = scipy_stats.bootstrap(
        (SAMPLE[6:], b),
        lambda x, y, axis: x.mean(axis) - y.mean(axis),
        n_resamples=20_000,
        method="percentile",
        rng=np.random.default_rng(1),
    ).confidence_interval
    assert diff == pytest.approx(SAMPLE[6:].mean() - b.mean())
    assert (low, high) == pytest.approx((reference.low, reference.high), abs=0.05 * SAMPLE.std())
    assert verdict == "holds"
    assert stats.difference(b, SAMPLE[6:])[3] == "fails"
    assert stats.difference(SAMPLE[:6], SAMPLE[6:])[3] == "undecided"


def test_intervals_are_reproducible_and_refuse_empty_samples():
    assert stats.interval(SAMPLE) == stats.interval(SAMPLE)
    with pytest.raises(ValueError, match="non-empty"):
        stats.interval([])
    with pytest.raises(ValueError, match="at least one seed"):
        stats.difference([], [1.0])


def _enumerated_rank_p(a, b) -> float:
    """The textbook exact test: every way of splitting the pooled seeds into groups of len(a)
    and len(b), and the share whose U is at least as far from nm/2 as the observed one."""
    import itertools

    pooled = np.concatenate([a, b])

    def u(x, y):
        return sum((xi > yj) + 0.5 * (xi == yj) for xi in x for yj in y)

    centre = len(a) * len(b) / 2
    observed = abs(u(a, b) - centre)
    splits = list(itertools.combinations(range(len(pooled)), len(a)))
    extreme = 0
    for picked in splits:
        rest = [i for i in range(len(pooled)) if i not in picked]
        extreme += abs(u(pooled[list(picked)], pooled[rest]) - centre) >= observed - 1e-12
    return extreme / len(splits)


@pytest.mark.parametrize(
    "a, b",
    [
        ([3284.0, 2088.0, 1054.0, 427.0, 3286.0], [359.0, 3176.0, 1759.0, 960.0, 1182.0]),
        ([3278.0, 3165.0, 3242.0, 3270.0, 1119.0], [359.0, 3176.0, 1759.0, 960.0, 1182.0]),
        ([1.0, 2.0, 3.0], [4.0, 5.0, 6.0, 7.0]),
    ],
)
def test_rank_test_equals_the_enumerated_exact_test(a, b):
    assert stats.rank_test(a, b) == pytest.approx(_enumerated_rank_p(np.array(a), np.array(b)), abs=1e-12)
    with pytest.raises(ValueError, match="at least one seed"):
        stats.rank_test([], b)
