"""The plant's physical limits (cavenv.vehicle_limits): bounded acceleration and braking, the speed
governor, their integration against scipy's solve_ivp, and a diagnosis that reads a car at a limit
as healthy."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from cavenv import CAVConfig, rollout, summarize
from cavenv.vehicle_limits import (
    LIMIT_ACCEL,
    LIMIT_BRAKE,
    LIMIT_FREE,
    LIMIT_GOVERNOR,
    LIMIT_HELD,
    constant_accel,
    govern,
    saturate,
)

ALONE = {"demand": {"n_min": 1, "n_max": 1}, "horizon": 30.0, "intersection": {"approach_length": 400.0}}


class Schedule:
    """Delta r_p [m] as a step function of time: ``steps`` [(t_from [s], delta_r_p [m]), ...]."""

    name = "schedule"

    def __init__(self, steps):
        self.steps = steps

    def reset(self, config, seed=None):
        pass

    def act(self, obs):
        dr = np.zeros((len(obs.active), 2))
        for t0, value in self.steps:
            if obs.t >= t0 - 1e-9:
                dr[:, 0] = value
        return dr


def _alone(steps, **cfg):
    config = CAVConfig.from_dict({**ALONE, "max_delta_r": 1000.0, **cfg})
    _, sc = single_vehicle(config, "S", "straight")
    return config, rollout(config, Schedule(steps), 0, scenario=sc)


# ----------------------------------------------------------------------------- the step functions
def test_saturate_and_the_exact_constant_acceleration_step():
    assert saturate(2.0, 3.0, 9.0) == (2.0, LIMIT_FREE)
    assert saturate(5.0, 3.0, 9.0) == (3.0, LIMIT_ACCEL)
    assert saturate(-12.0, 3.0, 9.0) == (-9.0, LIMIT_BRAKE)
    assert constant_accel(10.0, 4.0, -2.0, 0.5) == (10.0 + 2.0 - 0.25, 3.0)
    p, v = constant_accel(10.0, 0.5, -9.0, 0.1)  # stops inside the step, after 0.5^2 / 18 m
    assert v == 0.0 and p == pytest.approx(10.0 + 0.25 / 18.0, rel=1e-12)


def test_the_governor_cuts_a_constant_acceleration_step_exactly():
    # 13 m/s + 3 m/s^2 over 0.5 s would end at 14.5: M = 14 is reached after 1/3 s, then held
    p, v, cut = govern(10.0 + 13.0 * 0.5 + 0.5 * 3.0 * 0.25, 14.5, 10.0, 13.0, 14.0, 0.5)
    assert v == 14.0 and cut == pytest.approx(0.5)
    ts = 1.0 / 3.0
    assert p == pytest.approx(10.0 + 13.0 * ts + 1.5 * ts * ts + 14.0 * (0.5 - ts), rel=1e-12)
    assert govern(5.0, 13.9, 0.0, 13.0, 14.0, 0.5) == (5.0, 13.9, 0.0)  # below M: untouched


# ----------------------------------------------------------------------------- the plant
def _continuous(tr, cfg):
    """The saturated loop in continuous time, p'' = sat(k_p (r_p - p) - k_d p') with the governor
    and the floor, r_p held over each physics step as the kernel holds it, by solve_ivp (events at
    the standstill and at M), from the vehicle's first state on."""
    v = cfg.vehicle
    M, dt = cfg.speed_limit + cfg.speed_tolerance, cfg.dt  # the governor
    k = np.flatnonzero(tr.active[:, 0])
    x = np.array([tr.X[k[0], 0, 0], tr.X[k[0], 0, 2]])
    out = [x.copy()]
    for row in k[1:]:
        r = tr.r[row, 0, 0]

        def accel(_, s, r=r):
            a = min(max(v.kp * (r - s[0]) - v.kd * s[1], -v.max_brake), v.max_accel)
            if (s[1] >= M and a > 0.0) or (s[1] <= 0.0 and a < 0.0):
                return 0.0
            return a

        def stop(_, s):
            return s[1]

        def at_m(_, s):
            return s[1] - M

        t0 = 0.0
        while t0 < dt - 1e-15:
            sol = solve_ivp(lambda t, s: [s[1], accel(t, s)], (t0, dt), x, rtol=1e-10, atol=1e-12,
                            events=(stop, at_m), max_step=dt / 4)
            x = sol.y[:, -1].copy()
            hit = [e for e in sol.t_events if len(e) and e[0] > t0 + 1e-12]
            t0 = min(e[0] for e in hit) if hit and sol.status == 1 else dt
            x[1] = min(max(x[1], 0.0), M)
            if sol.status == 1:
                x[1] = 0.0 if abs(x[1]) < 1e-6 else x[1]
                x[1] = M if abs(x[1] - M) < 1e-6 else x[1]
        out.append(x.copy())
    return k, np.array(out)


def test_the_limited_step_against_solve_ivp_through_brake_governor_and_drive_limits():
    """Emergency braking (a set-point 300 m behind: the brake limit to a standstill), then the
    set-point 60 m ahead (the drive limit, then the governor), against the continuous saturated
    loop; the method's error is one step's change of the command at each switch."""
    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0), (12.0, 60.0), (20.0, 0.0)])
    codes = set(np.unique(tr.limit[tr.active[:, 0], 0]).tolist())
    assert {LIMIT_BRAKE, LIMIT_ACCEL, LIMIT_GOVERNOR} <= codes  # the case exercises every limit
    k, ref = _continuous(tr, cfg)
    err_p = np.abs(tr.X[k, 0, 0] - ref[:, 0]).max()
    err_v = np.abs(tr.X[k, 0, 2] - ref[:, 1]).max()
    assert err_p < 1e-3 and err_v < 1e-3, (err_p, err_v)  # measured 0.34 mm, 0.16 mm/s


