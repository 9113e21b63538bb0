"""The collaborative FTC (16)-(17), its prediction, and the baselines, end to end."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import COMPARE_LOE
from hypothesis import given, settings
from hypothesis.strategies import floats

from cavenv import CAVConfig, make_config, rollout, summarize
from cavenv.group_model import group_discrete
from cavenv.route_pairs import routes_meet
from cavenv.simulator import DRIVING, BatchScenario, SimParams, SimState, advance
from cavftc.controllers.baselines import FixedTheta, LocalAccommodation, OracleFTC
from cavftc.controllers.collaborative_ftc import ACCEPT_TOL, CollaborativeFTC
from cavftc.controllers.nominal import NominalController
from cavftc.controllers.prediction import advanced_by_age, predict_window, with_followers, with_predecessors
from cavftc.eval.reproduce import REPRODUCE_CONFIG, REPRODUCE_SEED

REPRO = make_config(REPRODUCE_CONFIG)
CONFIGS = Path(__file__).resolve().parent.parent / "configs"
N_FAULTS = 50  # the random faults of the full sweep (marked slow: ~150 rollouts)
TUNING_SEED = 0  # the sweep's faults: the 50 the FTC's defaults were tuned on (README)
FRESH_SEED = 20261223  # the default suite's faults: drawn from this seed, fixed before any run of it, none tuned on
N_FRESH = 400  # at most this many fresh faults are scanned (the nominal runs alone) to fill the sample
N_PER_GROUP = 3  # the default suite's sample: this many faults of the fresh draws that break safety without FTC,
# and as many that do not (sample_of_the_sweep)


def random_faults(n: int, seed: int = 0) -> list[tuple[CAVConfig, int]]:
    """n random small bias faults (vehicle, onset, magnitude) on random scenarios of the
    reproduction's plant (slow vehicle loop)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        fault = {"vehicle": int(rng.integers(0, 10)), "onset": float(rng.uniform(2.0, 10.0)), "kind": "bias",
                 "magnitude": float(rng.uniform(-1.0, -0.3))}
        out.append((REPRO.replace(faults=[fault]), int(rng.integers(0, 1000))))
    return out


# Two draws of the held-out safety sweep (root seed 551177, draws 9 and 69) as cavftc.eval.safety_sweep
# drew them at b74372a, pinned here field by field so that they do not change with the sweep's
# distribution: both FTC-only collisions of that sweep (on the unlimited plant), each after the
# faulty vehicle had left.
_LOSSY = {"channel": {"drop_model": "bernoulli", "beacon_period": 0.1},
          "noise": {"process_accel": 0.02, "position": 0.01, "speed": 0.01}, "diagnosis": {"threshold": 0.2}}
HELD_OUT = {
    9: dict(plant="reproduce", demand=None, drop_rate=0.25993620136470735, delay=0.0,
            fault={"vehicle": 0, "onset": 11.880222017766034, "kind": "bias", "magnitude": 0.33122485796146517},
            seed=1591296580),
    69: dict(plant="paper", demand={"mode": "poisson", "rate": 0.16107669527427987, "n_max": 40},
             drop_rate=0.21986244457074314, delay=0.1,
             fault={"vehicle": 15, "onset": 27.269850051424193, "kind": "bias", "magnitude": -1.6899634504736438},
             seed=1138571002),
}


def held_out_draw(index: int) -> tuple[CAVConfig, int]:
    """(config, seed) of ``sample_draw(551177, index)`` of b74372a (see HELD_OUT)."""
    d = HELD_OUT[index]
    changes = dict(_LOSSY, channel={**_LOSSY["channel"], "drop_rate": d["drop_rate"], "delay": d["delay"]},
                   faults=[d["fault"]], horizon=100.0)
    if d["demand"] is not None:
        changes["demand"] = d["demand"]
    return make_config(CONFIGS / f"{d['plant']}.yaml").replace(**changes), d["seed"]


def _unsafe(summary: dict) -> bool:
    return bool(summary["collisions"] or summary["delta_violation_steps"])


def sample_of_the_sweep(faults: list[tuple[CAVConfig, int]], per_group: int) -> list[tuple[CAVConfig, int, dict]]:
    """(config, seed, nominal summary) of the first ``per_group`` faults, in the sweep's order,
    that break safety without FTC and the first ``per_group`` that do not.

    The rule looks at the nominal runs alone (the premise of the claims below), never at the
    FTC's: it stops scanning once both groups are full, so at most ``len(faults)`` cheap
    nominal runs decide it, and the FTC and fixed-theta runs are only made on the sample.
    """
    groups: dict[bool, list] = {True: [], False: []}
    for cfg, seed in faults:
        nominal = summarize(rollout(cfg, NominalController(), seed))
        group = groups[_unsafe(nominal)]
        if len(group) < per_group:
            group.append((cfg, seed, nominal))
        if all(len(g) == per_group for g in groups.values()):
            break
    return groups[True] + groups[False]


@pytest.fixture(scope="module", params=[pytest.param("sample", id="sample"),
                                        pytest.param("sweep", id="sweep", marks=pytest.mark.slow)])
def fault_runs(request):
    """Summaries of nominal, fixed-theta and constrained-FTC runs over random faults: ``sweep``, the
    N_FAULTS of TUNING_SEED (slow: ``scripts/test_slow.sh``); ``sample``, the default suite's stratified
    sample (:func:`sample_of_the_sweep`) of up to N_FRESH fresh faults of FRESH_SEED, none of them tuned on (a
    small bias rarely breaks safety without FTC: 1 of the first 50 does)."""
    faults = random_faults(N_FAULTS, TUNING_SEED) if request.param == "sweep" else random_faults(N_FRESH, FRESH_SEED)
    if request.param == "sweep":
        cases = [(cfg, seed, summarize(rollout(cfg, NominalController(), seed))) for cfg, seed in faults]
    else:
        cases = sample_of_the_sweep(faults, N_PER_GROUP)
    return [{"nominal": nominal, **{name: summarize(rollout(cfg, c, seed))
                                    for name, c in (("fixed", FixedTheta()), ("ftc", CollaborativeFTC()))}}
            for cfg, seed, nominal in cases]


