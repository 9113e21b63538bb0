"""Tests of cavftc.eval.statistics: Wilson intervals against textbook values, bootstrap intervals of the
mean, paired differences and the interquartile mean (known answers, coverage, shrinkage,
degenerate samples without warnings), properties (hypothesis) and every bad input."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cavftc.eval.statistics import (
    bootstrap_mean_ci,
    format_ci,
    format_rate,
    interquartile_mean,
    iqm,
    paired_difference_ci,
    wilson_interval,
)

SETTINGS = settings(max_examples=40, deadline=None, database=None)


@pytest.fixture(autouse=True)
def no_warnings():
    """Every test here runs with warnings as errors: degenerate samples must not warn."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def test_wilson_textbook_values():
    # k = 0 of n = 10 at 95 %: [0, z^2 / (n + z^2)] = [0, 0.2775] (Brown, Cai & DasGupta 2001, the "rule of 3.84")
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=5e-5)
    z = stats.norm.ppf(0.975)
    assert hi == pytest.approx(z * z / (10 + z * z), rel=1e-12)
    # k = 5 of n = 10: symmetric about 1/2, [0.2366, 0.7634]
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.2366, 0.7634), abs=5e-5) and lo + hi == pytest.approx(1.0)
    assert wilson_interval(10, 10) == (pytest.approx(1 - 0.2775, abs=5e-5), 1.0)
    for k, n, conf in ((3, 1000, 0.95), (1, 7, 0.9), (36, 427, 0.99)):
        ref = stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
        assert wilson_interval(k, n, conf) == pytest.approx((ref.low, ref.high), abs=1e-12)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))  # an empty group


@SETTINGS
@given(st.integers(1, 5000).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))),
       st.floats(0.5, 0.999))
def test_wilson_bounds_lie_in_0_1_and_hold_the_estimate(kn, confidence):
    k, n = kn
    lo, hi = wilson_interval(k, n, confidence)
    assert 0.0 <= lo <= k / n <= hi <= 1.0
    lo2, hi2 = wilson_interval(k, n, min(0.9999, confidence + 0.0001))
    assert lo2 <= lo + 1e-15 and hi <= hi2 + 1e-15  # wider at a higher confidence


def test_bootstrap_mean_covers_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(1)
    widths = []
    for n in (25, 100, 400, 1600):
        x = rng.normal(3.0, 1.0, n)
        mean, lo, hi = bootstrap_mean_ci(x)
        assert mean == pytest.approx(x.mean()) and lo < mean < hi
        assert hi - lo == pytest.approx(2 * 1.959964 * x.std(ddof=1) / math.sqrt(n), rel=0.2)  # normal theory
        widths.append(hi - lo)
    assert all(b < a for a, b in zip(widths, widths[1:], strict=False))
    assert widths[0] / widths[-1] == pytest.approx(8.0, rel=0.25)  # 1 / sqrt(n)
    assert bootstrap_mean_ci(x, seed=3) == bootstrap_mean_ci(x, seed=3) != bootstrap_mean_ci(x, seed=4)


def test_bootstrap_mean_coverage_is_near_nominal():
    """Over 200 samples of 40 from an exponential (skewed) distribution of mean 1, the 90 %
    interval covers the true mean in 80-97 % of them (binomial spread of 200 draws, BCa's
    small-sample undercoverage included); root seed 2024, fixed before the test was run."""
    rng = np.random.default_rng(2024)
    covered = 0
    for i in range(200):
        _, lo, hi = bootstrap_mean_ci(rng.exponential(1.0, 40), confidence=0.9, seed=i)
        covered += lo <= 1.0 <= hi
    assert 160 <= covered <= 194


def test_degenerate_samples_give_a_point_without_warnings():
    assert bootstrap_mean_ci([0.0] * 20) == (0.0, 0.0, 0.0)
    assert bootstrap_mean_ci([2.5]) == (2.5, 2.5, 2.5)
    assert all(math.isnan(v) for v in bootstrap_mean_ci([]))  # an empty group, as the sweep tables expect
    assert all(math.isnan(v) for v in bootstrap_mean_ci([1.0, math.nan, 2.0]))
    assert iqm([4.0] * 7) == (4.0, 4.0, 4.0) and iqm([1.5]) == (1.5, 1.5, 1.5)
    mean, lo, hi = bootstrap_mean_ci([0.0] * 99 + [1.0])  # rare events: one in a hundred
    assert lo <= mean == 0.01 <= hi and lo >= 0.0
    # floating-point extremes that break scipy's BCa (underflowing squares, overflowing sums) are rescaled
    for x in ([0.0, 7.7e-131], [1e300, -1e300, 1.0], [3e-320, 0.0, 1e-320]):
        mean, lo, hi = bootstrap_mean_ci(x)
        scale = max(abs(v) for v in x)
        ref = bootstrap_mean_ci([v / scale for v in x])
        assert (lo, hi) == pytest.approx((ref[1] * scale, ref[2] * scale), rel=1e-9) and lo <= hi