def test_no_applied_acceleration_beyond_the_limits_and_no_speed_above_m():
    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0), (12.0, 60.0), (20.0, 0.0)])
    a = np.diff(tr.X[:, 0, 2]) / cfg.dt
    moving = tr.active[1:, 0] & tr.active[:-1, 0]
    assert a[moving].min() >= -cfg.vehicle.max_brake - 1e-9
    assert a[moving].max() <= cfg.vehicle.max_accel + 1e-9
    assert tr.X[tr.active[:, 0], 0, 2].max() <= cfg.speed_limit + cfg.speed_tolerance
    m = summarize(tr)
    assert m["max_decel_mps2"] == pytest.approx(cfg.vehicle.max_brake)
    assert m["speeding_s"] == 0.0 and m["limit_s"] > 0.0 and m["governor_s"] > 0.0


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 25.0), st.floats(-500.0, 500.0)), min_size=1, max_size=6),
       st.floats(1.0, 6.0), st.floats(3.0, 10.0))
# found by this test: the command is inside the limits at t_k = 0.15 s and the linear step leaves
# them (-3.034 m/s^2 against b_max = 3) as the command drifts within the step
@example(steps=[(0.0, -4.0)], a_max=1.0, b_max=3.0)
def test_any_set_point_sequence_stays_within_the_limits(steps, a_max, b_max):
    cfg, tr = _alone(sorted(steps), vehicle={"max_accel": a_max, "max_brake": b_max}, horizon=25.0)
    a = np.diff(tr.X[:, 0, 2]) / cfg.dt
    moving = tr.active[1:, 0] & tr.active[:-1, 0]
    assert a[moving].min(initial=0.0) >= -b_max - 1e-9
    assert a[moving].max(initial=0.0) <= a_max + 1e-9
    assert tr.X[:, 0, 2].max() <= cfg.speed_limit + cfg.speed_tolerance and tr.X[:, 0, 2].min() >= 0.0


def test_limits_off_is_the_unlimited_linear_plant():
    """The same emergency brake without limits decelerates far beyond any brake (k_p x 300 m)."""
    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0)], vehicle={"limits": False})
    assert summarize(tr)["max_decel_mps2"] > 100.0
    assert not tr.limit.any()


