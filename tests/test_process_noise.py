"""Process noise of (20): Van Loan's covariance, its factor, and what the simulator draws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm

from cavenv import CAVConfig
from cavenv.process_noise import noise_factor, van_loan, vehicle_matrices_noise
from cavenv.schedule import build_scenario
from cavenv.simulator import BatchScenario, SimParams, SimState, advance


def test_van_loan_matches_the_double_integrator_closed_form():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    G = np.array([[0.0], [0.7]])
    dt = 0.05
    Phi, Q = van_loan(A, G, dt)
    q = 0.7 ** 2
    np.testing.assert_allclose(Phi, [[1.0, dt], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(Q, q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]), rtol=1e-12)


def test_van_loan_matches_the_integral_for_the_vehicle_loop():
    cfg = CAVConfig.from_dict({"noise": {"process_accel": 0.3}, "vehicle": {"kp": 0.8, "kd": 1.7}})
    A, G = vehicle_matrices_noise(cfg)
    dt = 0.1
    Phi, Q = van_loan(A, G, dt)
    ref, _ = quad_vec(lambda s: expm(A * s) @ G @ G.T @ expm(A * s).T, 0.0, dt, epsabs=1e-14)
    np.testing.assert_allclose(Phi, expm(A * dt), rtol=1e-12)
    np.testing.assert_allclose(Q, ref, rtol=1e-9, atol=1e-16)
    L = noise_factor(Q)
    np.testing.assert_allclose(L @ L.T, Q, rtol=1e-9, atol=1e-18)


def test_noise_factor_of_zero_is_zero():
    assert not noise_factor(np.zeros((4, 4))).any()


def test_the_simulator_draws_noise_with_the_van_loan_covariance():
    # the same state advanced one step with and without noise, in 4000 scenarios of a batch:
    # the differences are the draws w_k, with covariance Q_d (on the linear plant: the car enters at M, where
    # the governor of the limited plant would cut the draws that push it above M + tolerance)
    base = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 1.0, "vehicle": {"limits": False}})
    noisy = base.replace(noise={"process_accel": 0.5})
    params0, params1 = SimParams.from_config(base), SimParams.from_config(noisy)
    rng = np.random.default_rng(0)
    sc = build_scenario(base, params0.inter, rng)
    scenarios = [build_scenario(base, params0.inter, np.random.default_rng(s), vehicles=[(0, 0.0, 0.0)])
                 for s in range(4000)]
    batch = BatchScenario.stack(scenarios)
    assert sc.key != scenarios[0].key
    st = SimState.initial(params0, batch)
    dr = np.zeros((4000, 1, 2))
    a, _, _ = advance(params0, batch, st, dr, 1)
    b, _, _ = advance(params1, batch, st, dr, 1)
    w = (b.X - a.X)[:, 0, :]
    Q = van_loan(*vehicle_matrices_noise(noisy), noisy.dt)[1]
    emp = np.cov(w.T)
    for c in range(4):  # each variance within 5 standard errors (chi-square, 4000 samples)
        assert emp[c, c] == pytest.approx(Q[c, c], rel=5 * np.sqrt(2 / 4000))
    corr = Q[0, 2] / np.sqrt(Q[0, 0] * Q[2, 2])
    assert np.corrcoef(w[:, 0], w[:, 2])[0, 1] == pytest.approx(corr, abs=5 / np.sqrt(4000))
