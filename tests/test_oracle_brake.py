"""The oracle_brake bound (cavftc.controllers.oracle_brake): who brakes, that it brakes within the plant's
limit, and that it avoids the collisions nominal has where braking in time can."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import CAVConfig, rollout, summarize
from cavenv.controller import ControllerInput
from cavenv.geometry import Intersection
from cavftc.controllers.learned import hold_margin
from cavftc.controllers.oracle_brake import OracleBrake

PAPER = CAVConfig.from_yaml("configs/paper.yaml").replace(max_delta_r=1000.0, horizon=40.0)


def _view(cfg, vehicles, t=20.0):
    """A ControllerInput of vehicles [(approach, turn, p [m], p_dot [m/s])] on cfg's intersection."""
    inter = Intersection(cfg.intersection)
    n = cfg.max_vehicles
    X, route, active = np.zeros((n, 4)), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
    for i, (approach, turn, p, v) in enumerate(vehicles):
        route[i], X[i, 0], X[i, 2], active[i] = inter.route_index(approach, turn), p, v, True
    r_nom = X[:, :2] + [27.0, 0.0]
    return ControllerInput(t=t, X=X, active=active, r_nominal=r_nom, f_hat=np.zeros(n), detected=np.zeros(n, bool),
                           route=route, pred=np.full(n, -1), plan=np.zeros((n, 1, 4)), f_true=np.zeros(n))


def test_who_brakes():
    cfg = PAPER.replace(faults=[{"vehicle": 0, "onset": 5.0, "kind": "stop"}])
    oracle = OracleBrake()
    oracle.reset(cfg)
    view = _view(cfg, [("S", "straight", 150.0, 5.0),    # 0 the faulty car, before the box (200 m)
                       ("S", "straight", 100.0, 13.0),   # 1 behind it in its lane: brakes
                       ("S", "straight", 180.0, 13.0),   # 2 ahead of it: keeps its plan
                       ("W", "straight", 50.0, 13.0),    # 3 crossing, before its zone: brakes
                       ("W", "straight", 30.0, 13.0),    # 4 behind 3, which brakes: brakes too
                       ("N", "straight", 100.0, 13.0),   # 5 the opposite lane, never meets 0's: keeps it
                       ("E", "straight", 190.0, 13.0),   # 6 crossing the faulty car's path before it: brakes
                       ("E", "straight", 120.0, 13.0)])  # 7 behind 6: brakes
    B = oracle.braking_set(view)
    # 3 stops (at 59 m) short of the box, so it makes nobody brake but its follower 4
    assert B[:8].tolist() == [True, True, False, True, True, False, True, True]
    dr = oracle.act(view)
    np.testing.assert_allclose(dr[B, 0], -(27.0 + hold_margin(cfg)))
    assert not dr[~B].any()


def test_nothing_before_one_decision_step_after_the_onset():
    cfg = PAPER.replace(faults=[{"vehicle": 0, "onset": 5.0, "kind": "stop"}])
    oracle = OracleBrake()
    oracle.reset(cfg)
    assert not oracle.act(_view(cfg, [("S", "straight", 150.0, 5.0), ("S", "straight", 100.0, 13.0)],
                                t=5.0)).any()
    assert oracle.act(_view(cfg, [("S", "straight", 150.0, 5.0), ("S", "straight", 100.0, 13.0)],
                            t=5.0 + cfg.decision_dt))[1, 0] < 0.0


def test_it_refuses_a_set_point_bound_too_small_to_brake():
    with pytest.raises(ValueError, match="max_delta_r"):
        OracleBrake().reset(PAPER.replace(max_delta_r=30.0))
    with pytest.raises(ValueError, match="delay"):
        OracleBrake(delay=-1)


def test_it_avoids_the_accidents_nominal_has_within_the_brake_limit():
    """A stop fault on vehicle 2 at 5 s, seeds 0-7 (the first seeds, a rule fixed before running it):
    nominal collides on some, the oracle on none, never braking harder than b_max."""
    cfg = PAPER.replace(faults=[{"vehicle": 2, "onset": 5.0, "kind": "stop"}])
    nominal = oracle = 0
    for seed in range(8):
        nominal += summarize(rollout(cfg, None, seed))["collisions"] > 0
        m = summarize(rollout(cfg, OracleBrake(), seed))
        oracle += m["collisions"] > 0
        assert m["max_decel_mps2"] <= cfg.vehicle.max_brake + 1e-9
    assert nominal > 0 and oracle == 0
