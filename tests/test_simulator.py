"""Tests of cavenv.simulator (with faults and the on-board observer): safety of the nominal
schedule over many seeds, tracking, fault responses with known answers, exits, crashes, and
the batch dimension (serial and parallel kernels)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import planned_s, single_vehicle

from cavenv import rollout, summarize
from cavenv.config import CAVConfig
from cavenv.geometry import C_LTOT, Intersection
from cavenv.group_model import group_discrete
from cavenv.schedule import build_scenario, plan_setpoints
from cavenv.simulator import (
    A_FAULT,
    CRASHED,
    DRIVING,
    EXITED,
    WAITING,
    BatchScenario,
    SimParams,
    SimState,
    advance,
)

N_SEEDS = 200
POISSON = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.1, "n_max": 16}, "horizon": 25.0,
                               "intersection": {"approach_length": 100.0, "exit_length": 30.0}})
BATCH = CAVConfig.from_dict({"demand": {"n_min": 4, "n_max": 10}, "horizon": 40.0})
# Tracking tolerance [m] of the fault-free loop against the planned s(t).  The set-point is
# sampled at mid-step and held, so a cruise has no lag; accelerating phases leave a few mm.
TRACK_TOL = 0.1


_INTERSECTIONS: dict = {}


def _fault_free_checks(cfg, seed, tracking):
    inter = _INTERSECTIONS.setdefault(cfg.intersection, Intersection(cfg.intersection))
    sc = build_scenario(cfg, inter, np.random.default_rng(seed))
    tr = rollout(cfg, None, seed, scenario=sc)
    m = summarize(tr)
    M, tol = cfg.speed_limit, cfg.speed_tolerance
    problems = []
    if m["collisions"] or m["delta_violation_steps"] or m["speeding_s"]:
        problems.append(m)
    speed = tr.X[..., 2]
    if speed[tr.active].max(initial=0.0) > M + tol or speed.min() < 0.0:
        problems.append(("speed", float(speed[tr.active].max()), float(speed.min())))
    if not set(np.unique(tr.status).tolist()) <= {WAITING, DRIVING, EXITED}:
        problems.append(("status", np.unique(tr.status)))
    if np.abs(tr.f).max() != 0.0 or np.abs(tr.f_hat).max() > 1e-9:
        problems.append(("fault signal in a fault-free run", np.abs(tr.f_hat).max()))
    if tracking:
        for i in np.flatnonzero(sc.present):
            k = np.flatnonzero(tr.active[:, i])
            if len(k):
                err = np.abs(tr.X[k, i, 0] - planned_s(sc.phases[i], tr.t[k])).max()
                if err > TRACK_TOL or np.abs(tr.X[k, i, 1]).max() != 0.0:
                    problems.append(("tracking", i, err))
    return problems, m


@pytest.mark.parametrize("cfg", [POISSON, BATCH], ids=["poisson", "batch"])
def test_fault_free_runs_are_safe_over_many_seeds(cfg):
    bad = {}
    exited = vehicles = 0
    for seed in range(N_SEEDS):
        problems, m = _fault_free_checks(cfg, seed, tracking=seed < 25)
        exited += m["exited"]
        vehicles += m["vehicles"]
        if problems:
            bad[seed] = problems
    assert not bad, bad
    assert exited > 0.4 * vehicles  # the runs are not trivially empty


def test_fault_free_two_lanes_safe():
    cfg = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.15, "n_max": 20},
                               "intersection": {"lanes": 2}, "horizon": 30.0})
    bad = {}
    for seed in range(40):
        problems, _ = _fault_free_checks(cfg, seed, tracking=True)
        if problems:
            bad[seed] = problems
    assert not bad, bad


# ---------------------------------------------------------------------- tracking known answers
@pytest.mark.parametrize("dt", [0.01, 0.005])
def test_cruise_has_no_lag(dt):
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 14.0, "dt": dt})
    _, sc = single_vehicle(cfg, "E", "straight")
    tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    M = cfg.speed_limit
    late = tr.t >= 11.0  # after the entry transient (critically damped, time constant 1 s)
    err = tr.X[late, 0, 0] - planned_s(sc.phases[0], tr.t[late])
    np.testing.assert_allclose(err, 0.0, atol=1e-6)  # r* sampled at mid-step: no M dt / 2 lag
    np.testing.assert_allclose(tr.X[late, 0, 2], M, atol=1e-3)


def test_turning_vehicle_tracks_its_dip(alone_cfg):
    _, sc = single_vehicle(alone_cfg, "N", "left")
    tr = rollout(alone_cfg, None, 0, scenario=sc)
    k = np.flatnonzero(tr.active[:, 0])
    err = tr.X[k, 0, 0] - planned_s(sc.phases[0], tr.t[k])
    assert np.abs(err).max() <= 5e-3


# ---------------------------------------------------------------------- faults
def _alone(cfg_data, faults=(), approach="S"):
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 20.0, **cfg_data,
                               "faults": list(faults)})
    _, sc = single_vehicle(cfg, approach, "straight")
    return cfg, rollout(cfg, None, 0, scenario=sc, stop_when_done=False)


@pytest.mark.parametrize(("f", "kp", "kd"), [(-0.5, 1.0, 2.0), (0.8, 2.0, 2 * math.sqrt(2.0)), (-1.0, 4.0, 4.0)])
def test_bias_fault_steady_state_lag_is_f_over_kp(f, kp, kd):
    """On the linear loop (2) (limits off: with them a cruising car pushed by a positive fault is
    held at M by the governor, test_vehicle_limits.py)."""
    veh = {"vehicle": {"kp": kp, "kd": kd, "limits": False}}
    _, free = _alone(veh)
    cfg, bad = _alone(veh, [{"vehicle": 0, "onset": 2.0, "kind": "bias", "magnitude": f}])
    late = bad.t >= 14.0
    np.testing.assert_allclose(bad.X[late, 0, 0] - free.X[late, 0, 0], f / kp, atol=1e-3)
    np.testing.assert_allclose(bad.X[late, 0, 2], free.X[late, 0, 2], atol=1e-3)
    early = bad.t <= 2.0
    np.testing.assert_array_equal(bad.X[early], free.X[early])
    # the recorded f is the fault applied over the step that ends at t
    np.testing.assert_allclose(bad.f[:, 0], np.where(bad.t - cfg.dt >= 2.0 - 1e-9, f, 0.0))


def test_ramp_fault_signal_and_final_lag():
    _, free = _alone({})
    cfg, bad = _alone({}, [{"vehicle": 0, "onset": 2.0, "kind": "ramp", "magnitude": -1.0, "duration": 4.0}])
    t_applied = bad.t - cfg.dt
    expected = np.where(t_applied >= 2.0 - 1e-9, -1.0 * np.clip((t_applied - 2.0) / 4.0, 0.0, 1.0), 0.0)
    np.testing.assert_allclose(bad.f[:, 0], expected, atol=1e-9)
    late = bad.t >= 18.0
    np.testing.assert_allclose(bad.X[late, 0, 0] - free.X[late, 0, 0], -1.0, atol=2e-3)


def test_sensor_bias_moves_the_true_position_by_minus_the_bias():
    _, free = _alone({})
    _, bad = _alone({}, [{"vehicle": 0, "onset": 2.0, "kind": "sensor_bias", "magnitude": 0.3}])
    late = bad.t >= 14.0
    # the loop regulates the measured p + 0.3 onto the plan, so the car itself is 0.3 m behind
    np.testing.assert_allclose(bad.X[late, 0, 0] - free.X[late, 0, 0], -0.3, atol=1e-3)
    np.testing.assert_allclose(bad.f[late, 0], -1.0 * 0.3)  # f = -kp * m


def test_loss_of_effectiveness_zero_is_fault_free_and_full_loss_freezes_the_speed():
    _, free = _alone({})
    _, zero = _alone({}, [{"vehicle": 0, "onset": 2.0, "kind": "loss_of_effectiveness", "magnitude": 0.0}])
    np.testing.assert_array_equal(zero.X, free.X)
    # a left turn plans a slow-down to sqrt(a_lat R) < M at comfort_accel; with the whole
    # command lost (f = -a_cmd, sampled and held) the car can hardly change its speed
    accel = {}
    for share in (0.0, 1.0):
        cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 20.0, "faults": [
            {"vehicle": 0, "onset": 2.0, "kind": "loss_of_effectiveness", "magnitude": share}]})
        _, sc = single_vehicle(cfg, "S", "left")  # the scenario carries the fault table
        tr = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
        after = tr.t >= 2.0 + cfg.dt
        accel[share] = np.abs(np.diff(tr.X[after, 0, 2])).max() / cfg.dt
        if share == 0.0:
            assert tr.X[:, 0, 2].min() == pytest.approx(math.sqrt(3.0 * 13.25), abs=0.01)  # v_box
    assert accel[0.0] == pytest.approx(2.0, abs=0.1)  # comfort_accel
    assert accel[1.0] < 0.1


def test_stop_fault_brakes_to_standstill_and_stays():
    cfg, tr = _alone({}, [{"vehicle": 0, "onset": 3.0, "kind": "stop"}])
    M, edec = cfg.speed_limit, cfg.vehicle.emergency_decel
    speed, p = tr.X[:, 0, 2], tr.X[:, 0, 0]
    k_on = int(np.flatnonzero(tr.t >= 3.0)[0])
    stopped = np.flatnonzero(speed == 0.0)
    assert len(stopped) > 0
    t_stop = tr.t[stopped[0]] - 3.0
    assert t_stop == pytest.approx(M / edec, abs=0.05)
    assert np.all(speed[stopped[0]:] == 0.0)  # ... and it stays stopped
    assert np.all(p[stopped[0]:] == p[stopped[0]])
    assert p[stopped[0]] - p[k_on] == pytest.approx(M ** 2 / (2 * edec), abs=0.5)
    assert np.all(np.diff(speed[k_on:stopped[0] + 1]) < 0)  # braking all the way
    assert np.all(speed >= 0.0)
    assert np.all(tr.status[:, 0] == DRIVING)  # it is still on the road, never exits


def test_fault_on_another_vehicle_does_not_touch_this_one():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 20.0})
    inter = Intersection(cfg.intersection)
    rS, rW = inter.route_index("S", "straight"), inter.route_index("W", "right")
    sc = build_scenario(cfg, inter, None, vehicles=[(rS, 0.0, 0.0), (rW, 0.0, 0.0)])
    free = rollout(cfg, None, 0, scenario=sc, stop_when_done=False)
    fcfg = cfg.replace(faults=[{"vehicle": 0, "onset": 1.0, "kind": "bias", "magnitude": -2.0}])
    sc_f = build_scenario(fcfg, inter, None, vehicles=[(rS, 0.0, 0.0), (rW, 0.0, 0.0)])
    bad = rollout(fcfg, None, 0, scenario=sc_f, stop_when_done=False)
    np.testing.assert_array_equal(bad.X[:, 1], free.X[:, 1])
    assert not np.array_equal(bad.X[:, 0], free.X[:, 0])


# ---------------------------------------------------------------------- observer (diagnosis)
def _run_state(cfg, sc, until):
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([sc])
    st = SimState.initial(params, batch)
    hist = []
    while st.k * cfg.dt < until - 1e-9:
        st, _, rec = advance(params, batch, st, np.zeros((1, cfg.max_vehicles, 2)), cfg.substeps, record=True)
        hist.append(rec.f_hat[:, 0])
    return st, np.concatenate(hist)


def test_observer_estimates_a_bias_fault_and_declares_it():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 10.0,
                               "faults": [{"vehicle": 0, "onset": 2.0, "kind": "bias", "magnitude": -0.5}]})
    _, sc = single_vehicle(cfg)
    st, fh = _run_state(cfg, sc, 6.0)
    t = (np.arange(fh.shape[0]) + 1) * cfg.dt
    assert np.abs(fh[t <= 2.0]).max() < 1e-9
    outside = np.flatnonzero(np.abs(fh[:, 0] + 0.5) > 0.025)
    settle = t[outside[-1]] - 2.0
    assert 1.05 < settle < 1.3  # docstring: within 5 % in ~ 1.19 s with the defaults
    assert abs(fh[-1, 0] + 0.5) < 1e-3
    assert st.detected[0, 0]
    assert 2.1 <= st.detected_at[0, 0] <= 2.4


def test_observer_is_silent_without_fault(alone_cfg):
    _, sc = single_vehicle(alone_cfg, "E", "left")
    st, fh = _run_state(alone_cfg, sc, 20.0)
    assert np.abs(fh).max() < 1e-9
    assert not st.detected.any()


def test_estimator_none_gives_zero_estimates():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 10.0,
                               "diagnosis": {"estimator": "none"},
                               "faults": [{"vehicle": 0, "onset": 1.0, "kind": "bias", "magnitude": -0.5}]})
    _, sc = single_vehicle(cfg)
    st, fh = _run_state(cfg, sc, 4.0)
    assert np.all(fh == 0.0) and not st.detected.any()


# ---------------------------------------------------------------------- exits and crashes
def test_vehicle_exits_at_the_end_of_its_route(alone_cfg):
    inter, sc = single_vehicle(alone_cfg, "W", "straight")
    tr = rollout(alone_cfg, None, 0, scenario=sc, stop_when_done=False)
    L = inter.table[sc.route[0], C_LTOT]
    k_exit = int(np.flatnonzero(tr.status[:, 0] == EXITED)[0])
    assert tr.X[k_exit, 0, 0] >= L > tr.X[k_exit - 1, 0, 0]
    assert tr.t[k_exit] == pytest.approx(L / alone_cfg.speed_limit, abs=0.02)
    assert np.all(tr.status[k_exit:, 0] == EXITED)
    assert np.all(tr.X[k_exit:, 0] == tr.X[k_exit, 0])  # no longer simulated
    assert np.all(tr.status[:k_exit, 0] == DRIVING)
    done = rollout(alone_cfg, None, 0, scenario=sc)  # stop_when_done ends the episode there
    assert done.t[-1] == pytest.approx(math.ceil((k_exit + 1) / alone_cfg.substeps) * alone_cfg.decision_dt)
    assert summarize(done)["exited"] == 1


def test_rear_end_crash_into_a_stopped_car():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 30.0,
                               "faults": [{"vehicle": 0, "onset": 1.0, "kind": "stop"}]})
    inter = Intersection(cfg.intersection)
    r = inter.route_index("S", "straight")
    sc = build_scenario(cfg, inter, None, vehicles=[(r, 0.0, 60.0), (r, 0.0, 0.0)])
    tr = rollout(cfg, None, 0, scenario=sc)
    m = summarize(tr)
    assert m["collisions"] == 2 and m["exited"] == 0
    k = int(np.flatnonzero(tr.status[:, 1] == CRASHED)[0])
    assert tr.status[k, 0] == CRASHED  # both are wrecks from the same step on
    assert tr.nearest[k, 1] < cfg.vehicle.length  # aligned bodies overlap iff centres < length apart
    assert tr.nearest[k - 1, 1] >= cfg.vehicle.length - 1e-9
    assert np.all(tr.X[k:, :, 2] == 0.0)
    np.testing.assert_array_equal(tr.X[-1], tr.X[k])  # wrecks stay where they are
    assert np.all(tr.status[k:] == CRASHED)


# ---------------------------------------------------------------------- the batch dimension
def _run(params, batch, n_dec, dr=None):
    st = SimState.initial(params, batch)
    B, N = batch.present.shape
    accs = []
    for d in range(n_dec):
        step_dr = np.zeros((B, N, 2)) if dr is None else dr[d]
        st, acc, _ = advance(params, batch, st, step_dr, params.cfg.substeps)
        accs.append(acc)
    return st, np.stack(accs)


@pytest.fixture(scope="module")
def faulty_cfg():
    return CAVConfig.from_dict({"horizon": 30.0, "faults": [
        {"vehicle": 2, "onset": 3.0, "kind": "bias", "magnitude": -1.0},
        {"vehicle": 5, "onset": 6.0, "kind": "stop"}]})


@pytest.mark.parametrize("B", [4, 32, 37])
def test_identical_rows_give_identical_results(faulty_cfg, B):
    params = SimParams.from_config(faulty_cfg)
    sc = build_scenario(faulty_cfg, params.inter, np.random.default_rng(5))
    rng = np.random.default_rng(0)
    dr = rng.uniform(-2, 2, size=(150, 1, faulty_cfg.max_vehicles, 2))
    one, acc1 = _run(params, BatchScenario.stack([sc]), 150, dr)
    many, accB = _run(params, BatchScenario.stack([sc] * B), 150, np.repeat(dr, B, axis=1))
    for name in ("X", "status", "X_hat", "f_hat", "alarm", "detected_at"):
        a, b = getattr(one, name), getattr(many, name)
        assert b.shape[0] == B
        np.testing.assert_array_equal(b, np.repeat(a, B, axis=0), err_msg=name)
    np.testing.assert_array_equal(accB, np.repeat(acc1, B, axis=1))
    assert (one.status == CRASHED).any() or (one.status == EXITED).any()  # something happened


def test_rows_of_different_scenarios_are_independent():
    cfg = POISSON
    params = SimParams.from_config(cfg)
    scs = [build_scenario(cfg, params.inter, np.random.default_rng(s)) for s in range(40)]
    singles = [_run(params, BatchScenario.stack([s]), 100) for s in scs]
    for rows in (slice(0, 3), slice(0, 40)):  # serial kernel, then the parallel one (B >= 32)
        st, acc = _run(params, BatchScenario.stack(scs[rows]), 100)
        for b, (one, acc1) in enumerate(singles[rows]):
            np.testing.assert_array_equal(st.X[b], one.X[0])
            np.testing.assert_array_equal(st.status[b], one.status[0])
            np.testing.assert_array_equal(acc[:, b], acc1[:, 0])


def test_advance_is_pure_and_records():
    cfg = BATCH
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, np.random.default_rng(s)) for s in (1, 2)])
    st0 = SimState.initial(params, batch)
    X0, status0 = st0.X.copy(), st0.status.copy()
    dr = np.zeros((2, cfg.max_vehicles, 2))
    a, acc_a, rec = advance(params, batch, st0, dr, 7, record=True)
    b, acc_b, none = advance(params, batch, st0, dr, 7)
    np.testing.assert_array_equal(st0.X, X0)
    np.testing.assert_array_equal(st0.status, status0)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(acc_a, acc_b)
    assert none is None and a.k == 7
    N = cfg.max_vehicles
    assert rec.X.shape == (7, 2, N, 4) and rec.pose.shape == (7, 2, N, 3)
    assert rec.f.shape == rec.status.shape == rec.nearest.shape == rec.f_hat.shape == (7, 2, N)
    np.testing.assert_array_equal(rec.X[-1], a.X)
    assert acc_a.shape[:2] == (2, N)


def test_one_step_equals_the_group_transition():
    # the kernel implements x+ = Ad x + Bd r + Ed f with Ad, Bd, Ed of group_discrete (the linear
    # plant: with the limits on, the governor holds the leader at M)
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 10.0,
                               "vehicle": {"kc": 0.9, "limits": False},
                               "faults": [{"vehicle": 1, "onset": 0.0, "kind": "bias", "magnitude": -0.7}]})
    params = SimParams.from_config(cfg)
    r = params.inter.route_index("S", "straight")
    sc = build_scenario(cfg, params.inter, None, vehicles=[(r, 0.0, 60.0), (r, 0.0, 0.0)])
    batch = BatchScenario.stack([sc])
    st = SimState.initial(params, batch)
    st, _, _ = advance(params, batch, st, np.zeros((1, 2, 2)), 5)  # not at rest: speeds differ a bit
    dr = np.array([[[0.3, -0.2], [-0.1, 0.4]]])
    rn = plan_setpoints(cfg, sc.phases, sc.pred, sc.present, [(st.k + 0.5) * cfg.dt])[0]  # r* at mid-step
    new, acc, _ = advance(params, batch, st, dr, 1)
    Ad, Bd, Ed = group_discrete(cfg.vehicle, sc.pred, cfg.dt)
    x = st.X[0].ravel()
    expected = Ad @ x + Bd @ (rn + dr[0]).ravel() + Ed @ np.array([0.0, -0.7])
    np.testing.assert_allclose(new.X[0].ravel(), expected, rtol=0, atol=1e-10)
    assert acc[0, 1, A_FAULT] == -0.7


def test_fault_free_underdamped_gains_respect_the_speed_limit():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 30.0,
                               "vehicle": {"kp": 9.0, "kd": 1.0}})
    _, sc = single_vehicle(cfg, "S", "straight")
    tr = rollout(cfg, None, 0, scenario=sc)
    assert summarize(tr)["speeding_s"] == 0.0
    assert tr.X[tr.active][:, 2].max() <= cfg.speed_limit + cfg.speed_tolerance


def test_state_arrays_are_every_field_in_order():
    import dataclasses

    cfg = CAVConfig.from_dict({"horizon": 1.0, "channel": {"delay": 0.02}})
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, np.random.default_rng(0))])
    st = SimState.initial(params, batch)
    names = [f.name for f in dataclasses.fields(SimState)][1:]
    assert all(a is getattr(st, n) for a, n in zip(st.arrays(), names, strict=True))
    copy = st.copy()
    assert all(np.array_equal(a, b) and a is not b for a, b in zip(copy.arrays(), st.arrays(), strict=True))


def test_parameter_vectors_are_packed_by_name():
    """Every field of the scalar and channel vectors has exactly one index constant, the vectors
    hold the config's values under those names, and packing with a name missing fails."""
    from cavenv import simulator, v2v_channel
    from cavenv.simulator import P_DT, P_HL, P_KC, P_M, P_VARTHETA, KernelScalars
    from cavenv.v2v_channel import C_DMIN, C_HISTORY, C_MAX_AGE, C_PERIOD, ChannelParameters, input_history

    for module, prefix, layout in ((simulator, "P_", KernelScalars), (v2v_channel, "C_", ChannelParameters)):
        indices = sorted(v for n, v in vars(module).items() if n.startswith(prefix) and isinstance(v, int))
        assert indices == list(range(len(layout._fields))), prefix
    cfg = CAVConfig.from_dict({"channel": {"delay": 0.03, "beacon_period": 0.1, "max_age": 0.5},
                               "reward": {"setpoint_weight": 0.25}})
    params = SimParams.from_config(cfg)
    assert params.scalars.shape == (len(KernelScalars._fields),) and params.scalars.dtype == np.float64
    assert params.channel.shape == (len(ChannelParameters._fields),)
    assert (params.scalars[P_DT], params.scalars[P_KC], params.scalars[P_M], params.scalars[P_HL],
            params.scalars[P_VARTHETA]) == (cfg.dt, cfg.vehicle.kc, cfg.speed_limit, 0.5 * cfg.vehicle.length, 0.25)
    assert (params.channel[C_DMIN], params.channel[C_PERIOD], params.channel[C_MAX_AGE],
            params.channel[C_HISTORY]) == (3, 10, 0.5, input_history(cfg))
    values = KernelScalars(*params.scalars)._asdict()
    del values["vartheta"]
    with pytest.raises(TypeError, match="vartheta"):
        KernelScalars(**values)


def test_coupling_is_to_the_driving_predecessor_only():
    from cavenv.status import coupled_predecessor

    pred = np.array([-1, 0, 1, 2, 3, 4, 5])  # a lane in order; slot 6 follows an exited car
    status = np.array([DRIVING, DRIVING, WAITING, DRIVING, CRASHED, EXITED, DRIVING], dtype=np.int8)
    assert [coupled_predecessor(pred, status, i) for i in range(7)] == [-1, 0, 1, -1, 3, -1, -1]