@pytest.fixture(scope="module")
def reproduce_controllers():
    """The controllers of ``reproduce_runs`` by name, with the logs of those runs."""
    return {c.name: c for c in (NominalController(), CollaborativeFTC("paper"), CollaborativeFTC(), FixedTheta(),
                                LocalAccommodation(), OracleFTC())}


@pytest.fixture(scope="module")
def reproduce_runs(reproduce_controllers):
    return {name: rollout(REPRO, c, REPRODUCE_SEED) for name, c in reproduce_controllers.items()}


# ---------------------------------------------------------------------- the headline results
def test_reproduce_scenario_fault_breaks_safety_without_ftc_and_not_with_it(reproduce_runs):
    nominal, ftc = summarize(reproduce_runs["nominal"]), summarize(reproduce_runs["ftc"])
    assert nominal["collisions"] > 0
    assert ftc["collisions"] == 0 and ftc["delta_violation_steps"] == 0
    assert ftc["min_distance_m"] > REPRO.delta


def test_random_small_faults_ftc_is_safe_where_nominal_is_not(fault_runs):
    unsafe = [r for r in fault_runs if _unsafe(r["nominal"])]
    assert len(unsafe) >= 3  # the sample does contain faults that break safety without FTC
    assert len(fault_runs) - len(unsafe) >= 3  # and faults that do not
    for r in unsafe:
        assert r["ftc"]["collisions"] == 0 and r["ftc"]["delta_violation_steps"] == 0, r
    # and FTC never makes a safe run unsafe
    assert all(r["ftc"]["collisions"] == 0 and r["ftc"]["delta_violation_steps"] == 0 for r in fault_runs)


def test_optimised_theta_beats_fixed_theta_on_J(fault_runs, reproduce_runs):
    assert summarize(reproduce_runs["ftc"])["J"] < summarize(reproduce_runs["fixed_theta"])["J"]
    J_ftc = np.array([r["ftc"]["J"] for r in fault_runs])
    J_fixed = np.array([r["fixed"]["J"] for r in fault_runs])
    assert J_ftc.sum() < J_fixed.sum()
    assert np.mean(J_ftc < J_fixed) >= 0.8


def test_delta_r_is_exactly_zero_before_the_fault_is_declared(reproduce_runs):
    for name, tr in reproduce_runs.items():
        i = REPRO.faults[0].vehicle
        before = tr.t <= (REPRO.faults[0].onset if name == "oracle_ftc" else tr.detected_at[i])
        dr = tr.r - tr.r_nominal
        assert np.all(dr[before] == 0.0), name


def test_faulty_vehicle_is_not_tuned(reproduce_runs):
    i = REPRO.faults[0].vehicle
    for name in ("ftc", "ftc_paper", "fixed_theta", "oracle_ftc"):
        tr = reproduce_runs[name]
        assert np.all(tr.r[:, i] == tr.r_nominal[:, i]), name  # (17b)


def test_paper_variant_switches_off_when_its_constraints_fail(reproduce_runs, reproduce_controllers):
    c = reproduce_controllers["ftc_paper"]  # its log is of the run reproduce_runs["ftc_paper"]
    assert c.log and all("switch_on" in entry for entry in c.log)
    tr = reproduce_runs["ftc_paper"]
    if not any(entry["switch_on"] for entry in c.log):
        assert np.all(tr.r == tr.r_nominal)


@pytest.mark.parametrize("limits", [False, True])
def test_local_accommodation_cancels_the_fault(limits):
    """The steady lag f/k_p (3.6 m here) is gone.  On the limited plant the governor keeps the car
    from catching up the ground it lost before the fault was declared (0.30 m measured), as a real
    car at the speed limit would."""
    cfg = REPRO.replace(demand={"n_min": 1, "n_max": 1}, horizon=25.0, vehicle={"limits": limits},
                        faults=[{"vehicle": 0, "onset": 2.0, "kind": "bias", "magnitude": -0.9}])
    free = rollout(cfg.replace(faults=[]), None, 0, stop_when_done=False)
    tr = rollout(cfg, LocalAccommodation(), 0, stop_when_done=False)
    late = (tr.t > 18.0) & tr.active[:, 0]
    lag = free.X[late, 0, 0] - tr.X[late, 0, 0]
    if limits:
        assert np.all(lag >= 0.0) and lag.max() < 0.1 * 0.9 / cfg.vehicle.kp
    else:
        np.testing.assert_allclose(lag, 0.0, atol=0.02)


def test_two_simultaneous_faults_are_handled():
    cfg = REPRO.replace(faults=[{"vehicle": 2, "onset": 4.0, "kind": "bias", "magnitude": -0.6},
                                {"vehicle": 5, "onset": 4.0, "kind": "bias", "magnitude": -0.8}])
    tr = rollout(cfg, CollaborativeFTC(), 3)
    assert np.isfinite(tr.detected_at[[2, 5]]).all()
    assert np.all(tr.r[:, [2, 5]] == tr.r_nominal[:, [2, 5]])  # neither faulty vehicle is tuned
    assert summarize(tr)["collisions"] == 0


