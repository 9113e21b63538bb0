"""The per-vehicle, variable-horizon objective (27)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import CAVConfig, per_vehicle_objective, rollout, summarize
from cavenv.metrics import driven_rows


def test_a_lone_cruise_at_the_limit_costs_only_its_energy():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 40.0})
    _, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc)
    J = per_vehicle_objective(tr)
    on = tr.active[:, 0]
    assert J["T1_s"][0] == pytest.approx(0.0) and J["T2_s"][0] == pytest.approx(on.sum() * cfg.dt)
    assert J["tracking"][0] < 1e-6 and J["setpoint"][0] == 0.0  # at M all the way, Delta r = 0
    assert J["energy_kJ"][0] == pytest.approx(tr.power[:, 0].sum() * cfg.dt / 1e3)
    assert J["J"][0] == pytest.approx(J["tracking"][0] + J["energy_kJ"][0])
    assert summarize(tr)["J27_mean"] == pytest.approx(J["J"][0])


def test_each_vehicle_is_averaged_over_its_own_interval():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 60.0})
    inter, sc = single_vehicle(cfg, "E", "straight")
    from cavenv.schedule import build_scenario

    late = inter.route_index("W", "straight")
    sc = build_scenario(cfg, inter, None, vehicles=[(sc.route[0], 0.0, 0.0), (late, 12.0, 0.0)])
    tr = rollout(cfg, None, 0, scenario=sc)
    J = per_vehicle_objective(tr)
    assert J["T1_s"][1] == pytest.approx(12.0, abs=cfg.dt)
    for i in range(2):
        on, driven = tr.active[:, i], driven_rows(tr)[:, i]
        assert driven.sum() == on.sum() + 1  # the step it leaves the road on is integrated too
        expected = np.sum((cfg.speed_limit - tr.X[driven, i, 2]) ** 2) * cfg.dt / (on.sum() * cfg.dt)
        assert J["tracking"][i] == pytest.approx(expected)
        assert J["T2_s"][i] - J["T1_s"][i] == pytest.approx(on.sum() * cfg.dt)


def test_a_vehicle_that_never_drove_is_nan():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 5.0})
    inter, sc = single_vehicle(cfg, "E", "straight")
    from cavenv.schedule import build_scenario

    sc = build_scenario(cfg, inter, None, vehicles=[(sc.route[0], 10.0, 0.0)])  # due after the horizon
    tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    assert np.isnan(per_vehicle_objective(tr)["J"][0])
