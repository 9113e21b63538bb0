"""Tests of cavenv.schedule: speed profiles, demand, the FCFS reservation and r*."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from conftest import planned_s, planned_v, single_vehicle

from cavenv.config import CAVConfig
from cavenv.geometry import C_LIN, C_LTOT, Intersection
from cavenv.safety import overlap_matrix
from cavenv.schedule import (
    FAULT_NONE,
    N_PHASES,
    UnmetDemandWarning,
    build_scenario,
    draw_demand,
    make_phases,
    nominal_setpoints,
    profile_eval,
    reservation,
)

POISSON = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.15, "n_max": 24}, "horizon": 40.0})
BATCH = CAVConfig.from_dict({"demand": {"n_min": 4, "n_max": 12}, "horizon": 60.0})
BATCH2 = CAVConfig.from_dict({"demand": {"n_min": 8, "n_max": 16}, "intersection": {"lanes": 2},
                              "horizon": 60.0})


# ---------------------------------------------------------------------- profiles
def _dip():
    out = np.zeros((N_PHASES, 4))
    ok = make_phases(out, 1.0, 0.0, 10.0, 4.0, 2.0, 5.0, 6.0, 2.0, 100.0, 20.0)
    return ok, out


def test_make_phases_known_dip():
    ok, ph = _dip()
    assert ok
    # cruise to s = 61 (100 - b 5 - d1 21 - hold 8 - d3 5), decelerate 3 s, hold 2 s, accelerate 1 s,
    # cross 25 m at 6 m/s, accelerate 2 s back to 10 m/s
    np.testing.assert_allclose(ph[:7, 0], [1.0, 7.1, 10.1, 12.1, 13.1, 13.1 + 25 / 6, 15.1 + 25 / 6])
    np.testing.assert_allclose(ph[:7, 1], [0.0, 61.0, 82.0, 90.0, 95.0, 120.0, 136.0])
    np.testing.assert_allclose(ph[:7, 2], [10.0, 10.0, 4.0, 4.0, 6.0, 6.0, 10.0])
    np.testing.assert_allclose(ph[:7, 3], [0.0, -2.0, 0.0, 2.0, 0.0, 2.0, 0.0])
    np.testing.assert_array_equal(ph[7:], ph[[6, 6]])  # the stop profile's two extra phases: the final cruise again


def test_make_phases_rejects_a_dip_that_does_not_fit():
    out = np.zeros((N_PHASES, 4))
    assert not make_phases(out, 0.0, 70.0, 10.0, 4.0, 2.0, 5.0, 6.0, 2.0, 100.0, 20.0)


def test_profile_eval_matches_closed_form():
    _, ph = _dip()
    for t, s, v, a in [(1.0, 0.0, 10.0, 0.0), (4.0, 30.0, 10.0, 0.0),
                       (8.1, 61.0 + 10 - 1, 8.0, -2.0), (11.0, 82.0 + 3.6, 4.0, 0.0),
                       (12.6, 90.0 + 2.0 + 0.25, 5.0, 2.0), (30.0, 136.0 + 10 * (30 - 15.1 - 25 / 6), 10.0, 0.0)]:
        got = profile_eval(ph, t)
        np.testing.assert_allclose(got, (s, v, a), atol=1e-9, err_msg=f"t = {t}")


def test_profile_is_continuous_and_oracle_agrees():
    _, ph = _dip()
    t = np.linspace(1.0, 25.0, 4801)
    s = np.array([profile_eval(ph, x)[0] for x in t])
    v = np.array([profile_eval(ph, x)[1] for x in t])
    np.testing.assert_allclose(s, planned_s(ph, t), atol=1e-9)
    np.testing.assert_allclose(v, planned_v(ph, t), atol=1e-9)
    assert np.abs(np.diff(s)).max() <= 10.0 * (t[1] - t[0]) + 1e-9
    assert np.abs(np.diff(v)).max() <= 2.0 * (t[1] - t[0]) + 1e-9


# ---------------------------------------------------------------------- single vehicles
def test_alone_on_a_straight_route_is_free_flow(alone_cfg):
    _, sc = single_vehicle(alone_cfg, "W", "straight")
    M = alone_cfg.speed_limit
    t = np.linspace(0.0, 25.0, 101)
    np.testing.assert_allclose(planned_s(sc.phases[0], t), M * t, atol=1e-9)
    assert sc.delay[0] == pytest.approx(0.0, abs=1e-6)
    assert sc.inserted_late[0] == 0.0
    assert sc.start_step[0] == 0 and sc.pred[0] == -1 and sc.present.tolist() == [True]


def test_alone_turning_slows_to_the_lateral_accel_speed(alone_cfg):
    inter, sc = single_vehicle(alone_cfg, "S", "left")
    c = alone_cfg.intersection
    R = c.lanes * c.lane_width + c.corner_radius + 0.5 * c.lane_width
    vbox = math.sqrt(alone_cfg.vehicle.lateral_accel * R)
    assert vbox < alone_cfg.speed_limit
    ph = sc.phases[0]
    t = np.linspace(0.0, 40.0, 40001)
    s, v = planned_s(ph, t), planned_v(ph, t)
    row = inter.table[sc.route[0]]
    in_box = (s >= row[C_LIN]) & (s <= row[C_LIN] + np.pi / 2 * R)
    np.testing.assert_allclose(v[in_box], vbox, atol=1e-9)
    # it does not slow more than needed: no extra delay beyond the speed change itself
    acc = alone_cfg.vehicle.comfort_accel
    M = alone_cfg.speed_limit
    dip_delay = (M - vbox) ** 2 / (2 * acc * M)  # time lost decelerating from M to vbox
    assert sc.delay[0] == pytest.approx(dip_delay, rel=1e-6)


def test_nominal_setpoint_of_a_free_vehicle(alone_cfg):
    _, sc = single_vehicle(alone_cfg, "N", "straight", t0=2.0)
    t = np.array([0.0, 1.99, 2.0, 5.0, 10.0])
    r = nominal_setpoints(alone_cfg, sc, t)
    assert r.shape == (5, 1, 2)
    v, M = alone_cfg.vehicle, alone_cfg.speed_limit
    # r*_p = s + (s'' + kd s') / kp with s = M (t - 2): the lead (kd/kp) v of docs/design.md, note 1
    expected = np.where(t >= 2.0, M * (t - 2.0) + v.kd * M / v.kp, 0.0)
    np.testing.assert_allclose(r[:, 0, 0], expected, atol=1e-9)
    np.testing.assert_array_equal(r[:, 0, 1], 0.0)


def test_nominal_setpoint_cancels_planned_coupling():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 30.0, "vehicle": {"kc": 0.8}})
    inter = Intersection(cfg.intersection)
    r = inter.route_index("S", "straight")
    sc = build_scenario(cfg, inter, None, vehicles=[(r, 0.0, 60.0), (r, 0.0, 0.0)])
    assert sc.pred.tolist() == [-1, 0]
    t = np.linspace(0.0, 20.0, 41)
    rp = nominal_setpoints(cfg, sc, t)[:, 1, 0]
    v = cfg.vehicle
    s1, v1 = planned_s(sc.phases[1], t), planned_v(sc.phases[1], t)
    v0 = planned_v(sc.phases[0], t)
    a1 = np.array([profile_eval(sc.phases[1], x)[2] for x in t])
    np.testing.assert_allclose(rp, s1 + (a1 + v.kd * v1 - v.kc * (v0 - v1)) / v.kp, atol=1e-9)


# ---------------------------------------------------------------------- FCFS and structure
def test_slots_are_numbered_first_come_first_served():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 4}, "horizon": 40.0})
    inter = Intersection(cfg.intersection)
    rE, rS, rN = (inter.route_index(a, "straight") for a in "ESN")
    sc = build_scenario(cfg, inter, None, vehicles=[(rE, 5.0, 0.0), (rS, 0.0, 0.0), (rN, 2.0, 0.0)])
    assert sc.route[:3].tolist() == [rS, rN, rE]
    np.testing.assert_allclose(sc.phases[:3, 0, 0], [0.0, 2.0, 5.0])
    assert sc.start_step[:3].tolist() == [0, 200, 500]
    assert sc.present.tolist() == [True, True, True, False]
    assert np.isinf(sc.phases[3, :, 0]).all()  # the unused slot never starts


def test_too_many_vehicles_raise():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}})
    inter = Intersection(cfg.intersection)
    with pytest.raises(ValueError, match="n_max"):
        build_scenario(cfg, inter, None, vehicles=[(0, 0.0, 0.0), (1, 0.0, 0.0)])


def test_scenario_arrays_are_read_only():
    inter = Intersection(BATCH.intersection)
    sc = build_scenario(BATCH, inter, np.random.default_rng(0))
    for name in ("present", "route", "phases", "start_step", "pred", "fault", "delay"):
        with pytest.raises(ValueError):
            getattr(sc, name)[...] = 0


def test_same_seed_same_scenario_and_seeds_differ():
    inter = Intersection(POISSON.intersection)
    a = build_scenario(POISSON, inter, np.random.default_rng(7))
    b = build_scenario(POISSON, inter, np.random.default_rng(7))
    c = build_scenario(POISSON, inter, np.random.default_rng(8))
    for name in ("present", "route", "phases", "start_step", "pred", "fault", "delay", "inserted_late"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.phases, c.phases)


def _check_scenario(cfg, sc, inter):
    M, dt = cfg.speed_limit, cfg.dt
    idx = np.flatnonzero(sc.present)
    assert len(idx) >= 1
    # start steps on the physics grid, entering at M
    np.testing.assert_array_equal(sc.start_step[idx], np.round(sc.phases[idx, 0, 0] / dt).astype(int))
    np.testing.assert_allclose(sc.phases[idx, 0, 2], M)
    assert np.all(sc.delay[idx] >= -1e-6)
    # planned speeds within [0, M], planned positions non-decreasing
    for i in idx:
        ph = sc.phases[i]
        assert np.all(np.diff(ph[:, 0]) >= -1e-12)
        t = np.linspace(ph[0, 0], ph[0, 0] + 200.0, 2001)
        v = planned_v(ph, t)
        assert v.min() >= -1e-9 and v.max() <= M + 1e-9
        assert np.all(np.diff(planned_s(ph, t)) >= -1e-9)
    # predecessors: the previous present slot of the same entry lane
    for i in idx:
        same = [j for j in idx if j < i and sc.entry_lane[j] == sc.entry_lane[i]]
        assert sc.pred[i] == (same[-1] if same else -1)
        assert sc.entry_lane[i] == inter.routes[sc.route[i]].entry_lane_id


def _check_plan_is_conflict_free(cfg, sc, inter):
    """On the scheduler's grid, planned centres keep delta + margin apart and bodies never touch."""
    idx = np.flatnonzero(sc.present)
    g = np.arange(int(math.ceil(cfg.horizon / cfg.schedule_dt)) + 1) * cfg.schedule_dt
    s = np.stack([planned_s(sc.phases[i], g) for i in idx], axis=1)  # (G, n)
    started = g[:, None] >= sc.phases[idx, 0, 0][None, :] - 1e-9
    on = started & (s < inter.table[sc.route[idx], C_LTOT][None, :])
    pose = inter.poses(np.broadcast_to(sc.route[idx], s.shape), s)
    d = np.hypot(pose[:, :, None, 0] - pose[:, None, :, 0], pose[:, :, None, 1] - pose[:, None, :, 1])
    both = on[:, :, None] & on[:, None, :] & ~np.eye(len(idx), dtype=bool)[None]
    if both.any():
        assert d[both].min() >= cfg.delta + cfg.schedule_margin - 1e-9
    hl, hw = 0.5 * cfg.vehicle.length, 0.5 * cfg.vehicle.width
    for k in np.flatnonzero(on.sum(axis=1) >= 2):
        assert not overlap_matrix(pose[k], on[k], hl, hw).any(), f"t = {g[k]}"


