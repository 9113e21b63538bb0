"""Route features of the learned policy (cavftc.controllers.route_features): known answers in one virtual lane."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv.config import make_config
from cavenv.controller import ControllerInput
from cavftc.controllers.route_features import FEATURE_NAMES, N_FEATURES, RouteFeatures

OWN = {name: k for k, name in enumerate(FEATURE_NAMES)}


def _view(X, route, t0, wrecks=None, active=None):
    n = len(X)
    X = np.asarray(X, float)
    plan = np.zeros((n, 1, 4))
    plan[:, 0, 0] = t0  # reserved at the route's start at t0, at 10 m/s
    plan[:, 0, 2] = 10.0
    return ControllerInput(t=0.0, X=X, active=np.ones(n, bool) if active is None else np.asarray(active),
                           r_nominal=np.stack([X[:, 0], X[:, 1]], axis=1), f_hat=np.zeros(n),
                           detected=np.zeros(n, bool), route=np.asarray(route), pred=np.full(n, -1), plan=plan,
                           age=np.zeros(n), wrecks=wrecks)


def _features(view):
    cfg = make_config({"demand": {"n_min": len(view.X), "n_max": len(view.X)}})
    rf = RouteFeatures()
    rf.reset(cfg)
    return rf(view), rf.cbf


def test_a_wreck_ahead_in_the_lane_is_the_braking_distance_gap():
    """A car at p = 20 m, 10 m/s, 40 m behind a wreck on its route: h = 40 - G - 10^2 / (2 b_f)."""
    wrecks = np.full((2, 4), np.nan)
    wrecks[1] = (60.0, 0.0, 0.0, 0.0)
    view = _view([(20.0, 0.0, 10.0, 0.0), (0.0, 0.0, 0.0, 0.0)], [0, 0], [0.0, 0.0], wrecks=wrecks,
                 active=[True, False])
    f, cbf = _features(view)
    G = cbf.lanes.gap[0, 0]
    assert f.shape == (2, N_FEATURES)
    assert f[0, OWN["own_engaged"]] == 1.0 and f[0, OWN["own_wreck"]] == 1.0
    assert f[0, OWN["own_h"]] == pytest.approx(40.0 - G - 100.0 / (2.0 * cbf.b_f))
    assert f[0, OWN["own_v_leader"]] == 0.0 and f[0, OWN["cross_engaged"]] == 0.0
    assert not f[1].any()  # not driving


def test_the_car_reserved_first_leads_and_only_the_follower_has_features():
    """Two cars on one route: the one reserved earlier leads; the follower's h is the gap minus G minus
    the difference of the braking distances at b_f and b_l."""
    view = _view([(20.0, 0.0, 15.0, 0.0), (45.0, 0.0, 10.0, 0.0)], [0, 0], [5.0, 0.0])
    f, cbf = _features(view)
    G = cbf.lanes.gap[0, 0]
    want = 25.0 - G - max(15.0 ** 2 / (2 * cbf.b_f) - 10.0 ** 2 / (2 * cbf.b_l), 0.0)
    assert f[0, OWN["own_engaged"]] == 1.0 and f[0, OWN["own_h"]] == pytest.approx(want)
    assert f[0, OWN["own_v_leader"]] == 10.0 and f[0, OWN["own_wreck"]] == 0.0
    assert not f[1].any()  # the leader follows nobody


def test_a_lone_car_has_no_features_and_reset_is_required():
    view = _view([(20.0, 0.0, 15.0, 0.0)], [0], [0.0])
    f, _ = _features(view)
    assert not f.any()
    with pytest.raises(RuntimeError, match="reset"):
        RouteFeatures()(view)
