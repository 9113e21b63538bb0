"""Issue 8's reproducers: each case ran unsafe (or mis-measured) before its fix.

The scenarios are the ones reported, as written (configs, faults and seeds unchanged).
"""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import make_config, rollout, summarize
from cavenv.adaptive_observer import design_observer
from cavenv.diagnosis import run_observer
from cavenv.group_model import DiscreteVehicle, speed_floor
from cavenv.metrics import contact_rows
from cavftc.controllers.collaborative_ftc import CollaborativeFTC
from cavftc.eval.reproduce import REPRODUCE_CONFIG
from cavftc.eval.uncertainty_sweep import UNCERTAINTY_CONFIG

REPRO = make_config(REPRODUCE_CONFIG)


def test_ftc_does_not_make_the_reported_safe_run_unsafe():
    """Case 1: without FTC safe; the FTC used to jump a displaced car back to Delta r = 0
    (a 26.8 m step of its set-point), and a faulty car ran into it."""
    cfg = REPRO.replace(faults=[{"vehicle": 9, "onset": 5.0, "kind": "bias", "magnitude": -0.9}])
    assert summarize(rollout(cfg, None, 1))["collisions"] == 0
    ftc = CollaborativeFTC()
    s = summarize(rollout(cfg, ftc, 1))
    assert s["collisions"] == 0 and s["delta_violation_steps"] == 0
    assert any(entry["accepted"] > 0 for entry in ftc.log)  # it did act
    assert all(entry["accepted"] in (0.0, 0.25, 0.5, 1.0) for entry in ftc.log)


def test_braking_to_a_standstill_is_no_fault():
    """Case 2: a healthy car braked to a stop (the speed floor holds it) was declared faulty."""
    cfg = REPRO.replace(faults=[{"vehicle": 2, "onset": 7.1, "kind": "stop"}])
    for controller in (None, CollaborativeFTC()):
        tr = rollout(cfg, controller, 719507)
        healthy = np.arange(len(tr.present)) != 2
        assert not np.isfinite(tr.detected_at[healthy]).any(), tr.detected_at
        assert np.isfinite(tr.detected_at[2])
        assert summarize(tr)["collisions"] == 0


def test_a_car_held_at_a_standstill_leaves_the_estimate_at_zero():
    """The adaptive observer models the speed floor: a healthy car whose set-point is held
    30 m behind it brakes to a stop and is held there; f_hat stays 0 (it read as +0.9 m/s^2)."""
    cfg = REPRO
    model = DiscreteVehicle.from_config(cfg.vehicle, cfg.dt)
    gains = design_observer(model, 0.0, 2.5, cfg.dt)
    T = 1500
    y, r = np.zeros((T, 4)), np.zeros((T, 2))
    y[0] = (0.0, 0.0, 5.0, 0.0)
    for k in range(T - 1):
        r[k] = (-30.0, 0.0)  # far behind: brake
        x = model.Phi @ y[k] + model.Gamma_r @ r[k]
        speed_floor(x, y[k, 0])
        y[k + 1] = x
    assert (y[:, 2] == 0.0).sum() > 1000  # it stands still most of the run
    _, f_hat = run_observer(model, gains, y, r)
    assert np.abs(f_hat).max() < 1e-9


@pytest.mark.parametrize("channel, extra", [({"delay": 1.0}, {}),
                                            ({"drop_model": "bernoulli", "drop_rate": 0.9}, {}),
                                            ({"drop_model": "bernoulli", "drop_rate": 0.01}, {"v2v_range": 0.0})])
def test_fault_free_runs_stay_safe_when_links_go_stale(channel, extra):
    """Case 4: the nominal r* cancelled a coupling term the channel had switched off."""
    cfg = make_config(UNCERTAINTY_CONFIG).replace(faults=[], channel=channel, **extra)
    for seed in (688, 1, 2, 3, 4):
        s = summarize(rollout(cfg, None, seed))
        assert s["collisions"] == 0 and s["delta_violation_steps"] == 0, (channel, seed)


def test_a_delay_alone_changes_nothing_without_a_fault():
    """Hold coupling carries a delayed message along the sender's plan: exact while the sender
    keeps its plan, so a delayed lossless channel drives like the ideal one (up to the
    loop's tracking error of its plan, 2 mm here; uncompensated, a 0.5 s delay acts
    like a fault of k_c times the planned speed change over 0.5 s)."""
    cfg = REPRO.replace(faults=[])
    ideal = rollout(cfg, None, 3)
    delayed = rollout(cfg.replace(channel={"delay": 0.5, "drop_model": "bernoulli", "drop_rate": 0.0}), None, 3)
    assert np.abs(ideal.X - delayed.X).max() < 5e-3


def test_distance_metrics_include_the_crash_step():
    """Case 5: the row of a crash is already marked crashed; it still counts for distances."""
    tr = rollout(REPRO, None, 688)  # CAV 9 runs into CAV 8 without FTC
    crashed = tr.status == 3
    first = np.argmax(crashed, axis=0)
    hit = np.flatnonzero(crashed.any(axis=0))
    assert len(hit) >= 2
    rows = contact_rows(tr)
    assert all(rows[first[v], v] for v in hit)
    assert summarize(tr)["min_distance_m"] <= min(tr.nearest[first[v], v] for v in hit)


def test_no_vehicle_is_inserted_onto_a_wreck():
    """Case 5: an entering vehicle waits while its entry point is not clear."""
    cfg = REPRO.replace(demand={"mode": "poisson", "rate": 0.3, "n_max": 40}, horizon=120.0,
                        faults=[{"vehicle": 0, "onset": 1.0, "kind": "stop"}])
    tr = rollout(cfg, None, 0)
    # the stopped car 0 sits on its approach; nobody enters within a car length + delta of a car
    entered = (tr.status[1:] == 1) & (tr.status[:-1] == 0)
    k, v = np.nonzero(entered)
    assert len(k) > 0
    assert np.all(tr.nearest[k + 1, v] >= cfg.vehicle.length + cfg.delta)


def test_the_headline_example_respects_the_speed_limit_and_acts_at_detection():
    """Cases 3 and 6: the FTC broke M (12.35 vehicle-seconds) in the headline example, and its
    final guard (another tolerance than the penalty loop's) threw away its first plans, applying
    Delta r = 0 from detection (5.15 s) to 9.7 s."""
    ftc = CollaborativeFTC()
    tr = rollout(REPRO, ftc, 688)
    s = summarize(tr)
    assert s["speeding_s"] == 0.0 and s["collisions"] == 0
    first = ftc.log[0]
    assert first["t"] < 5.5 and first["accepted"] == 1.0  # the first optimised plan is applied
    i = REPRO.faults[0].vehicle
    soon = (tr.t > tr.detected_at[i]) & (tr.t < tr.detected_at[i] + 1.0)
    assert np.abs((tr.r - tr.r_nominal)[soon]).max() > 0.1


def test_the_optimiser_runs_with_one_blas_thread(monkeypatch):
    """Case 11: its small dense solves only lose from more threads."""
    from threadpoolctl import threadpool_info

    seen = []
    solve = np.linalg.solve

    def spy(*args, **kwargs):  # the optimiser's dense solves (the first 50 of them)
        if len(seen) < 50:
            seen.extend(lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas")
        return solve(*args, **kwargs)

    monkeypatch.setattr(np.linalg, "solve", spy)
    rollout(REPRO.replace(horizon=8.0), CollaborativeFTC(), 688)
    assert seen and set(seen) == {1}