# ---------------------------------------------------------------------- the prediction
def _state_at(cfg, seed, k):
    params = SimParams.from_config(cfg)
    from cavenv.schedule import build_scenario

    sc = build_scenario(cfg, params.inter, np.random.default_rng(seed))
    batch = BatchScenario.stack([sc])
    st = SimState.initial(params, batch)
    st, _, _ = advance(params, batch, st, np.zeros((1, cfg.max_vehicles, 2)), k)
    return params, sc, batch, st


def _linear_plant_with_a_fault():
    """The linear plant (limits off) at step 300 of seed 0, with a -0.5 m/s^2 bias on vehicle 1 from 0 s:
    (cfg, params, scenario, batch, state, the driving vehicles, the faulty ones)."""
    cfg = CAVConfig.from_dict({"faults": [{"vehicle": 1, "onset": 0.0, "kind": "bias", "magnitude": -0.5}],
                               "vehicle": {"limits": False}})
    params, sc, batch, st = _state_at(cfg, 0, 300)
    faulty = np.zeros(cfg.max_vehicles, dtype=bool)
    faulty[1] = True
    return cfg, params, sc, batch, st, st.status[0] == DRIVING, faulty


def test_prediction_matches_the_simulator_over_the_window():
    # the linear plant (the limits off): the prediction is its exact model; with the limits on it is
    # the plant's on the plans that keep the limit rows (test_accepted_plans_keep_the_plant_limits)
    cfg, params, sc, batch, st, active, faulty = _linear_plant_with_a_fault()
    P = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.full(10, -0.5), faulty,
                       10.0, 5, route=sc.route)
    sim = st
    for s in range(1, len(P.t)):
        sim, _, _ = advance(params, batch, sim, np.zeros((1, 10, 2)), cfg.substeps)
        # the plant's model, r* at every physics mid-step: exact up to rounding and the exits
        driving = sim.status[0, P.idx] == DRIVING
        assert P.on_road[s][driving].all()  # on_road: may still be on the road under some plan
        np.testing.assert_allclose(P.x_nom[s, driving, 0], sim.X[0, P.idx[driving], 0], atol=1e-3)
        np.testing.assert_allclose(P.x_nom[s, driving, 2], sim.X[0, P.idx[driving], 2], atol=1e-3)


def test_vehicles_that_enter_inside_the_window_are_predicted_from_their_entry():
    """Seed 0 at 0.5 s: vehicles 8 and 9 (9 coupled to 8) start at 1.27 s and 3.41 s.  Predicted with
    the driving ones, each stands off the road until its start step and then runs as the plant runs it
    (the linear plant: its exact model), its coupling included; its rows of X are not read."""
    cfg = CAVConfig.from_dict({"vehicle": {"limits": False}})
    params, sc, batch, st = _state_at(cfg, 0, 50)
    t0 = st.k * cfg.dt
    later = sc.present & (sc.phases[:, 0, 0] > t0)
    assert list(np.flatnonzero(later)) == [8, 9] and sc.pred[9] == 8
    active = (st.status[0] == DRIVING) | later
    X = st.X[0].copy()
    X[later] = 123.0  # not read
    P = predict_window(cfg, t0, X, active, sc.pred, sc.phases, np.zeros(10), np.zeros(10, dtype=bool), 10.0, 5,
                       route=sc.route, tuned=st.status[0] == DRIVING)
    assert not np.isin(P.idx[P.tuned], [8, 9]).any()
    assert np.isin([8, 9], P.idx[P.affected]).all()  # followers of tuned vehicles: z moves them
    sim = st
    for s in range(1, len(P.t)):
        sim, _, _ = advance(params, batch, sim, np.zeros((1, 10, 2)), cfg.substeps)
        driving = sim.status[0, P.idx] == DRIVING
        assert (P.on_road[s] == driving)[np.isin(P.idx, [8, 9])].all()
        np.testing.assert_allclose(P.x_nom[s, driving], sim.X[0, P.idx[driving]], atol=1e-3)
    np.testing.assert_allclose(P.limited_states(np.zeros(P.G.shape[-1])), P.x_nom, atol=1e-9)
    G9 = P.G[:, list(P.idx).index(9)]
    assert np.all(G9[P.t < sc.phases[9, 0, 0] - 0.05] == 0.0) and np.abs(G9).max() > 0.0


def test_prediction_sensitivity_is_the_exact_response_to_an_increment():
    cfg = CAVConfig()
    params, sc, batch, st = _state_at(cfg, 1, 200)
    active = st.status[0] == DRIVING
    P = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.zeros(10),
                       np.zeros(10, dtype=bool), 4.0, 4, route=sc.route)
    z = np.zeros(P.G.shape[-1])
    z[len(P.tuned) + 2] = 1.0  # a unit increment for the third tuned vehicle in block 1
    # recompute by hand with the plant's group model, physics step by physics step:
    # x_{k+1} = Ad x_k + Bd (r* + S dz), dz held over its block
    Ad, Bd, _ = group_discrete(cfg.vehicle, np.array([list(P.idx).index(p) if p in P.idx else -1
                                                       for p in sc.pred[P.idx]]), cfg.dt)
    per = (len(P.t) - 1) // 4
    x = np.zeros(4 * len(P.idx))
    for s in range(len(P.t) - 1):
        u = np.zeros(2 * len(P.idx))
        if s // per == 1:
            u[2 * P.tuned[2]] = 1.0
        for _ in range(cfg.substeps):
            x = Ad @ x + Bd @ u
        np.testing.assert_allclose((P.G[s + 1] @ z).ravel(), x, atol=1e-10)


