"""The Kalman-filter fault estimator (VII.B): the textbook equations, convergence under noise,
predict-only over lost messages, and detection."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import CAVConfig, rollout
from cavenv.estimator_layout import D_LIM, KALMAN_WORK_ROWS, N_SLABS
from cavenv.group_model import DiscreteVehicle
from cavenv.kalman_estimator import design_kalman, kalman_predict, kalman_update
from cavenv.schedule import build_scenario
from cavenv.simulator import DRIVING, BatchScenario, SimParams, SimState, advance
from cavenv.vehicle_limits import limit_slab

NOISY = {"process_accel": 0.02, "position": 0.01, "speed": 0.01}


def _limits(cfg):
    """Packed matrices holding only the plant's limits of ``cfg`` (None: unlimited): what kalman_predict reads."""
    dm = np.zeros((N_SLABS, 5, 5))
    dm[D_LIM] = limit_slab(cfg)
    return dm


def _model(cfg):
    return DiscreteVehicle.from_config(cfg.vehicle, cfg.dt)


def test_predict_and_update_are_the_textbook_equations():
    cfg = CAVConfig.from_dict({"noise": NOISY, "diagnosis": {"estimator": "kalman"}})
    m = _model(cfg)
    kf = design_kalman(cfg, m)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    z = rng.normal(size=5)
    z[2] = 5.0  # driving: the speed floor (tested below) does not act
    Pp, zp = P.copy(), z.copy()
    kalman_predict(kf.Phi_a, kf.Q_a, m.Gamma_r, m.Gamma_u, _limits(None), zp, Pp, 3.0, 0.5, -0.2, 0.0, 0,
                   np.empty((6, 5)))
    u = np.concatenate([m.Gamma_r @ [3.0, 0.5] + m.Gamma_u * -0.2, [0.0]])
    np.testing.assert_allclose(zp, kf.Phi_a @ z + u, rtol=1e-12)
    np.testing.assert_allclose(Pp, kf.Phi_a @ P @ kf.Phi_a.T + kf.Q_a, rtol=1e-12)
    y = rng.normal(size=4)
    H = np.hstack([np.eye(4), np.zeros((4, 1))])
    R = np.diag(kf.R)
    K = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + R)
    z_ref = zp + K @ (y - H @ zp)
    P_ref = (np.eye(5) - K @ H) @ Pp
    kalman_update(zp, Pp, y, kf.R, np.empty((KALMAN_WORK_ROWS, 5)))
    np.testing.assert_allclose(zp, z_ref, rtol=1e-9)
    np.testing.assert_allclose(Pp, P_ref, rtol=1e-7, atol=1e-12)


def test_the_model_is_the_exact_plant_with_a_random_walk_fault():
    cfg = CAVConfig.from_dict({"noise": NOISY, "diagnosis": {"fault_walk": 0.3}})
    m = _model(cfg)
    kf = design_kalman(cfg, m)
    np.testing.assert_array_equal(kf.Phi_a[:4, :4], m.Phi)
    np.testing.assert_array_equal(kf.Phi_a[:4, 4], m.Gamma_u)
    np.testing.assert_array_equal(kf.Phi_a[4], [0, 0, 0, 0, 1])
    assert kf.Q_a[4, 4] == pytest.approx(0.3 ** 2 * cfg.dt)
    np.testing.assert_allclose(kf.R, [1e-4, 1e-4, 1e-4, 1e-4])  # the sensor noise, 1 cm and 1 cm/s
    bare = design_kalman(CAVConfig(), m)  # no sensor noise: the floors keep R > 0
    assert np.all(bare.R > 0) and not bare.Q_a[:4, :4].any()


def _faulty_run(estimator: str, noise: dict, seed: int = 0, limits: bool = True):
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 30.0, "vehicle": {"limits": limits},
                               "intersection": {"approach_length": 400.0}, "noise": noise,
                               "diagnosis": {"estimator": estimator, "fault_walk": 0.1, "threshold": 0.2},
                               "faults": [{"vehicle": 0, "onset": 5.0, "kind": "bias", "magnitude": -0.5}]})
    _, sc = single_vehicle(cfg, "S", "straight")
    sc = build_scenario(cfg, SimParams.from_config(cfg).inter, np.random.default_rng(seed),
                        vehicles=[(sc.route[0], 0.0, 0.0)])
    return rollout(cfg, None, seed, scenario=sc)


def test_the_kalman_estimate_converges_under_noise():
    """On the linear plant (limits off), where the fault is observable on every step."""
    errs = {}
    for est in ("kalman", "adaptive_observer"):
        tr = _faulty_run(est, NOISY, limits=False)
        late = tr.active[:, 0] & (tr.t > 12.0)
        e = tr.f_hat[late, 0] - tr.f[late, 0]
        errs[est] = np.sqrt(np.mean(e ** 2))
        if est == "kalman":
            assert abs(e.mean()) < 0.02  # unbiased
            assert 5.0 < tr.detected_at[0] < 6.0
            early = tr.active[:, 0] & (tr.t < 5.0)
            assert np.abs(tr.f_hat[early, 0][100:]).max() < 0.2  # no false alarm before the fault
    assert errs["kalman"] < 0.05
    assert errs["kalman"] < errs["adaptive_observer"]  # the filter is built for this noise