@pytest.mark.parametrize("cfg", [POISSON, BATCH, BATCH2], ids=["poisson", "batch", "batch-2-lanes"])
def test_random_scenarios_are_consistent_and_conflict_free(cfg):
    inter = Intersection(cfg.intersection)
    for seed in range(12):
        sc = build_scenario(cfg, inter, np.random.default_rng(seed))
        _check_scenario(cfg, sc, inter)
        _check_plan_is_conflict_free(cfg, sc, inter)


def test_batch_demand_counts_and_gaps():
    inter = Intersection(BATCH.intersection)
    M, gap = BATCH.speed_limit, BATCH.demand.batch_gap
    counts = set()
    for seed in range(40):
        sc = build_scenario(BATCH, inter, np.random.default_rng(seed))
        n = sc.n_present
        counts.add(n)
        assert BATCH.demand.n_min <= n <= BATCH.demand.n_max
        idx = np.flatnonzero(sc.present)
        assert sc.start_step[idx].min() == 0
        for lane in set(sc.entry_lane[idx].tolist()):
            members = [i for i in idx if sc.entry_lane[i] == lane]
            if any(sc.inserted_late[i] > 0 for i in members):
                continue
            # where each vehicle is (or would be, behind the map start) at t = 0
            virtual = np.sort([sc.phases[i, 0, 1] - M * sc.phases[i, 0, 0] for i in members])
            assert np.all(np.diff(virtual) >= gap - M * BATCH.dt)
    assert len(counts) > 3  # N really is random in [n_min, n_max]