def _assert_the_plant_runs(X_pred, P, Z, cfg, params, batch, st):
    """The simulator from ``st`` with the tuned vehicles' increments Z (K, m) held over their blocks
    stays within 1 mm and 1 mm/s of the predicted states ``X_pred`` (S+1, n, 4) of P."""
    sim = st
    for s in range(len(P.t) - 1):
        dr = np.zeros((1, 10, 2))
        dr[0, P.idx[P.tuned], 0] = Z[P.block[s]]
        sim, _, _ = advance(params, batch, sim, dr, cfg.substeps)
        driving = sim.status[0, P.idx] == DRIVING
        np.testing.assert_allclose(X_pred[s + 1, driving, 0], sim.X[0, P.idx[driving], 0], atol=1e-3)
        np.testing.assert_allclose(X_pred[s + 1, driving, 2], sim.X[0, P.idx[driving], 2], atol=1e-3)


def test_a_plan_continued_on_its_block_grid_is_the_same_plan():
    """A plan made at t0 and predicted again ``elapsed`` samples later with its block grid kept
    (the first block that much shorter) is the same z: both predictions are the plant's run of the
    plan (the FTC's status quo at a re-optimisation between two block starts; shifted to start
    then, each block was held up to a block longer, sample_draw(20261224, 362))."""
    cfg = CAVConfig()
    params, sc, batch, st = _state_at(cfg, 1, 200)
    active = st.status[0] == DRIVING
    none = np.zeros(10, dtype=bool)
    P0 = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.zeros(10), none, 6.0, 3,
                        route=sc.route)
    m, e = len(P0.tuned), 7
    z = np.zeros(P0.G.shape[-1])
    z[:m], z[m:2 * m], z[2 * m:] = 3.0, -2.0, 1.0
    sim = st
    for s in range(e):
        dr = np.zeros((1, 10, 2))
        dr[0, P0.idx[P0.tuned], 0] = z.reshape(3, m)[P0.block[s]]
        sim, _, _ = advance(params, batch, sim, dr, cfg.substeps)
    P1 = predict_window(cfg, sim.k * cfg.dt, sim.X[0], active, sc.pred, sc.phases, np.zeros(10), none, 6.0, 3,
                        route=sc.route, elapsed=e)
    assert (P1.idx == P0.idx).all() and (P1.tuned == P0.tuned).all()
    np.testing.assert_array_equal(P1.block[:-e], P0.block[e:])
    np.testing.assert_allclose(P1.limited_states(z)[:-e], P0.limited_states(z)[e:], atol=1e-6)
    _assert_the_plant_runs(P1.limited_states(z), P1, z.reshape(3, m), cfg, params, batch, sim)
    with pytest.raises(ValueError, match="elapsed"):
        predict_window(cfg, sim.k * cfg.dt, sim.X[0], active, sc.pred, sc.phases, np.zeros(10), none, 6.0, 3,
                       route=sc.route, elapsed=P1.per)


@pytest.mark.parametrize("limits", [False, True])
def test_prediction_with_a_loss_of_effectiveness_is_the_plant(limits):
    """A faulty car predicted with the loss of its actuator (``loss``, f_hat its additive rest 0) is the
    plant with that fault (cavenv.faults: f = -m a_cmd, the command held over each physics step), the
    tuned car it follows moved by a plan: on the linear plant states(z), the sensitivity G through the
    coupling included, and limited_states(z) on the limited one, to the prediction's rounding."""
    cfg = CAVConfig.from_dict({"faults": [{"vehicle": 4, "onset": 0.0, "kind": "loss_of_effectiveness",
                                           "magnitude": 0.6}], "vehicle": {"limits": limits}})
    params, sc, batch, st = _state_at(cfg, 0, 300)
    active = st.status[0] == DRIVING
    assert active[4] and sc.pred[4] == 1 and active[1]
    faulty = np.zeros(10, dtype=bool)
    faulty[4] = True
    P = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.zeros(10), faulty, 6.0, 3,
                       route=sc.route, loss=np.where(faulty, 0.6, 0.0))
    m = len(P.tuned)
    j = list(P.tuned).index(list(P.idx).index(1))
    z = np.zeros(P.G.shape[-1])
    z[j], z[m + j] = 2.0, -1.5  # the faulty car's predecessor, blocks 0 and 1
    Z = z.reshape(P.K, m)
    _assert_the_plant_runs(P.limited_states(z) if limits else P.states(z), P, Z, cfg, params, batch, st)
    k4 = list(P.idx).index(4)
    assert np.abs(P.G[:, k4, 0, :] @ z).max() > 0.1  # the plan reaches the faulty car through the coupling
    without = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.zeros(10), faulty, 6.0, 3,
                             route=sc.route)
    assert np.abs(without.x_nom[:, k4, 0] - P.x_nom[:, k4, 0]).max() > 0.5  # the loss matters here


def test_limited_prediction_is_the_plant_with_its_limits():
    """limited_states steps the plant's limits: on a plan that asks more than the actuators give
    (+15 m, then -15 m on one vehicle: commands of 15 m/s^2 against a_max = 3 and b_max = 9) it is
    the simulator's run to the prediction's rounding, where the linear prediction is metres off;
    on the nominal plan, inside the limits, it is the linear one."""
    cfg = CAVConfig()
    params, sc, batch, st = _state_at(cfg, 1, 200)
    active = st.status[0] == DRIVING
    P = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.zeros(10),
                       np.zeros(10, dtype=bool), 4.0, 4, route=sc.route)
    m = len(P.tuned)
    z = np.zeros(P.G.shape[-1])
    z[0], z[m] = 15.0, -15.0  # the first tuned vehicle, blocks 0 and 1
    Z = z.reshape(P.K, m)
    X_lim, X_lin = P.limited_states(z), P.states(z)
    _assert_the_plant_runs(X_lim, P, Z, cfg, params, batch, st)
    j = P.tuned[0]
    assert np.abs(X_lin[:, j, 0] - X_lim[:, j, 0]).max() > 1.0
    np.testing.assert_allclose(P.limited_states(0 * z), P.x_nom, atol=1e-9)


