"""Counter-based random numbers: reproducible, uniform, normal, and independent across counters."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cavenv.counter_rng import draw_key, normal_pair, uniform, uniforms

KEY = draw_key(np.random.default_rng(123))


def test_a_draw_is_a_pure_function_of_its_counter():
    assert uniform(KEY, 7, 1, 2, 0) == uniform(KEY, 7, 1, 2, 0)
    others = {uniform(KEY, 8, 1, 2, 0), uniform(KEY, 7, 2, 2, 0), uniform(KEY, 7, 1, 3, 0),
              uniform(KEY, 7, 1, 2, 1), uniform(np.uint64(int(KEY) ^ 1), 7, 1, 2, 0)}
    assert uniform(KEY, 7, 1, 2, 0) not in others and len(others) == 5


def test_keys_come_from_the_seeded_generator():
    assert draw_key(np.random.default_rng(5)) == draw_key(np.random.default_rng(5))
    assert draw_key(np.random.default_rng(5)) != draw_key(np.random.default_rng(6))


def test_uniforms_pass_kolmogorov_smirnov_and_have_no_lag_correlation():
    u = uniforms(KEY, 0, 200_000, 3, 4, 0)
    assert 0.0 <= u.min() and u.max() < 1.0
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    # neighbouring counters and neighbouring streams are uncorrelated (|r| < 5 sigma)
    tol = 5.0 / np.sqrt(len(u))
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < tol
    assert abs(np.corrcoef(u, uniforms(KEY, 0, 200_000, 3, 4, 1))[0, 1]) < tol
    assert abs(np.corrcoef(u, uniforms(KEY, 0, 200_000, 3, 5, 0))[0, 1]) < tol


def test_normal_pairs_are_standard_normal():
    z = np.array([normal_pair(KEY, k, 0, 0, 3) for k in range(50_000)])
    assert stats.kstest(z[:, 0], "norm").pvalue > 1e-3
    assert stats.kstest(z[:, 1], "norm").pvalue > 1e-3
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 5.0 / np.sqrt(len(z))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 10**7), st.integers(0, 511), st.integers(0, 511), st.integers(0, 14))
def test_draws_stay_in_the_unit_interval(k, i, j, s):
    assert 0.0 <= uniform(KEY, k, i, j, s) < 1.0
    z0, z1 = normal_pair(KEY, k, i, j, s)
    assert np.isfinite(z0) and np.isfinite(z1)