def test_poisson_demand_starts_at_zero_and_is_capped():
    inter = Intersection(POISSON.intersection)
    for seed in range(10):
        vehicles = draw_demand(POISSON, inter, np.random.default_rng(seed))
        assert 1 <= len(vehicles) <= POISSON.demand.n_max
        ts = [t for _, t, _ in vehicles]
        assert min(ts) == 0.0 and max(ts) < POISSON.horizon
        assert all(s == 0.0 for _, _, s in vehicles)


@pytest.mark.parametrize(("probs", "turn"), [((1.0, 0.0, 0.0), "straight"), ((0.0, 1.0, 0.0), "left"),
                                              ((0.0, 0.0, 1.0), "right")])
def test_turn_probabilities(probs, turn):
    cfg = CAVConfig.from_dict({"demand": {"turn_probs": list(probs), "n_min": 6, "n_max": 6},
                               "intersection": {"lanes": 2}})
    inter = Intersection(cfg.intersection)
    for seed in range(3):
        for r, _, _ in draw_demand(cfg, inter, np.random.default_rng(seed)):
            assert inter.routes[r].turn == turn


def test_fault_table():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 3, "n_max": 3}, "faults": [
        {"vehicle": 2, "onset": 4.0, "kind": "ramp", "magnitude": -1.5, "duration": 3.0},
        {"vehicle": 0, "onset": 1.0, "kind": "stop"}]})
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, np.random.default_rng(0))
    np.testing.assert_array_equal(sc.fault[2], [1, 4.0, -1.5, 3.0])  # ramp is FAULT_KINDS[1]
    assert sc.fault[0, 0] == 4 and sc.fault[0, 1] == 1.0  # stop is FAULT_KINDS[4]
    assert sc.fault[1, 0] == FAULT_NONE