def test_a_standing_faulty_car_is_predicted_to_stay_where_it_stands():
    """A declared faulty car at a standstill stays there in the prediction, linear and limited, however
    far its set-point runs ahead (its estimate says nothing about a car the speed floor holds: with
    f_hat held, the loop would drive it off as soon as k_p (r - p) beat f_hat, ``sample_draw(4242, 719)``);
    a healthy standing car, or a faulty one that moves, is the loop's."""
    cfg = CAVConfig()
    params, sc, batch, st = _state_at(cfg, 1, 200)
    active = st.status[0] == DRIVING
    i = int(np.flatnonzero(active)[0])
    X = st.X[0].copy()
    X[i, 2] = 0.0  # standing, its set-point far ahead
    f_hat = np.where(np.arange(10) == i, -1.0, 0.0)
    faulty = np.arange(10) == i

    def window(X, faulty):
        P = predict_window(cfg, st.k * cfg.dt, X, active, sc.pred, sc.phases, f_hat, faulty, 4.0, 4,
                           route=sc.route)
        j = int(np.flatnonzero(P.idx == i)[0])
        return P.x_nom[:, j], P.limited_states(np.zeros(P.G.shape[-1]))[:, j]

    for x in window(X, faulty):
        np.testing.assert_array_equal(x[:, 0], X[i, 0])
        np.testing.assert_array_equal(x[:, 2], 0.0)
    for x in window(X, np.zeros(10, dtype=bool)):  # healthy: it drives off
        assert x[-1, 0] > X[i, 0] + 1.0
    moving = X.copy()
    moving[i, 2] = 1.0
    for x in window(moving, faulty):
        assert x[-1, 0] > X[i, 0] + 1.0


def test_the_coupling_closures_follow_the_chain_both_ways_and_stop_at_cars_off_the_road():
    pred = np.array([-1, 0, 1, -1, 3])  # 0 <- 1 <- 2 and 3 <- 4
    on = np.ones(5, dtype=bool)
    one = np.zeros(5, dtype=bool)
    one[0] = True
    assert with_followers(one, pred, on).tolist() == [True, True, True, False, False]
    last = np.zeros(5, dtype=bool)
    last[2] = True
    assert with_predecessors(last, pred, on).tolist() == [True, True, True, False, False]
    on[1] = False  # 1 has left: the chain is cut there
    assert with_followers(one, pred, on).tolist() == [True, False, False, False, False]
    assert with_predecessors(last, pred, on).tolist() == [False, False, True, False, False]
    assert one.sum() == 1 and last.sum() == 1  # the masks given are not changed


