"""Tests of the CBF-QP safety filter with virtual-lane barriers (controllers/cbf_qp.py): the lane
geometry against closed forms and a property test, the barrier rows against a finite difference
of the plant's linear model, the order and its flip, the QP's constraints at every solve, the
barrier on the true states along trajectories, collision-freedom with and without large faults,
and bad arguments."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cavenv import CAVConfig, ControllerInput, rollout, summarize
from cavenv.geometry import Intersection
from cavenv.group_model import group_matrices, zoh
from cavenv.route_pairs import GEOMETRY_STEP, circle_cover, virtual_lanes
from cavenv.schedule import build_scenario, time_to_reach
from cavftc.controllers import CBFSafetyFilter
from cavftc.controllers.cbf_qp import lane_rows, planned_arrival, true_barrier

CFG = CAVConfig()
V = CFG.vehicle
OFFSETS, RADIUS = circle_cover(V.length, V.width, 3)
D = 2 * RADIUS + 0.5
LANES = virtual_lanes(CFG.intersection, float(V.length), float(V.width), 3, round(D, 9))
INTER = Intersection(CFG.intersection)


def _route(a, t):
    return INTER.route_index(a, t)


def test_lane_geometry_closed_forms():
    """One straight route: G = (o_max - o_min) + D + step (collinear circles); opposite straight
    lanes never touch (NaN); perpendicular straights meeting at their reference points: the
    circles (u_a + o_k, 0), (0, u_b + o_l) touch inside D, so G = sqrt(2) D + (o_max - o_min) + step,
    the same both ways, and the zones straddle 0."""
    ns, sn, ws = _route("N", "straight"), _route("S", "straight"), _route("W", "straight")
    spread = OFFSETS[-1] - OFFSETS[0]
    assert LANES.gap[ns, ns] == pytest.approx(spread + D + GEOMETRY_STEP, abs=GEOMETRY_STEP)
    assert LANES.ref[ns, ns] == 0.0 and LANES.zone_lo[ns, ns] <= 0.0
    assert LANES.zone_hi[ns, ns] >= INTER.table[ns, -3] - 1.0
    assert np.isnan(LANES.gap[ns, sn]) and np.isnan(LANES.gap[sn, ns])
    for a, b in ((ns, ws), (ws, ns)):
        assert LANES.gap[a, b] == pytest.approx(np.sqrt(2) * D + spread + GEOMETRY_STEP, abs=2 * GEOMETRY_STEP)
        assert LANES.zone_lo[a, b] < 0.0 < LANES.zone_hi[a, b]
    # the reference points are the crossing: the same plane point on both routes
    pa = INTER.poses(np.array([ns]), np.array([LANES.ref[ns, ws]]))[0, :2]
    pb = INTER.poses(np.array([ws]), np.array([LANES.ref[ws, ns]]))[0, :2]
    assert np.hypot(*(pa - pb)) < GEOMETRY_STEP


def _min_circle_distance(ra, pa, rb, pb):
    poses = INTER.poses(np.array([ra, rb]), np.array([pa, pb]))
    head = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=-1)
    c = poses[:, None, :2] + OFFSETS[None, :, None] * head[:, None, :]
    return float(np.min(np.linalg.norm(c[0][:, None] - c[1][None, :], axis=-1)))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 11), st.integers(0, 11), st.floats(-40.0, 40.0), st.floats(0.0, 40.0))
def test_virtual_lane_gap_keeps_footprints_apart(a, b, u_a, extra):
    """Property: any configuration with u_b - u_a >= G_ab (a virtually behind b by the gap) has
    every circle pair at least D apart, up to the 0.25 m sampling of the geometry."""
    if np.isnan(LANES.gap[a, b]):
        return
    u_b = u_a + LANES.gap[a, b] + extra
    pa, pb = u_a + LANES.ref[a, b], u_b + LANES.ref[b, a]
    lengths = INTER.table[:, -3]
    if not (0.0 <= pa <= lengths[a] and 0.0 <= pb <= lengths[b]):
        return
    assert _min_circle_distance(a, pa, b, pb) >= D - 0.2


def test_planned_arrival_matches_time_to_reach():
    """The vectorised planned arrival equals the scalar cavenv.schedule.time_to_reach on every
    reserved profile of a 10-vehicle scenario, at targets before, inside and after its dips."""
    cfg = CAVConfig.from_yaml("configs/paper.yaml")
    sc = build_scenario(cfg, INTER, np.random.default_rng(3))
    plan = sc.phases[sc.present]
    for target in (0.0, 50.0, 150.0, 200.0, 210.0, 300.0):
        want = np.array([time_to_reach(ph, target) for ph in plan])
        np.testing.assert_allclose(planned_arrival(plan, np.full(len(plan), target)), want, rtol=1e-12)


def _pair(case: str):
    """A same-lane pair (N straight, the follower coupled to its leader, closing at 2 m/s), a
    crossing pair (W straight in the box follows S left leaving it) and the crossing pair with
    the follower far before its zone (the zone barrier the larger): states, set-points, faults."""
    L_in = CFG.intersection.approach_length
    if case == "lane":
        r = _route("N", "straight")
        route = np.array([r, r])
        X = np.array([[L_in - 10.0, 0.05, 9.0, 0.1], [L_in - 22.0, -0.2, 11.0, -0.1]])
        pred = np.array([-1, 0])
    else:
        ahead, back = (25.0, 2.0) if case == "cross" else (5.0, 60.0)
        route = np.array([_route("S", "left"), _route("W", "straight")])
        X = np.array([[L_in + ahead, 0.3, 8.0, 0.2], [L_in - back, -0.1, 10.0, -0.3]])
        pred = np.array([-1, -1])
    r_star = np.array([[X[0, 0] + 20.0, 0.0], [X[1, 0] + 25.0, 0.0]])
    f_hat = np.array([-0.4, 0.2])
    return route, X, pred, r_star, f_hat


@pytest.mark.parametrize("case, zone", [("lane", False), ("cross", False), ("far", True)])
def test_lane_rows_match_finite_difference_of_linear_model(case, zone):
    """The braking-distance barrier h = max(h_lane, h_zone) and its row: h_dot = h_dot0 + dh_da k_p dr_f
    (leader's acceleration a0_l + k_p dr_l given) against central differences of h along the exact
    solution of the continuous group model (2)/(4) with r = r* + dr held (coupling included);
    vehicle 1 follows vehicle 0 faster than it (the braking term is on).  The three cases cover
    the lane row (same lane and crossing) and the zone row.  With the sampling speed margin dv > 0
    the row's h_dot bounds the true one from below whenever a_f >= -b_f."""
    route, X, pred, r_star, f_hat = _pair(case)
    A, B, E, _ = group_matrices(V, pred)
    dr = np.array([1.5, -2.0])
    r = r_star.copy()
    r[:, 0] += dr
    u = np.concatenate([r.ravel(), f_hat])
    x0 = X.ravel()
    f, l_ = np.array([1]), np.array([0])
    bf, bl = 7.0, V.max_brake

    def h_at(eps):
        Ad, Bd = zoh(A, np.hstack([B, E]), eps)
        x = (Ad @ x0 + Bd @ u).reshape(2, 4)
        return lane_rows(LANES, route, x, f, l_, np.zeros(2), np.zeros(1), bf, bl)["h"]

    eps = 1e-3
    hp, h0, hm = h_at(eps), h_at(0.0), h_at(-eps)
    xdot0 = A @ x0 + np.hstack([B, E]) @ np.concatenate([r_star.ravel(), f_hat])
    a0 = xdot0[2::4]
    a_l = a0[l_] + V.kp * dr[0]
    rows = lane_rows(LANES, route, X, f, l_, a0, a_l, bf, bl)
    assert bool(rows["zone"][0]) == zone and bool(rows["brake"][0])
    np.testing.assert_allclose(rows["h"], h0, rtol=1e-12)
    np.testing.assert_allclose(rows["h"], true_barrier(LANES, route[f], route[l_], X[f], X[l_], bf, bl), rtol=1e-12)
    h_dot = rows["h_dot0"] + rows["dh_da"] * V.kp * dr[1]
    assert abs(rows["dh_da"][0]) > 0.5  # the input enters: relative degree one
    np.testing.assert_allclose(h_dot, (hp - hm) / (2 * eps), rtol=1e-5, atol=1e-5)
    # the sampling bound: the row at v_f + dv never overestimates h_dot for admissible a_f
    for a_f in (-bf, -3.0, 0.0, V.max_accel):
        a_fix = a0.copy()
        a_fix[1] = a_f
        exact = lane_rows(LANES, route, X, f, l_, a_fix, a_l, bf, bl)
        bound = lane_rows(LANES, route, X, f, l_, a_fix, a_l, bf, bl, dv=0.3)
        assert bound["h_dot0"][0] <= exact["h_dot0"][0] + 1e-12
    # the controller's own a0 from a ControllerInput equals the model's
    ctrl = CBFSafetyFilter()
    ctrl.reset(CFG.replace(demand={"n_min": 2, "n_max": 2}))
    obs = ControllerInput(t=0.0, X=X, active=np.ones(2, bool), r_nominal=r_star, f_hat=f_hat,
                          detected=np.zeros(2, bool), route=route, pred=pred, plan=np.zeros((2, 1, 4)))
    np.testing.assert_allclose(ctrl.accelerations(obs, np.arange(2)), a0, atol=1e-12)


def test_barrier_invariance_under_full_braking():
    """The invariance argument of the docstring, numerically: from states with h >= 0 (random, a
    seeded draw), a leader braking at b_l and a follower braking at b_f (both to a standstill) keep
    h >= 0 at every instant; and a follower that does not brake with the leader braking loses h."""
    rng = np.random.default_rng(0)
    r = _route("N", "straight")
    bf, bl = 7.0, V.max_brake
    worst, lost = np.inf, 0
    t = np.linspace(0, 5, 2001)

    def motion(p, v, b, brake=True):
        if not brake:
            return p + v * t, np.full(len(t), v)
        ts = np.minimum(t, v / b)
        return p + v * ts - 0.5 * b * ts ** 2, v - b * ts

    def states(p, v):
        return np.stack([p, 0 * p, v, 0 * p], -1)

    for _ in range(200):
        vf, vl = rng.uniform(0, 14, 2)
        gap = LANES.gap[r, r] + max(vf ** 2 / (2 * bf) - vl ** 2 / (2 * bl), 0.0) + rng.uniform(0, 2)
        Xl = states(*motion(gap, vl, bl))
        worst = min(worst, float(true_barrier(LANES, r, r, states(*motion(0.0, vf, bf)), Xl, bf, bl).min()))
        coast = true_barrier(LANES, r, r, states(*motion(0.0, vf, bf, brake=False)), Xl, bf, bl)
        lost += bool(vf > 1.0 and coast.min() < 0)
    assert worst >= -1e-9
    assert lost > 50


def _crossing_obs(p_first: float, p_second: float, v_first: float):
    """Two crossing cars (N straight planned first at the crossing, W straight second)."""
    ns, ws = _route("N", "straight"), _route("W", "straight")
    route = np.array([ns, ws])
    X = np.array([[p_first, 0.0, v_first, 0.0], [p_second, 0.0, 10.0, 0.0]])
    plan = np.zeros((2, 1, 4))
    plan[0, 0] = (0.0, 0.0, 13.0, 0.0)   # reaches the crossing (~213 m) at ~16.4 s
    plan[1, 0] = (0.0, -30.0, 13.0, 0.0)  # 30 m later: ~18.7 s
    return ControllerInput(t=0.0, X=X, active=np.ones(2, bool), r_nominal=X[:, :2].copy(),
                           f_hat=np.zeros(2), detected=np.zeros(2, bool), route=route,
                           pred=np.array([-1, -1]), plan=plan)


def test_order_follows_the_plan_and_flips_for_a_stopped_leader():
    """Both near the box (within the b_max-based reach): the car reserved later follows; far
    apart: no row.  A planned leader stopped 60 m before the crossing while the other is 20 m
    from it: the order flips (counted); the stopped car, outside its reach, gets no row yet, and
    once it drives on towards the box it follows (the lock holds while engaged, no second flip)."""
    cfg = CFG.replace(demand={"n_min": 2, "n_max": 2})
    ctrl = CBFSafetyFilter()
    ctrl.reset(cfg)
    ns, ws = _route("N", "straight"), _route("W", "straight")
    ref_n, ref_w = LANES.ref[ns, ws], LANES.ref[ws, ns]
    f, l_ = ctrl.ordered_pairs(_crossing_obs(ref_n - 15.0, ref_w - 20.0, 10.0), np.arange(2))
    assert (f.tolist(), l_.tolist()) == ([1], [0]) and ctrl.log["flips"] == 0
    assert ctrl.locked_order()[0, 1] == 1
    ctrl.reset(cfg)
    f, l_ = ctrl.ordered_pairs(_crossing_obs(ref_n - 150.0, ref_w - 150.0, 10.0), np.arange(2))
    assert f.size == 0 and ctrl.locked_order()[0, 1] == 0
    ctrl.reset(cfg)
    f, l_ = ctrl.ordered_pairs(_crossing_obs(ref_n - 60.0, ref_w - 20.0, 0.0), np.arange(2))
    assert f.size == 0 and ctrl.locked_order()[0, 1] == 2 and ctrl.log["flips"] == 1
    f, l_ = ctrl.ordered_pairs(_crossing_obs(ref_n - 25.0, ref_w - 10.0, 10.0), np.arange(2))
    assert (f.tolist(), l_.tolist()) == ([0], [1]) and ctrl.log["flips"] == 1


def test_bounds_keep_the_command_in_the_plant_range():
    """With the limits on, every tuned vehicle's Delta r_p keeps a0 + k_p Delta r_p in [-b_max,
    a_max] (a car far behind its plan, whose a0 is large, included); with the limits off only the
    max_delta_r box applies."""
    cfg = CFG.replace(demand={"n_min": 2, "n_max": 2}, max_delta_r=1000.0)
    for limits in (True, False):
        c = cfg.replace(vehicle={"limits": limits})
        ctrl = CBFSafetyFilter()
        ctrl.reset(c)
        obs = _crossing_obs(LANES.ref[_route("N", "straight"), _route("W", "straight")] - 15.0, 20.0, 10.0)
        obs = ControllerInput(**{**obs.__dict__, "r_nominal": obs.X[:, :2] + np.array([[40.0, 0], [0.0, 0]])})
        out = ctrl.act(obs)
        a = ctrl.accelerations(obs, np.arange(2)) + V.kp * out[:, 0]
        assert ctrl.log["qp_solved"] == 1
        if limits:
            assert np.all(a <= V.max_accel + 1e-6) and np.all(a >= -V.max_brake - 1e-6)
        else:
            assert a[0] > V.max_accel  # unlimited: the nominal 40 m lead passes
    assert ctrl.b_f < V.max_brake


class CheckedFilter(CBFSafetyFilter):
    """Checks, after every solve, that the returned increments satisfy the QP's rows within OSQP's
    tolerance wherever the slack is zero, and the bounds (the plant's acceleration range included);
    records the imposed lane rows."""

    def reset(self, config, seed=None):
        super().reset(config, seed)
        self.checked = 0
        self.worst = 0.0
        self.rows_at: list = []

    def act(self, obs):
        out = super().act(obs)
        qp = self.last_problem
        if qp is not None and qp["x"] is not None and qp["status"] == 1:
            m, R = qp["m"], qp["R"]
            x = qp["x"].copy()
            slack = x[m:].copy()
            x[m:] = 0.0  # the rows evaluated without their slack
            Ax = qp["A"] @ x
            rows = slice(0, R + m)
            free = slack[:R + m] <= self.slack_tol
            viol = np.maximum(qp["l"][rows] - Ax[rows], 0.0)[free]
            # OSQP's stopping rule: |Ax - z| <= eps_abs + eps_rel max(|Ax|, |z|), on its scaled problem: the
            # unscaled residual may exceed it by the row scaling (measured: 1.23e-3 against 1.05e-3, seed 0 of
            # the stop case at 59.1 s), hence a factor 1.5
            tol = 1.5 * (1e-6 + 1e-6 * np.maximum(np.abs(Ax[rows]), np.abs(qp["l"][rows]))[free] + self.slack_tol)
            assert np.all(viol <= tol), (obs.t, viol.max())
            self.worst = max(self.worst, float(viol.max(initial=0.0)))
            assert np.all(np.abs(out[:, 0]) <= self.cfg.max_delta_r + 1e-9)
            if self.cfg.vehicle.limits:
                heard = np.flatnonzero(obs.active & np.isfinite(obs.age))
                a = self.accelerations(obs, heard) + self.cfg.vehicle.kp * out[heard, 0]
                reach = np.abs(a - self.accelerations(obs, heard)) < self.cfg.max_delta_r * self.cfg.vehicle.kp - 1e-6
                assert np.all((a <= self.a_max + 1e-4) & (a >= -self.b_max - 1e-4) | ~reach), (obs.t, a)
            self.checked += 1
            self.rows_at.append((obs.t, dict(self.last_rows)))
        return out


def _barrier_on_trajectory(traj, ctrl) -> float:
    """Smallest h = max(h_lane, h_zone) [m] (:func:`true_barrier`) of the rows imposed at each
    decision with h >= 0 there, on the true states at every physics step until the next decision
    (the follower driving, the leader driving or a wreck): forward invariance of h >= 0."""
    worst = np.inf
    t = traj.t
    for k, (t0, rows) in enumerate(ctrl.rows_at):
        t1 = ctrl.rows_at[k + 1][0] if k + 1 < len(ctrl.rows_at) else t0 + traj.config.decision_dt
        steps = np.flatnonzero((t >= t0 - 1e-9) & (t <= t1 + 1e-9))
        if len(rows["h"]) == 0 or len(steps) == 0:
            continue
        inside = rows["h"] >= 0.0
        f, l_ = rows["follower"][inside], rows["leader"][inside]
        on = traj.active[steps][:, f] & (traj.active[steps][:, l_] | rows["wreck"][inside])
        h = true_barrier(ctrl.lanes, rows["route_f"][inside], rows["route_l"][inside], traj.X[steps][:, f],
                         traj.X[steps][:, l_], ctrl.b_f, ctrl.b_l)
        if on.any():
            worst = min(worst, float(h[on].min()))
    return worst


def _accel_range(traj):
    """(min, max) [m/s^2] of the applied acceleration np.diff(p_dot)/dt over consecutive driving rows."""
    drive = traj.active[1:] & traj.active[:-1]
    a = (np.diff(traj.X[:, :, 2], axis=0) / traj.config.dt)[drive]
    return float(a.min()), float(a.max())


def _check_accel(traj):
    lo, hi = _accel_range(traj)
    v = traj.config.vehicle
    assert lo >= -v.max_brake - 1e-6 and hi <= v.max_accel + 1e-6, (lo, hi)
    return lo, hi


def _check_run(traj, ctrl, gap_tol=0.05, slack=0):
    s = summarize(traj)
    assert s["collisions"] == 0, s
    assert ctrl.checked == ctrl.log["qp_solved"]
    assert ctrl.log["failed"] <= 0.05 * ctrl.log["qp_solved"], ctrl.log
    assert ctrl.log["slack_active"] <= slack, ctrl.log
    assert ctrl.log["max_violation"] <= 1.5e-3  # OSQP's tolerance on its scaled problem (CheckedFilter)
    _check_accel(traj)
    gap = _barrier_on_trajectory(traj, ctrl)
    print("smallest barrier on the true states [m]:", gap, ctrl.log)
    assert gap >= -gap_tol
    return s


def test_fault_free_is_collision_free_and_keeps_the_barrier():
    """The fault-free preset (30 s) on the limited plant with room to brake (max_delta_r 1000 m):
    no collision, no slack, every solve within OSQP's tolerance and the plant's range, the applied
    acceleration within [-b_max, a_max], and h of every imposed row, on the true states at every
    physics step, above -0.05 m (the sampling error left after the docstring's bounds)."""
    cfg = CAVConfig.from_yaml("configs/fault_free.yaml").replace(horizon=30.0, max_delta_r=1000.0)
    assert cfg.vehicle.limits
    ctrl = CheckedFilter()
    traj = rollout(cfg, ctrl, seed=1)
    _check_run(traj, ctrl)
    assert ctrl.log["qp_solved"] > 200 and ctrl.log["lane_rows"] > 0


def test_reproduce_scenario_collision_free():
    """configs/reproduce.yaml (seed 688, 40 s, limited plant): the nominal controller crashes; the
    filter with max_delta_r 1000 m does not, without slack, and keeps the barrier."""
    cfg = CAVConfig.from_yaml("configs/reproduce.yaml").replace(horizon=40.0, max_delta_r=1000.0)
    assert summarize(rollout(cfg, None, seed=688))["collisions"] > 0
    ctrl = CheckedFilter()
    traj = rollout(cfg, ctrl, seed=688)
    _check_run(traj, ctrl)


@pytest.mark.parametrize("kind", ["stop", "bias"])
def test_large_faults_collision_free(kind):
    """configs/paper.yaml on the limited plant, 60 s, vehicle 1 hit at 5 s by a 'stop' (emergency
    stop at b_max, stays stopped) or a -4 m/s^2 bias, max_delta_r 1000 m, on the first five seeds
    0-4 (fixed before tuning): the nominal controller crashes on some of them, the filter on none,
    within the plant's range, with the barrier kept.  Measured: with 'stop', seeds 3 and 4 have a
    follower stopped with h a few cm below 0 behind the stopped car (the sampling error), whose row
    then takes slack at every decision while it stands (no admissible braking makes h_dot > 0):
    488-495 slack solves each (slack below 0.37 m/s; 0.81 m/s with the governor at M + tolerance),
    counted, no collision; the barrier on the
    true states dipped to -0.096 m (seed 3) and -0.056 m (seed 4) with the governor at M, and to
    -0.215 m with it at M + speed_tolerance (cars cruise up to 0.05 m/s faster): within the 0.25 m
    added to G, so the footprints do not touch.  The bounds below (600 solves, 0.25 m: the margin in
    G) are those measurements, not hidden."""
    fault = {"vehicle": 1, "onset": 5.0, "kind": kind, "magnitude": -4.0}
    cfg = CAVConfig.from_yaml("configs/paper.yaml").replace(horizon=60.0, max_delta_r=1000.0, faults=[fault])
    nominal = [summarize(rollout(cfg, None, seed=s))["collisions"] for s in range(5)]
    assert sum(nominal) > 0
    for seed in range(5):
        ctrl = CheckedFilter()
        _check_run(rollout(cfg, ctrl, seed=seed), ctrl, slack=600 if kind == "stop" else 0,
                   gap_tol=0.25 if kind == "stop" else 0.05)
        assert ctrl.log["max_slack"] < 1.0 or ctrl.log["slack_active"] == 0, ctrl.log  # measured 0.81 m/s


def test_stop_fault_long_horizon_collisions_measured():
    """configs/paper.yaml, the full 100 s, vehicle 3 stopped at 10 s, max_delta_r 1000 m, seeds 0-4,
    limited plant.  Measured: no collision before the set-point authority is exhausted (t > 85 s:
    cars held behind the stopped car while r* runs on at up to M need Delta r below -1000 m after
    about 75 s, the box is hit, ``bound_clipped`` counts it, and they drive on into the stopped
    car); then 4, 3, 7, 6, 5 vehicles collide on seeds 0-4.  The nominal controller collides earlier.
    This asserts those measured counts and that every collision follows the first clipped bound, and
    that the applied acceleration stays within [-b_max, a_max]."""
    fault = {"vehicle": 3, "onset": 10.0, "kind": "stop"}
    cfg = CAVConfig.from_yaml("configs/paper.yaml").replace(max_delta_r=1000.0, faults=[fault])
    counts = []
    for seed in range(5):
        ctrl = CBFSafetyFilter()
        clipped_at = []

        class Watch(CBFSafetyFilter):
            def act(self, obs, _c=clipped_at):
                before = self.log["bound_clipped"]
                out = super().act(obs)
                if self.log["bound_clipped"] > before and not _c:
                    _c.append(obs.t)
                return out

        ctrl = Watch()
        traj = rollout(cfg, ctrl, seed=seed)
        _check_accel(traj)
        crashed = [float(traj.t[np.flatnonzero(traj.status[:, i] == 3)[0]]) for i in range(traj.status.shape[1])
                   if (traj.status[:, i] == 3).any()]
        counts.append(len(crashed))
        if crashed:
            assert clipped_at and min(crashed) > clipped_at[0] > 80.0, (seed, crashed, clipped_at)
    assert counts == [4, 3, 7, 6, 5]


def test_default_authority_degrades_to_slack():
    """With the default max_delta_r = 30 m the filter still runs on the reproduction scenario
    (every solve checked, none failed); rows it cannot meet within the bound take slack, counted;
    the collisions that follow are reported by the recording (measured: 2), not hidden."""
    cfg = CAVConfig.from_yaml("configs/reproduce.yaml").replace(horizon=30.0)
    ctrl = CheckedFilter()
    traj = rollout(cfg, ctrl, seed=688)
    log = ctrl.log
    assert ctrl.checked == log["qp_solved"] > 200 and log["failed"] == 0
    assert log["slack_active"] >= max(log["pair_slack_active"], log["speed_slack_active"])
    assert log["slack_active"] > 0 and log["max_slack"] > ctrl.slack_tol
    assert summarize(traj)["collisions"] == 2
    _check_accel(traj)


def test_faulty_paper_scenario_counts_and_rows():
    """The paper's example with its small fault (30 s): every solve satisfies its rows, the log
    counts add up (one QP per decision step with a tuned vehicle), no solver failure."""
    cfg = CAVConfig.from_yaml("configs/paper.yaml").replace(horizon=30.0)
    ctrl = CheckedFilter()
    traj = rollout(cfg, ctrl, seed=0)
    log = ctrl.log
    n_dec = int(round(traj.t[-1] / cfg.decision_dt))
    assert log["qp_solved"] + log["failed"] <= n_dec
    assert log["qp_solved"] + log["failed"] >= n_dec - 5  # steps without tuned vehicles at the end
    assert log["slack_active"] <= log["qp_solved"]
    assert log["slack_active"] >= max(log["pair_slack_active"], log["speed_slack_active"])
    assert log["failed"] == 0 and log["setups"] >= 1 and log["solve_time_s"] > 0.0
    assert ctrl.checked == log["qp_solved"]
    _check_accel(traj)


def test_filters_a_given_nominal_controller_and_passes_zero_when_safe():
    """Alone on the road no pair is constrained: the filter returns the nominal increments it filters
    (FixedTheta: 0 without a fault), up to the speed row, which acts by < 1 mm as the car settles at M."""
    from cavftc.controllers.baselines import FixedTheta

    cfg = CAVConfig.from_yaml("configs/fault_free.yaml").replace(horizon=5.0, demand={"n_min": 1, "n_max": 1})
    ctrl = CBFSafetyFilter(nominal=FixedTheta(0.3))
    assert ctrl.name == "cbf_qp+fixed_theta"
    traj = rollout(cfg, ctrl, seed=0)
    assert np.abs(traj.r - traj.r_nominal).max() < 1e-3
    assert ctrl.log["qp_solved"] == 50 and ctrl.log["slack_active"] == 0 and ctrl.log["lane_rows"] == 0
    plain = CBFSafetyFilter()
    assert plain.name == "cbf_qp"


@pytest.mark.parametrize("kwargs, match", [
    ({"alpha": 0.0}, "alpha"), ({"alpha": -1.0}, "alpha"), ({"k_speed": float("nan")}, "k_speed"),
    ({"leader_brake": 1}, "leader_brake"), ({"margin": -0.1}, "margin"),
    ({"n_circles": 0}, "n_circles"), ({"n_circles": 2.5}, "n_circles"), ({"lookahead": 0}, "lookahead"),
    ({"slack_weight": 0}, "slack_weight"), ({"slack_linear": -1}, "slack_linear"),
    ({"slack_tol": True}, "slack_tol"), ({"tune_faulty": 1}, "tune_faulty"), ({"nominal": object()}, "nominal"),
])
def test_bad_arguments_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CBFSafetyFilter(**kwargs)


def test_act_before_reset():
    with pytest.raises(RuntimeError, match="reset"):
        CBFSafetyFilter().act(None)


def _stop_behind(seed: int) -> tuple[CAVConfig, int]:
    """``configs/eval/compare.yaml``'s ``stop`` row (vehicle 2 stops at 5 s), 14 s of it."""
    return CAVConfig().replace(horizon=14.0, max_delta_r=1000.0,
                               faults=[{"vehicle": 2, "onset": 5.0, "kind": "stop"}]), seed


def test_the_separable_fallback_is_the_qps_minimiser():
    """solve_separable (the fallback when OSQP fails) gives OSQP's solution on every QP OSQP solved."""
    import osqp

    pairs = []

    class Recording(CBFSafetyFilter):
        def act(self, obs):
            out = super().act(obs)
            last = self.last_problem
            if last is not None and last["status"] == osqp.SolverStatus.OSQP_SOLVED and last["R"]:
                pairs.append((last["x"][:last["m"]], self.solve_separable(last["qp"])))
            return out

    rollout(*_stop_behind(7)[:1], Recording(), 7)
    assert len(pairs) > 50
    for x, y in pairs:
        np.testing.assert_allclose(y, x, atol=1e-2 * max(1.0, np.abs(x).max()))


def test_a_failed_solve_still_brakes_for_a_stopped_leader():
    """On this seed OSQP stops at its iteration limit 14 times while a follower closes on a car
    stopped behind the wreck; holding the last increment then ran it into that car (2 crashed);
    the exact fallback brakes it."""
    cfg, seed = _stop_behind(419503264)
    ctrl = CBFSafetyFilter()
    tr = rollout(cfg, ctrl, seed)
    assert ctrl.log["failed"] > 0
    assert summarize(tr)["collisions"] == 0
