"""The adaptive observer (13)-(15): known answers, stability range, and the kernel's copy."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle
from hypothesis import given, settings
from hypothesis import strategies as st

from cavenv import rollout
from cavenv.adaptive_observer import design_observer, stable_rate_range
from cavenv.config import CAVConfig, VehicleConfig
from cavenv.diagnosis import run_observer
from cavenv.group_model import DiscreteVehicle

DT = 0.01
MODEL = DiscreteVehicle.from_config(VehicleConfig(), DT)


def plant(f: np.ndarray, T: int, v0: float = 13.4) -> tuple[np.ndarray, np.ndarray]:
    """A cruising vehicle with the lead set-point of a ramp, exact ZOH, fault f[k] (m/s^2)."""
    X = np.zeros((T, 4))
    X[0] = [0.0, 0.0, v0, 0.0]
    r = np.zeros((T, 2))
    for k in range(T - 1):
        r[k, 0] = v0 * (k + 0.5) * DT + 2.0 * v0  # kd/kp = 2 s lead
        X[k + 1] = MODEL.Phi @ X[k] + MODEL.Gamma_r @ r[k] + MODEL.Gamma_u * f[k]
    return X, r


def settle_time(f_hat: np.ndarray, f_true: float, onset: int, tol: float = 0.05) -> float:
    """Time [s] after onset after which |f_hat - f| stays within tol |f|."""
    bad = np.flatnonzero(np.abs(f_hat[onset:] - f_true) > tol * abs(f_true))
    return 0.0 if len(bad) == 0 else (bad[-1] + 1) * DT


def test_zero_without_fault():
    X, r = plant(np.zeros(2000), 2000)
    _, f_hat = run_observer(MODEL, design_observer(MODEL, 0.0, 2.5, DT), X, r)
    assert np.abs(f_hat).max() < 1e-12


@pytest.mark.parametrize("pole, rate, expected", [(0.0, 2.5, 1.19), (0.5, 2.5, 0.57), (0.0, 5.0, 0.59)])
def test_step_fault_settles_as_stated(pole, rate, expected):
    # lambda = 0: f_tilde_k = (1 - gamma)^k f_0 -> 5 % after ln 0.05 / ln(1 - gamma) steps
    f = np.where(np.arange(3000) >= 100, -0.5, 0.0)
    X, r = plant(f, 3000)
    _, f_hat = run_observer(MODEL, design_observer(MODEL, pole, rate, DT), X, r)
    assert settle_time(f_hat, -0.5, 101) == pytest.approx(expected, abs=0.02)
    assert f_hat[-1] == pytest.approx(-0.5, abs=1e-9)  # no bias: same exact model as the plant


def test_known_answer_deadbeat_pole():
    # with lambda = 0 the estimation error contracts by exactly (1 - gamma) per step (f[100]
    # first shows in X[101], so f_hat[101] is the first update)
    gamma = 2.5 * DT
    f = np.where(np.arange(400) >= 100, -0.5, 0.0)
    X, r = plant(f, 400)
    _, f_hat = run_observer(MODEL, design_observer(MODEL, 0.0, 2.5, DT), X, r)
    k = np.arange(102, 400)
    np.testing.assert_allclose(f_hat[k] + 0.5, 0.5 * (1 - gamma) ** (k - 100), atol=1e-12)


@pytest.mark.parametrize("pole", [0.0, 0.5, 0.9])
def test_stable_range_is_sharp(pole):
    lo, hi = stable_rate_range(pole, DT)
    design_observer(MODEL, pole, 0.98 * hi, DT)
    with pytest.raises(ValueError, match=r"stable range is \(0, "):
        design_observer(MODEL, pole, 1.001 * hi, DT)
    with pytest.raises(ValueError, match="adaptation_rate"):
        design_observer(MODEL, pole, 0.0, DT)
    # inside: the error decays; just outside: it grows (the Jury bound is exact)
    f = np.where(np.arange(3000) >= 10, -0.5, 0.0)
    X, r = plant(f, 3000)
    _, inside = run_observer(MODEL, design_observer(MODEL, pole, 0.98 * hi, DT), X, r)
    assert abs(inside[-1] + 0.5) < 1e-3
    g = design_observer(MODEL, pole, 0.98 * hi, DT)
    unstable = type(g)(g.lam, 1.02 * hi * DT, g.F)
    _, outside = run_observer(MODEL, unstable, X, r)
    assert abs(outside[-1] + 0.5) > 1.0


def test_unstable_pole_refused():
    with pytest.raises(ValueError, match="observer_pole"):
        design_observer(MODEL, 1.0, 2.5, DT)


def test_config_refuses_an_unstable_gain_with_the_range():
    with pytest.raises(ValueError, match=r"diagnosis\.adaptation_rate: .*stable range is \(0, 200\)"):
        CAVConfig.from_dict({"diagnosis": {"adaptation_rate": 250.0}})


@settings(max_examples=30, deadline=None)
@given(pole=st.floats(0.0, 0.95), share=st.floats(0.02, 0.9), f0=st.floats(-3.0, 3.0))
def test_any_stable_gain_converges_to_a_constant_fault(pole, share, f0):
    lo, hi = stable_rate_range(pole, DT)
    f = np.full(4000, f0)
    X, r = plant(f, 4000)
    _, f_hat = run_observer(MODEL, design_observer(MODEL, pole, share * hi, DT), X, r)
    assert abs(f_hat[-1] - f0) < 1e-6 + 1e-3 * abs(f0)


def test_kernel_observer_equals_the_reference():
    # the compiled kernel runs the same equations (in an algebraically rearranged form)
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 20.0,
                               "diagnosis": {"observer_pole": 0.3},
                               "faults": [{"vehicle": 0, "onset": 3.0, "kind": "ramp", "magnitude": -0.8,
                                           "duration": 2.0}]})
    _, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    model = DiscreteVehicle.from_config(cfg.vehicle, cfg.dt)
    gains = design_observer(model, 0.3, cfg.diagnosis.adaptation_rate, cfg.dt)
    k = np.flatnonzero(tr.active[:, 0])
    y = np.vstack([[sc.phases[0, 0, 1], 0.0, sc.phases[0, 0, 2], 0.0], tr.X[k, 0]])
    r = np.vstack([tr.r[k, 0], [0.0, 0.0]])
    _, f_hat = run_observer(model, gains, y, r)
    np.testing.assert_allclose(tr.f_hat[k, 0], f_hat[1:], atol=1e-10)


def test_detection_and_isolation_in_the_kernel():
    cfg = CAVConfig.from_dict({"faults": [{"vehicle": 3, "onset": 4.0, "kind": "bias", "magnitude": -0.5}]})
    tr = rollout(cfg, None, 0)
    on = tr.t >= 4.0
    assert np.abs(tr.f_hat[~on]).max() < 1e-9  # no false alarm before the fault
    others = np.delete(tr.f_hat, 3, axis=1)
    assert np.abs(others).max() < cfg.diagnosis.threshold / 10  # isolation: only cav_3 estimates a fault
    late = tr.t >= 4.0 + 1.3
    np.testing.assert_allclose(tr.f_hat[late & tr.active[:, 3], 3], -0.5, atol=0.025)


def test_sensor_bias_is_not_observable_by_the_adaptive_observer():
    # the vehicle's own loop and its broadcast state agree: a documented blind spot (only the
    # jump of the measurement at the onset shows, far below the detection threshold)
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 20.0,
                               "faults": [{"vehicle": 0, "onset": 3.0, "kind": "sensor_bias", "magnitude": 2.0}]})
    _, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    after = (tr.t > 3.0) & tr.active[:, 0]
    assert np.abs(tr.f_hat[after, 0]).max() < cfg.diagnosis.threshold / 2  # never detected
    assert np.abs(tr.f_hat[after & (tr.t > 6.0), 0]).max() < 1e-4
    assert np.abs(tr.f[after, 0]).max() > 1.0  # although the equivalent fault is large