# ----------------------------------------------------------------------------- diagnosis
@pytest.mark.parametrize("estimator", ["adaptive_observer", "kalman"])
def test_a_healthy_car_at_its_brake_limit_for_5_s_is_no_fault(estimator):
    """Braking at b_max from M (the set-point 300 m behind) takes 1.5 s to a standstill; held
    behind for 5 s in all, then released."""
    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0), (10.0, 0.0)], diagnosis={"estimator": estimator})
    on = tr.active[:, 0]
    braking = on & (tr.limit[:, 0] == LIMIT_BRAKE)
    assert braking.sum() * cfg.dt > 1.0  # it brakes at the limit until it stands
    assert np.abs(tr.f_hat[on, 0]).max() < 1e-6
    assert not np.isfinite(tr.detected_at[0])


@pytest.mark.parametrize("estimator", ["adaptive_observer", "kalman"])
def test_a_car_held_at_m_behind_its_plan_for_20_s_is_no_fault(estimator):
    """A set-point 30 m ahead: the loop asks for more speed, the governor holds the car at M."""
    cfg, tr = _alone([(0.0, 0.0), (2.0, 30.0), (22.0, 0.0)], diagnosis={"estimator": estimator})
    on = tr.active[:, 0]
    governed = on & (tr.limit[:, 0] == LIMIT_GOVERNOR)
    assert governed.sum() * cfg.dt > 18.0
    assert np.abs(tr.f_hat[on, 0]).max() < 1e-6
    assert not np.isfinite(tr.detected_at[0])


NOISY = {"noise": {"process_accel": 0.02, "position": 0.01, "speed": 0.01}, "diagnosis": {"threshold": 0.2}}


@pytest.mark.parametrize("estimator", ["adaptive_observer", "kalman"])
def test_a_car_standing_on_its_brakes_for_20_s_under_noise_is_no_fault(estimator):
    """Braked to a standstill with the set-point 300 m behind, it stands for about 18 s with process
    and sensor noise (the safety sweep's lossy setting): the brakes hold it, so nothing moves it
    and f_hat stays where it was.  Before the brake hold the noise lifted it on about half its
    steps and the floor cut it back on the others (it crept 7.6 mm here), and in the safety sweep's
    longer queues f_hat drifted to false alarms."""
    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0), (25.0, 0.0)],
                     **{**NOISY, "diagnosis": {**NOISY["diagnosis"], "estimator": estimator}})
    on = tr.active[:, 0]
    held = on & (tr.limit[:, 0] == LIMIT_HELD)
    assert held.sum() * cfg.dt > 15.0
    k = np.flatnonzero(held)
    assert np.ptp(tr.X[k, 0, 0]) == 0.0 and np.all(tr.X[k, 0, 2] == 0.0)  # it does not move
    assert np.abs(tr.f_hat[held, 0]).max() < 0.1
    assert not np.isfinite(tr.detected_at[0])
    at_bound = on & ((tr.limit[:, 0] == LIMIT_ACCEL) | (tr.limit[:, 0] == LIMIT_BRAKE))
    assert summarize(tr)["limit_s"] == pytest.approx(at_bound.sum() * cfg.dt)  # the hold is not a limit's time


def test_the_brake_hold_is_what_the_floor_does_without_noise():
    """Without noise a standing car pushed back stays put under the floor alone: the hold changes
    the record's code, not the motion."""
    _, held = _alone([(0.0, 0.0), (5.0, -300.0), (25.0, 0.0)])
    _, linear = _alone([(0.0, 0.0), (5.0, -300.0), (25.0, 0.0)], vehicle={"limits": False})
    standing = held.limit[:, 0] == LIMIT_HELD
    assert standing.any()
    assert np.all(linear.X[standing, 0, 2] == 0.0)  # the linear plant's floor holds it too


def test_without_the_limits_in_the_estimator_the_brake_limit_reads_as_a_fault():
    """What the test above guards against: the same run seen through an unlimited model (the
    plant limited, the estimator told nothing) shows a fault of several m/s^2."""
    from cavenv.diagnosis import run_observer
    from cavenv.simulator import SimParams

    cfg, tr = _alone([(0.0, 0.0), (5.0, -300.0), (10.0, 0.0)])
    params = SimParams.from_config(cfg)
    on = np.flatnonzero(tr.active[:, 0])
    y = tr.X[on, 0]
    _, fh = run_observer(params.model, params.observer, y, tr.r[on, 0])
    assert np.abs(fh).max() > 1.0