def test_two_faults_on_one_vehicle_are_not_silently_dropped():
    data = {"demand": {"n_min": 2, "n_max": 2}, "faults": [
        {"vehicle": 0, "onset": 2.0, "kind": "bias", "magnitude": -0.5},
        {"vehicle": 0, "onset": 20.0, "kind": "stop"}]}
    try:
        cfg = CAVConfig.from_dict(data)
    except ValueError as exc:  # rejecting the schedule is a fine answer too
        assert "faults" in str(exc)
        return
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, np.random.default_rng(0))
    assert sc.fault[0, 0] == 0  # the bias from t = 2 s is in the schedule


def test_no_vehicle_is_reserved_to_enter_after_the_horizon():
    # heavy demand: insertion waits push some arrivals past the horizon; their slots stay empty
    cfg = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 2.0, "n_max": 60}, "horizon": 30.0})
    inter = Intersection(cfg.intersection)
    for seed in range(3):
        sc = build_scenario(cfg, inter, np.random.default_rng(seed))
        assert np.all(sc.start_step[sc.present] < cfg.n_steps)


# ---------------------------------------------------------------------- demand that cannot be met
SLOW_BRAKES = {"speed_limit": 60.0, "vehicle": {"comfort_accel": 0.1}, "intersection": {"approach_length": 50.0}}
HEAVY = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 2.0, "n_max": 100}, "horizon": 60.0})