@pytest.mark.parametrize("est", ["kalman", "adaptive_observer"])
def test_on_the_limited_plant_a_cruising_car_reads_as_before(est):
    """With the limits on (the governor at M + speed_tolerance, cavenv.vehicle_limits), a car cruising
    at M under noise does not push against the governor, so its estimate is the linear plant's: no
    false alarm before the fault, detection within a second, late f_hat unbiased.  (With the
    governor at M itself the estimators learnt only from the steps the noise had not pushed up:
    f_hat drifted, a prior swing stuck at +0.8 m/s^2.)"""
    tr = _faulty_run(est, NOISY)
    early = tr.active[:, 0] & (tr.t < 5.0)
    assert np.abs(tr.f_hat[early, 0][100:]).max() < 0.2
    assert 5.0 < tr.detected_at[0] < 6.0
    late = tr.active[:, 0] & (tr.t > 12.0)
    assert abs(np.mean(tr.f_hat[late, 0] + 0.5)) < 0.02


def test_without_noise_the_kalman_filter_finds_the_fault_exactly():
    tr = _faulty_run("kalman", {})
    late = tr.active[:, 0] & (tr.t > 15.0)
    np.testing.assert_allclose(tr.f_hat[late, 0], -0.5, atol=1e-3)


def test_predict_only_over_lost_messages_grows_the_covariance():
    cfg = CAVConfig.from_dict({"horizon": 20.0, "noise": NOISY, "diagnosis": {"estimator": "kalman"},
                               "channel": {"drop_model": "bernoulli", "drop_rate": 0.5}})
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, np.random.default_rng(0))])
    st = SimState.initial(params, batch)
    zero = np.zeros((1, cfg.max_vehicles, 2))
    last = np.full(cfg.max_vehicles, -1)
    by_gap: dict[int, list] = {}
    for _ in range(1500):
        st, _, _ = advance(params, batch, st, zero, 1)
        N = cfg.max_vehicles
        for j in range(N):
            if st.status[0, j] == DRIVING and st.rx_new[0, N, j]:
                s = st.rx_s[0, N, j]
                if last[j] >= 0 and s > 300:  # after the filter's start-up
                    by_gap.setdefault(int(s - last[j]), []).append(st.P[0, j, 4, 4])
                last[j] = s
    one, long = np.mean(by_gap[1]), np.mean([p for g, ps in by_gap.items() if g >= 3 for p in ps])
    assert long > one  # a message after a gap is weighed against a wider prediction


def test_a_threshold_inside_the_estimates_noise_is_refused_with_a_warning():
    noisy = CAVConfig.from_dict({"noise": NOISY, "diagnosis": {"estimator": "kalman", "fault_walk": 0.1}})
    sigma = design_kalman(noisy, _model(noisy)).steady_fault_std()
    assert 0.02 < sigma < 0.1
    with pytest.warns(UserWarning, match="diagnosis.threshold"):
        SimParams.from_config(noisy.replace(diagnosis={"threshold": 2.9 * sigma}))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SimParams.from_config(noisy.replace(diagnosis={"threshold": 3.1 * sigma}))
        SimParams.from_config(CAVConfig(diagnosis={"estimator": "kalman"}))  # no noise: tiny sigma


def test_the_steady_state_covariance_is_what_the_filter_reaches():
    """On the linear plant: a step the governor cuts holds P_ff (test above), which the Riccati
    recursion of steady_fault_std does not model."""
    cfg = CAVConfig.from_dict({"horizon": 10.0, "noise": NOISY, "vehicle": {"limits": False},
                               "diagnosis": {"estimator": "kalman", "fault_walk": 0.1, "threshold": 0.3}})
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, np.random.default_rng(0))])
    st, _, _ = advance(params, batch, SimState.initial(params, batch), np.zeros((1, cfg.max_vehicles, 2)), 500)
    on = st.status[0] == DRIVING
    np.testing.assert_allclose(np.sqrt(st.P[0, on, 4, 4]), params.kalman.steady_fault_std(), rtol=1e-4)


def test_predict_keeps_the_speed_floor():
    """A car braking at a standstill is predicted standing, as the plant holds it (issue 8)."""
    cfg = CAVConfig.from_dict({"noise": NOISY, "diagnosis": {"estimator": "kalman"}})
    m = _model(cfg)
    kf = design_kalman(cfg, m)
    z = np.array([50.0, 0.0, 0.0, 0.0, 0.0])
    P = np.eye(5)
    kalman_predict(kf.Phi_a, kf.Q_a, m.Gamma_r, m.Gamma_u, _limits(cfg), z, P, 20.0, 0.0, 0.0, 0.0, 0,
                   np.empty((6, 5)))  # r behind
    assert z[2] == 0.0 and z[0] == 50.0