def test_received_states_are_carried_forward_by_their_age():
    """advanced_by_age: constant acceleration at the loop's command, within the limits, exactly; a
    standstill inside the age, the governor; standing cars, age 0 and nothing received as they are."""
    cfg = CAVConfig()
    v = cfg.vehicle
    M = cfg.speed_limit + cfg.speed_tolerance
    # rows: free, braking to a stop inside the age, at the governor, standing, nothing received, age 0
    X = np.array([[10.0, 0.1, 8.0, 0.2], [20.0, 0.0, 0.5, 0.0], [30.0, 0.0, M - 0.05, 0.0],
                  [40.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [50.0, 0.0, 5.0, 0.0]])
    age = np.array([0.2, 0.3, 0.3, 0.3, np.inf, 0.0])
    a_free = 0.5
    r_p = np.array([10.0 + (a_free + v.kd * 8.0) / v.kp, 0.0, 1000.0, 1000.0, 0.0, 50.0])
    f_hat = np.zeros(6)
    out = advanced_by_age(cfg, X, age, r_p, f_hat)
    tau = 0.2
    np.testing.assert_allclose(out[0], [10.0 + 8.0 * tau + 0.5 * a_free * tau ** 2, 0.1 + 0.2 * tau,
                                        8.0 + a_free * tau, 0.2], atol=1e-12)
    # command far below -b_max: brakes at b_max and stops after 0.5 / 9 s
    np.testing.assert_allclose(out[1, [0, 2]], [20.0 + 0.5 ** 2 / (2 * v.max_brake), 0.0], atol=1e-12)
    # a_max up to M + tolerance, then M
    t_gov = 0.05 / v.max_accel
    np.testing.assert_allclose(out[2, [0, 2]], [30.0 + (M - 0.05) * t_gov + 0.5 * v.max_accel * t_gov ** 2
                                                + M * (0.3 - t_gov), M], atol=1e-12)
    np.testing.assert_array_equal(out[3:], X[3:])
    assert advanced_by_age(cfg, X, None, r_p, f_hat) is X


@settings(max_examples=200, deadline=None)
@given(p=floats(0.0, 300.0), speed=floats(0.0, 13.0), lead=floats(-100.0, 100.0),
       f=floats(-20.0, 5.0), age=floats(0.0, 1.0))
def test_carried_forward_states_stay_within_the_plants_limits(p, speed, lead, f, age):
    cfg = CAVConfig()
    X = np.array([[p, 0.0, speed, 0.0]])
    out = advanced_by_age(cfg, X, np.array([age]), np.array([p + lead]), np.array([f]))[0]
    assert 0.0 <= out[2] <= cfg.speed_limit + cfg.speed_tolerance + 1e-12
    assert out[0] >= p - 1e-12  # never backwards
    assert out[0] - p <= max(speed, out[2]) * age + 1e-9  # no faster than its speeds


def test_predicted_commands_are_the_loops_acceleration():
    """a_nom and Ga are the commands k_p (r - p) - k_d p_dot + u_c + f of the affected vehicles: on
    the linear plant their sum over a sample is the predicted change of speed (to O(dt))."""
    cfg, params, sc, batch, st, active, faulty = _linear_plant_with_a_fault()
    tuned = active & ~faulty
    tuned[np.flatnonzero(tuned)[::2]] = False  # half of them: the others are affected only as followers
    P = predict_window(cfg, st.k * cfg.dt, st.X[0], active, sc.pred, sc.phases, np.full(10, -0.5), faulty,
                       10.0, 5, route=sc.route, tuned=tuned)
    z = np.random.default_rng(0).uniform(-3.0, 3.0, P.G.shape[-1])
    n_sub = cfg.substeps
    dv = np.diff(P.states(z)[:, P.affected, 2], axis=0)  # (S, n_aff)
    a = P.accel(z).reshape(-1, n_sub, len(P.affected)).sum(axis=1) * cfg.dt
    ok = P.on_road[1:, P.affected]
    assert np.abs(a - dv)[ok].max() < 0.02
    assert np.abs(P.Ga).max() > 0.1  # z does move the commands


# ---------------------------------------------------------------------- scope, stand-down, limits
def batch40() -> CAVConfig:
    """``configs/paper.yaml`` with a batch of 40 vehicles and a -1 m/s^2 bias on vehicle 5 at 5 s."""
    return make_config(CONFIGS / "paper.yaml").replace(
        demand={"n_min": 40, "n_max": 40}, faults=[{"vehicle": 5, "onset": 5.0, "kind": "bias", "magnitude": -1.0}])


@pytest.fixture(scope="module")
def batch40_runs():
    cfg = batch40()
    ftc = CollaborativeFTC()
    return cfg, ftc, rollout(cfg, NominalController(), 0), rollout(cfg, ftc, 0)


def test_batch_40_ftc_is_safe_where_nominal_is_and_reports_the_governor(batch40_runs):
    cfg, _, nominal, ftc = batch40_runs
    s_nom, s_ftc = summarize(nominal), summarize(ftc)
    assert np.isfinite(ftc.detected_at[5])  # the fault is declared: the FTC acts
    assert s_nom["collisions"] == 0 and s_ftc["collisions"] == 0
    assert s_ftc["speeding_s"] == 0.0
    for s in (s_nom, s_ftc):
        assert np.isfinite(s["governor_s"]) and s["governor_s"] >= 0.0
    print(f"governor_s nominal {s_nom['governor_s']:.2f}, ftc {s_ftc['governor_s']:.2f}; "
          f"limit_s nominal {s_nom['limit_s']:.2f}, ftc {s_ftc['limit_s']:.2f}")


def test_ftc_stands_down_once_the_faulty_vehicle_has_left(batch40_runs):
    cfg, c, _, tr = batch40_runs
    i = 5
    left = tr.t[np.flatnonzero(tr.active[:, i])[-1]]  # the faulty vehicle's last step on the road
    assert left < tr.t[-1] - 10.0  # the run goes on without it
    # no optimisation for the fault after it has left: after it only the stand-down's checks, which keep
    # the accepted plan while its ramp is less safe (and optimise it once more, with no fault, where the plan
    # continued has a contact), and end in releasing every vehicle
    assert c.log and all(e["f_hat"] == 0.0 for e in c.log if e["t"] > left)
    checks = [e for e in c.scope_log if e["t"] > left]
    assert all("stand_down" in e for e in checks)
    assert len([e for e in c.log if e["t"] > left]) == sum(e["stand_down"] == "optimise" for e in checks)
    assert checks and checks[-1]["stand_down"] == "release"
    released = checks[-1]["t"]
    dr = np.where(tr.active, tr.r[..., 0] - tr.r_nominal[..., 0], 0.0)
    after = tr.t > released
    assert np.abs(dr[tr.t <= left]).max() > 0.1  # it did tune before
    # the ramp: |Delta r| only falls after the exit, by at most rho h per decision step, to exactly 0
    mag = np.abs(dr[after])
    both = tr.active[after][1:] & tr.active[after][:-1]  # a vehicle that leaves the road drops out
    step = np.where(both, np.diff(mag, axis=0), 0.0)
    assert step.max() <= 1e-9
    assert -step.min() <= c.release_rate * cfg.decision_dt + 1e-9
    done = np.flatnonzero(~(mag > 0).any(axis=1))
    assert len(done) and np.all(mag[done[0]:] == 0.0)  # then exactly zero, and it stays zero
    assert tr.t[after][done[0]] < tr.t[-1] - 1.0


def test_a_far_vehicle_on_a_path_that_cannot_meet_the_faulty_ones_is_never_tuned(batch40_runs):
    cfg, c, _, tr = batch40_runs
    i = 5
    meet = routes_meet(cfg)
    apart = [j for j in range(cfg.max_vehicles) if not meet[tr.route[j], tr.route[i]]]
    assert apart
    tuned_ever = set(np.concatenate([e["tuned"] for e in c.log]).tolist())
    assert tuned_ever and not tuned_ever & set(apart)
    dr = tr.r[..., 0] - tr.r_nominal[..., 0]
    assert np.all(dr[:, apart] == 0.0)
    # and the scope is not everyone on the road: at most a third of the cars driving at each decision
    for e in c.log:
        driving = tr.active[np.searchsorted(tr.t, e["t"] + 1e-9)].sum()
        assert len(e["tuned"]) <= driving / 3, (e["t"], len(e["tuned"]), driving)


def test_accepted_plans_keep_the_plant_limits(batch40_runs):
    cfg, c, _, tr = batch40_runs
    tol = ACCEPT_TOL
    # plans whose speed and command rows hold (their gap rows may not: a fault ate into a gap)
    feasible = [e for e in c.log if min(e["worst_speed_room"], e["worst_accel_room"]) >= -tol]
    assert feasible
    for e in feasible:  # the predicted commands within [-b_max, a_max] and the speeds <= M
        lo, hi = e["accel_range"]
        assert -cfg.vehicle.max_brake - tol <= lo and hi <= cfg.vehicle.max_accel + tol, e["t"]
        assert e["speed_max"] <= cfg.speed_limit + tol, e["t"]
    # a plan accepted by the supervisor's second rule (some gap the fault ate into cannot be restored)
    # takes no command past its limit where the fallback keeps it, nor further past than the fallback
    for e in c.log:
        assert e["worst_accel_room"] >= min(e["worst_accel_room_fallback"], 0.0) - tol, e["t"]
    # the plant then stays off its limits but for the boundary of a feasible row
    assert summarize(tr)["limit_s"] <= 0.5


# ---------------------------------------------------------------------- held-out reproducers
@pytest.mark.parametrize("index", [9, 69])
def test_held_out_reproducers_ftc_does_not_collide_where_nominal_does_not(index):
    cfg, seed = held_out_draw(index)
    nominal = summarize(rollout(cfg, NominalController(), seed))
    assert nominal["collisions"] == 0
    c = CollaborativeFTC()
    tr = rollout(cfg, c, seed)
    assert summarize(tr)["collisions"] == 0
    # the FTC never acts while no declared faulty vehicle is on the road
    faulty = np.isfinite(tr.detected_at)
    on = (tr.active[:, faulty] & (tr.t[:, None] >= tr.detected_at[faulty][None])).any(axis=1)
    assert all(on[np.searchsorted(tr.t, e["t"] + 1e-9)] or e["t"] < tr.t[0] for e in c.log)


# FTC-only collisions of the safety sweep (cavftc.eval.safety_sweep.sample_draw(root, index)) on the limited
# plant, each with what the FTC got wrong:
SWEEP_REPRODUCERS = {
    # lossy, loss of effectiveness: kept a plan whose linear prediction said the cars stayed apart while
    # its commands were past the actuators' reach (RESULTS_VERSION 8)
    (4242, 372): "linear prediction past the limits",
    # ideal, ramp: released a car it had pushed ahead of its reservation the moment the faulty one left,
    # into a crossing car (RESULTS_VERSION 8)
    (4242, 686): "released at the exit",
    # ideal, batch 33 / 35 / 30: kept a plan as fallback whose contact z = 0 avoided, because z = 0
    # brought another pair-sample into contact (a contact with the faulty car every option had; analysed
    # on 212, 789 and 842 are cleared by the same change)
    (20261218, 212): "fallback by summed contact",
    (4242, 789): "fallback by summed contact",
    (4242, 842): "fallback by summed contact",
    # lossy Poisson: a car coupled 100 m behind a tuned one, slowed by it through the coupling, was not
    # predicted, and its follower 6 m behind rear-ended it (analysed on 366; 84 is cleared by the same change)
    (20261218, 366): "unpredicted coupled followers",
    (4242, 84): "unpredicted coupled followers",
    # lossy Poisson: planned from states 0.1-0.2 s old (1-3 m at M), a tuned car put into a crossing one
    # (analysed on 280; 271 is cleared by the same change)
    (20261218, 280): "stale states",
    (4242, 271): "stale states",
    # lossy, stop: every option predicted a contact; the optimum from the best-ranked one had one left
    # where the optimum from another had none
    (4242, 719): "optimised from one fallback only",
    # lossy Poisson, sensor bias +4.6 m: the estimate's transient declared a fault and settled at 0
    # within 0.5 s; the FTC went on moving the cars near the car's reported (not its true) position
    (4242, 23): "a sensor bias",
    # lossy batch 32, sensor bias +3.4 m: the same, and once the estimate was quiet the stand-down kept a
    # follower 6 m ahead of its plan (the FTC believed its leader 3.4 m further on than it was) until it
    # drove into it
    (20261218, 324): "a sensor bias",
    # lossy Poisson, sensor bias +2.1 m (found by the first run with the sensor fault identified): after
    # the faulty car had left, the stand-down kept a plan (a car 30 m ahead of its reservation) whose
    # prediction had a contact, because the ramp had a contact where the plan had none; they collided
    (4242, 343): "optimised in the stand-down",
    # ideal batch 40, loss 0.57 (the unseen root 20261224, after the roots above were tuned on): the status quo
    # of a re-optimisation between two block starts was the plan shifted to start then, each block held up
    # to a block longer; kept from 7.9 s, it held a car 15 m back until its follower could no longer clear it
    (20261224, 362): "status quo off the plan's grid",
    # lossy batch 30, bias -1.5 (the fresh quarter 500-749 of root 20261224, after the change above): a plan held
    # car 16 30 m back near its entry, not seeing car 19, reserved to enter 0.7 s later behind it at the approach
    # speed; 19 entered 13 m behind 16 and ran into it
    (20261224, 567): "an entrant unpredicted",
}


@pytest.mark.parametrize("root, index", list(SWEEP_REPRODUCERS), ids=[f"{r}-{i}" for r, i in SWEEP_REPRODUCERS])
def test_safety_sweep_reproducers_ftc_does_not_collide_where_nominal_does_not(root, index):
    """The FTC-only collisions of the safety sweeps (SWEEP_REPRODUCERS) are gone, each for its reason."""
    from cavftc.eval.safety_sweep import sample_draw

    d = sample_draw(root, index)
    cfg = d.config()
    assert summarize(rollout(cfg, NominalController(), d.seed))["collisions"] == 0
    c = CollaborativeFTC()
    tr = rollout(cfg, c, d.seed)
    assert summarize(tr)["collisions"] == 0
    why = SWEEP_REPRODUCERS[root, index]
    if why == "released at the exit":  # released by the stand-down's check on the limited plant, not at the exit
        checks = [e for e in c.scope_log if "stand_down" in e]
        assert checks and checks[-1]["stand_down"] == "release"
    if why == "optimised in the stand-down":  # once no fault counted, a contact of the plan was optimised away
        assert any(e.get("stand_down") == "optimise" for e in c.scope_log)
    if why == "an entrant unpredicted":  # predicted before it entered
        k = np.searchsorted(tr.t, [e["t"] - 1e-9 for e in c.scope_log])
        assert any((~tr.active[ki, e["predicted"]]).any() for ki, e in zip(k, c.scope_log, strict=True))
    if why == "a sensor bias":  # identified from the jump of the reported position, within its bound
        (found,) = c.sensor_log
        assert found["vehicle"] == d.vehicle and d.onset <= found["t"] <= d.onset + 0.5
        assert found["offset"] == pytest.approx(d.magnitude, abs=0.2)


# The held-out compare preset's FTC-only collisions (configs/eval/compare.yaml, row loss_of_effectiveness:
# 0.9 on vehicle 2 at 5 s, 40 s, max_delta_r 1000 m; found on 2026-12-24).  226015437: car 5, moved up to 21 m
# ahead of its plan earlier, ran into the faulty car on the exit at 19.2 s (3 cars); 511042803: car 3 entered
# the box while the faulty car was still crossing it, 13.0 s (5 cars): the loss predicted as a constant f_hat.
@pytest.mark.parametrize("seed", [226015437, 511042803])
def test_compare_loss_of_effectiveness_ftc_does_not_collide_where_nominal_does_not(seed):
    """The compare preset's two FTC-only collisions: predicted with its estimate held, the car that
    had lost 90 % of its actuator ran ahead while it braked (cavftc.controllers.effectiveness)."""
    assert summarize(rollout(COMPARE_LOE, NominalController(), seed))["collisions"] == 0
    assert summarize(rollout(COMPARE_LOE, CollaborativeFTC(), seed))["collisions"] == 0


def test_a_sensor_bias_found_in_the_messages_is_tolerated():
    """Issue 16's case: -8 m on vehicle 3 of the paper's example at 5 s.  The observer never declares
    it; the FTC identifies it from the jump of the reported position, plans from the corrected one,
    and no car crashes (8 crashed with and without the FTC before; 7 without it here)."""
    cfg = REPRO.replace(faults=[{"vehicle": 3, "onset": 5.0, "kind": "sensor_bias", "magnitude": -8.0}])
    nominal = rollout(cfg, NominalController(), 0)
    assert np.isinf(nominal.detected_at[3]) and summarize(nominal)["collisions"] >= 6
    c = CollaborativeFTC()
    assert summarize(rollout(cfg, c, 0))["collisions"] == 0
    (found,) = c.sensor_log
    assert found["vehicle"] == 3 and found["t"] == pytest.approx(5.0)
    assert found["offset"] == pytest.approx(-8.0, abs=0.01)


class _DeclaredBriefly(CollaborativeFTC):
    """The FTC on an input where vehicle 8 has declared a fault from 5 s on, with an estimate of
    -0.5 m/s^2 over [5, 6) s and 0 after it (a transient)."""

    def act(self, obs):
        if obs.t >= 5.0 - 1e-9:
            detected, f_hat = obs.detected.copy(), obs.f_hat.copy()
            detected[8], f_hat[8] = True, -0.5 if obs.t < 6.0 - 1e-9 else 0.0
            obs = replace(obs, detected=detected, f_hat=f_hat)
        return super().act(obs)


def test_a_fault_whose_estimate_has_been_quiet_for_quiet_time_no_longer_counts():
    cfg = REPRO.replace(horizon=20.0)
    quiet = _DeclaredBriefly()
    rollout(cfg, quiet, REPRODUCE_SEED)
    assert quiet.log and max(e["t"] for e in quiet.log) <= 6.0 + quiet.quiet_time + cfg.decision_dt
    never = _DeclaredBriefly(quiet_time=1e9)  # the control: the fault counts while it is declared
    rollout(cfg, never, REPRODUCE_SEED)
    assert max(e["t"] for e in never.log) > 6.0 + quiet.quiet_time + 2 * cfg.decision_dt


# ---------------------------------------------------------------------- bad input
def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="variant"):
        CollaborativeFTC("greedy")
    with pytest.raises(ValueError, match="window"):
        CollaborativeFTC(window=0.0)
    with pytest.raises(ValueError, match="theta"):
        FixedTheta(float("nan"))
    with pytest.raises(RuntimeError, match="before reset"):
        CollaborativeFTC().act(None)


def test_oracle_needs_the_true_fault():
    from dataclasses import replace

    c = OracleFTC()
    c.reset(REPRO)
    tr_input = _controller_input_example()
    with pytest.raises(ValueError, match="true fault"):
        c.act(replace(tr_input, f_true=None))


def _controller_input_example():
    from cavenv.controller import ControllerInput

    n = REPRO.max_vehicles
    return ControllerInput(t=0.0, X=np.zeros((n, 4)), active=np.zeros(n, dtype=bool), r_nominal=np.zeros((n, 2)),
                           f_hat=np.zeros(n), detected=np.zeros(n, dtype=bool), route=np.zeros(n, dtype=np.int64),
                           pred=np.full(n, -1), plan=np.zeros((n, 7, 4)))
