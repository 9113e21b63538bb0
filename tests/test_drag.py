"""Air drag (21)-(22): the steady states it predicts, and an observer that knows it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import CAVConfig, rollout
from cavenv.schedule import setpoint_p
from cavenv.simulator import BatchScenario, SimParams, SimState, advance

LONG = {"demand": {"n_min": 1, "n_max": 1}, "intersection": {"approach_length": 2000.0}, "horizon": 60.0,
        "energy": {"drag_coefficient": 1.0}}


def _drag_constant(cfg: CAVConfig) -> float:
    e = cfg.energy
    return 0.5 * e.air_density * e.drag_coefficient * e.frontal_area / e.mass  # [1/m]


def _steady_speed_with_offset(cfg: CAVConfig, D: float, seconds: float = 40.0) -> float:
    """Hold the set-point D metres ahead of the car (r_p = p + D) and return the final speed."""
    params = SimParams.from_config(cfg)
    _, sc = single_vehicle(cfg, "S", "straight")
    batch = BatchScenario.stack([sc])
    st = SimState.initial(params, batch)
    v = cfg.vehicle
    dr = np.zeros((1, 1, 2))
    for _ in range(int(seconds / cfg.dt)):
        t_mid = (st.k + 0.5) * cfg.dt
        dr[0, 0, 0] = st.X[0, 0, 0] + D - setpoint_p(sc.phases, 0, -1, t_mid, v.kp, v.kd, v.kc)
        st, _, _ = advance(params, batch, st, dr, 1)
    return float(st.X[0, 0, 2])


def test_with_drag_the_steady_speed_for_a_set_point_drops_as_predicted():
    # p'' = k_p (r - p) - k_d p' - c p'^2 with r = p_k + D set at each step and held over it,
    # so r - p averages D - v dt / 2: k_d v + c v^2 = k_p (D - v dt / 2)
    D = 26.0
    off = CAVConfig.from_dict(LONG)
    on = off.replace(vehicle={"air_drag": True})
    kp, c = off.vehicle.kp, _drag_constant(off)
    kd = off.vehicle.kd + kp * off.dt / 2
    v_free = kp * D / kd
    v_drag = (-kd + np.sqrt(kd * kd + 4 * c * kp * D)) / (2 * c)
    assert _steady_speed_with_offset(off, D) == pytest.approx(v_free, rel=1e-5)
    assert v_free - v_drag > 0.05  # the effect is well above the tolerance (1.3e-4 m/s)
    assert _steady_speed_with_offset(on, D) == pytest.approx(v_drag, rel=1e-5)


def test_with_drag_a_ramp_set_point_is_tracked_with_the_predicted_extra_lag():
    # on the nominal ramp r* the loop keeps the speed M and lags by an extra c M^2 / k_p
    off = CAVConfig.from_dict(LONG)
    on = off.replace(vehicle={"air_drag": True})
    _, sc = single_vehicle(off, "S", "straight")
    a, b = rollout(off, None, 0, scenario=sc), rollout(on, None, 0, scenario=sc)
    k = np.searchsorted(a.t, 40.0)
    M = off.speed_limit
    assert b.X[k, 0, 2] == pytest.approx(M, abs=2e-4)  # the ripple of the held set-point
    assert a.X[k, 0, 0] - b.X[k, 0, 0] == pytest.approx(_drag_constant(off) * M * M / off.vehicle.kp, rel=1e-3)


def test_the_observer_models_the_known_drag():
    cfg = CAVConfig.from_dict(LONG).replace(vehicle={"air_drag": True})
    _, sc = single_vehicle(cfg, "S", "straight")
    tr = rollout(cfg, None, 0, scenario=sc)
    # no fault: the drag is in the observer's model, so f_hat stays at the rounding of its
    # start-of-step drag against the plant's mid-step drag
    assert np.abs(tr.f_hat[:, 0]).max() < 1e-3
    assert not np.isfinite(tr.detected_at[0])