def test_turns_that_cannot_slow_to_their_box_speed_are_refused():
    # 18 km of braking from 60 m/s at 0.1 m/s^2 on a 50 m approach: no turning vehicle can be planned
    cfg = CAVConfig.from_dict(SLOW_BRAKES)
    inter = Intersection(cfg.intersection)
    for fields_named in ("speed_limit", "vehicle.comfort_accel", "intersection.approach_length", "demand.turn_probs"):
        with pytest.raises(ValueError, match=fields_named.replace(".", r"\.")):
            build_scenario(cfg, inter, np.random.default_rng(0))
    with pytest.raises(ValueError, match="turning left"):  # also for given vehicles
        build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "left"), 0.0, 0.0)])
    # straight vehicles need not slow, so a lone one is fine
    build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "straight"), 0.0, 0.0)])


@pytest.mark.parametrize(("demand", "field"), [({"mode": "poisson", "rate": 2.0, "n_max": 256}, "demand.rate"),
                                               ({"n_min": 256, "n_max": 256}, "demand.n_min")])
def test_more_vehicles_than_can_enter_within_the_horizon_are_refused(demand, field):
    # at 1 m/s a lane admits a car every 7 s: at most 15 per lane enter within 100 s
    cfg = CAVConfig.from_dict({"speed_limit": 1.0, "demand": demand, "horizon": 100.0})
    with pytest.raises(ValueError, match=rf"{field}.*at most \d+ vehicles can enter within the horizon"):
        build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(0))


def test_unmet_demand_warns_with_the_counts():
    # straight only, but no vehicle can brake on the approach: conflicts are solved only by waiting
    cfg = CAVConfig.from_dict({**SLOW_BRAKES, "horizon": 20.0,
                               "demand": {"turn_probs": [1.0, 0.0, 0.0], "n_min": 100, "n_max": 100}})
    inter = Intersection(cfg.intersection)
    with pytest.warns(UnmetDemandWarning) as record:
        sc = build_scenario(cfg, inter, np.random.default_rng(0))
    assert sc.n_present < 100
    msg = str(record[0].message)
    assert f"only {sc.n_present} of the 100 vehicles" in msg
    for name in ("horizon", "demand.n_min", "vehicle.comfort_accel", "intersection.approach_length"):
        assert name in msg, name
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnmetDemandWarning)
        build_scenario(BATCH, Intersection(BATCH.intersection), np.random.default_rng(0))  # met: silent


def test_heavy_demand_builds_in_few_attempts_and_keeps_lanes_first_in_first_out():
    # 100 arrivals in about 12 s, more than the box serves in 60 s: it used to take 2,575 scheduling
    # attempts (40 s); behind a car that cannot enter before the horizon nobody is tried again
    inter = Intersection(HEAVY.intersection)
    with pytest.warns(UnmetDemandWarning, match="of the 100 vehicles"):
        sc = build_scenario(HEAVY, inter, np.random.default_rng(0))
    assert 100 <= sc.attempts.sum() <= 600, sc.attempts.sum()
    assert (sc.attempts[sc.present] >= 1).all()
    lanes = np.array([inter.routes[r].entry_lane_id if r >= 0 else -1 for r in sc.demand_route])
    for lane in np.unique(lanes[lanes >= 0]):  # after a lane's first unscheduled vehicle, no search in it
        mine = np.flatnonzero(lanes == lane)
        unmet = mine[~sc.present[mine]]
        if len(unmet):
            assert (sc.attempts[mine[mine > unmet[0]]] == 0).all(), lane
    M = HEAVY.speed_limit
    passes = sc.phases[:, 0, 0] - sc.phases[:, 0, 1] / M  # when each vehicle passes the map start
    idx = np.flatnonzero(sc.present)
    assert np.all(sc.start_step[idx] < HEAVY.n_steps)
    for i in idx:  # no vehicle enters before the one ahead of it in its lane
        if sc.pred[i] >= 0:
            assert passes[sc.pred[i]] <= passes[i], i
    _check_scenario(HEAVY, sc, inter)
    _check_plan_is_conflict_free(HEAVY, sc, inter)


def test_progress_bar_only_when_scheduling_many(monkeypatch, capsys):
    monkeypatch.setattr(reservation, "PROGRESS_DELAY", 0.0)
    cfg = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.1, "n_max": 60}, "horizon": 400.0})
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, np.random.default_rng(0))
    assert sc.n_present > reservation.PROGRESS_MIN_VEHICLES
    assert "scheduling" in capsys.readouterr().err
    build_scenario(BATCH, Intersection(BATCH.intersection), np.random.default_rng(0))
    assert capsys.readouterr().err == ""
