"""Power and energy (23)-(25): known answers for a cruise, an acceleration and braking."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import CAVConfig, cavftc_v0, rollout, summarize


def test_cruise_energy_is_drag_plus_rolling_power_times_time():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 22.0})
    _, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    e, v = cfg.energy, cfg.speed_limit
    aero = 0.5 * e.air_density * e.drag_coefficient * e.frontal_area
    wheel = aero * v ** 3 + e.rolling_resistance * e.mass * e.gravity * v  # (24) at constant speed [W]
    # after the loop has settled on the held ramp; the speed at the sampling instants then sits
    # ~1e-4 m/s off M (the ripple of a staircase set-point), hence rtol 1e-4
    cruise = (tr.t >= 12.0) & tr.active[:, 0]
    np.testing.assert_allclose(tr.power[cruise, 0], wheel / e.drivetrain_efficiency, rtol=1e-4)
    energy = tr.power[cruise, 0].sum() * cfg.dt
    assert energy == pytest.approx(wheel / e.drivetrain_efficiency * cruise.sum() * cfg.dt, rel=1e-4)


def test_kinetic_energy_and_regeneration():
    # a left turn slows to the turn speed and speeds up again: over the dip the kinetic energy
    # comes back only through regeneration
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 40.0,
                               "energy": {"drag_coefficient": 0.0, "rolling_resistance": 0.0}})
    _, sc = single_vehicle(cfg, "N", "left")
    tr = rollout(cfg, None, 0, scenario=sc)
    e, on = cfg.energy, tr.active[:, 0]
    v = tr.X[on, 0, 2]
    dke = 0.5 * e.mass * np.diff(np.concatenate([[sc.phases[0, 0, 2]], v]) ** 2)
    expected = np.where(dke > 0, dke / e.drivetrain_efficiency, dke * e.regeneration_efficiency)
    np.testing.assert_allclose(tr.power[on, 0] * cfg.dt, expected, rtol=1e-9, atol=1e-9)
    no_regen = cfg.replace(energy={"drag_coefficient": 0.0, "rolling_resistance": 0.0, "regeneration": False})
    tr2 = rollout(no_regen, None, 0, scenario=sc)
    assert tr2.power.min() == 0.0 and summarize(tr2)["energy_kJ"] > summarize(tr)["energy_kJ"]


def test_env_reports_energy_and_the_energy_reward_option():
    base = cavftc_v0.parallel_env(horizon=5.0)
    priced = cavftc_v0.parallel_env(horizon=5.0, reward={"energy_weight": 2.0})
    base.reset(seed=0)
    priced.reset(seed=0)
    zero = {a: np.zeros(2, np.float32) for a in base.agents}
    _, r0, _, _, info = base.step(zero)
    _, r1, _, _, _ = priced.step(zero)
    for a in zero:
        assert info[a]["energy_J"] > 0.0
        assert r1[a] == pytest.approx(r0[a] - 2.0 * info[a]["energy_J"] / 1e3)


def test_grade_adds_the_climbing_power_and_returns_it_downhill():
    grade = 0.04
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 40.0,
                               "intersection": {"grade": grade}})
    inter, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc)
    flat = rollout(cfg.replace(intersection={"grade": 0.0}), None, 0, scenario=sc)
    e, v = cfg.energy, cfg.speed_limit
    climb = e.mass * e.gravity * grade * v  # M g dh/dt at constant speed [W]
    row = inter.table[sc.route[0]]
    from cavenv.geometry import C_LBOX, C_LIN

    p = tr.X[:, 0, 0]
    up = tr.active[:, 0] & (tr.t >= 12.0) & (p < row[C_LIN] - 1.0)
    down = tr.active[:, 0] & (p > row[C_LIN] + row[C_LBOX] + 1.0)
    np.testing.assert_allclose(tr.power[up, 0] - flat.power[up, 0], climb / e.drivetrain_efficiency, rtol=1e-3)
    # downhill the climb comes back: less power drawn (more than the rolling and drag power here,
    # so the battery regenerates)
    assert np.all(tr.power[down, 0] < flat.power[down, 0])
    assert np.all(tr.power[down, 0] < 0.0)