def test_paired_difference_known_answers():
    rng = np.random.default_rng(5)
    b = rng.normal(10.0, 5.0, 50)
    assert paired_difference_ci(b + 0.25, b) == pytest.approx((0.25, 0.25, 0.25))  # a constant difference
    # pairing removes the shared scenario spread: the unpaired interval is far wider
    a = b + rng.normal(1.0, 0.1, 50)
    mean, lo, hi = paired_difference_ci(a, b)
    assert mean == pytest.approx(np.mean(a - b)) and lo < 1.0 < hi and hi - lo < 0.1
    _, ulo, uhi = bootstrap_mean_ci(a)
    assert uhi - ulo > 10 * (hi - lo)
    # NaN (a seed one side lacks) and mappings: only the common seeds count
    a_nan, b_nan = a.copy(), b.copy()
    a_nan[3], b_nan[7] = math.nan, math.nan
    keep = np.ones(50, bool)
    keep[[3, 7]] = False
    assert paired_difference_ci(a_nan, b_nan) == bootstrap_mean_ci(a[keep] - b[keep])
    da = {s: float(a[s]) for s in range(50) if s != 3}
    db = {s: float(b[s]) for s in range(50) if s != 7}
    db[999] = 0.0  # a seed only b has
    assert paired_difference_ci(da, db) == bootstrap_mean_ci(a[keep] - b[keep])
    assert all(math.isnan(v) for v in paired_difference_ci([math.nan, 1.0], [2.0, math.nan]))


def test_interquartile_mean_known_answers():
    assert interquartile_mean(np.arange(1, 9)) == 4.5  # (3 + 4 + 5 + 6) / 4
    assert interquartile_mean([1.0, 2.0, 3.0, 100.0]) == 2.5  # an outlier is trimmed
    assert interquartile_mean([5.0, 1.0, 3.0]) == 3.0  # n < 4: nothing trimmed
    assert interquartile_mean(np.arange(10.0)) == pytest.approx(np.mean(np.arange(2, 8)))  # int(2.5) cut each end
    x = np.concatenate([np.random.default_rng(3).normal(0, 1, 200), [1e6] * 10])  # 5 % wild values
    value, lo, hi = iqm(x)
    assert lo < value < hi and abs(value) < 0.3 and hi - lo < 0.6
    assert value == pytest.approx(stats.trim_mean(x, 0.25))


@SETTINGS
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=1, max_size=30), st.integers(0, 2 ** 31))
def test_intervals_hold_their_estimate(x, seed):
    for estimate in (bootstrap_mean_ci(x, seed=seed), iqm(x, seed=seed),
                     paired_difference_ci(x, x[::-1], seed=seed)):
        value, lo, hi = estimate
        assert lo <= value <= hi or lo == pytest.approx(value) or hi == pytest.approx(value)
        assert lo <= hi


def test_format_helpers():
    assert format_ci(2.0234, 1.7, 2.371) == "2.02 [1.70, 2.37]"
    assert format_ci(0.5, 0.25, 0.75, decimals=1) == "0.5 [0.2, 0.8]"
    assert format_ci(math.nan, math.nan, math.nan) == "–"
    assert format_ci(1.0, math.nan, math.nan) == "1.00"
    assert format_ci(*bootstrap_mean_ci([1.0, 1.0])) == "1.00 [1.00, 1.00]"
    lo, hi = wilson_interval(36, 427)
    assert format_rate(36, 427) == f"36/427 [{lo:.3f}, {hi:.3f}]" == "36/427 [0.062, 0.115]"
    assert format_rate(0, 0) == "–"


@pytest.mark.parametrize("call, name", [
    (lambda: wilson_interval(1, 10, 1.0), "confidence"),
    (lambda: wilson_interval(1, 10, 0.0), "confidence"),
    (lambda: wilson_interval(11, 10), "k"),
    (lambda: wilson_interval(-1, 10), "k"),
    (lambda: wilson_interval(1.5, 10), "k"),
    (lambda: wilson_interval(0, -1), "n"),
    (lambda: bootstrap_mean_ci([1.0, 2.0], confidence=1.5), "confidence"),
    (lambda: bootstrap_mean_ci([1.0, 2.0], confidence=-0.1), "confidence"),
    (lambda: bootstrap_mean_ci([1.0, 2.0], seed=-1), "seed"),
    (lambda: bootstrap_mean_ci([[1.0, 2.0]]), "x"),
    (lambda: bootstrap_mean_ci(["a", "b"]), "x"),
    (lambda: bootstrap_mean_ci([1.0, math.inf]), "x"),
    (lambda: paired_difference_ci([], [1.0]), "a"),
    (lambda: paired_difference_ci([1.0], []), "b"),
    (lambda: paired_difference_ci([1.0, 2.0], [1.0]), "b"),
    (lambda: paired_difference_ci({}, {0: 1.0}), "a"),
    (lambda: paired_difference_ci({0: 1.0}, [1.0]), "a, b"),
    (lambda: paired_difference_ci([1.0, 2.0], [1.0, 2.0], confidence=1.0), "confidence"),
    (lambda: paired_difference_ci([1.0, -math.inf], [1.0, 2.0]), "a"),
    (lambda: iqm([]), "x"),
    (lambda: iqm([1.0, 2.0], confidence=0.0), "confidence"),
    (lambda: interquartile_mean([]), "x"),
    (lambda: format_ci(1.0, 0.0, 2.0, decimals=-1), "decimals"),
    (lambda: format_rate(1, 2, decimals=1.5), "decimals"),
])
def test_bad_input_names_the_argument(call, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        call()
