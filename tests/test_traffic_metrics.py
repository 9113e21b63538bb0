"""Tests of the traffic metrics of cavenv.metrics (throughput, delay, stops, time to collision):
known answers on synthetic trajectories built by hand on the real geometry, oracles (plain
loops) for the vectorised kernels, and sanity on short real rollouts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cavenv import Trajectory, rollout, summarize
from cavenv.config import CAVConfig
from cavenv.geometry import C_LBOX, C_LIN, C_LOUT, C_LTOT, C_R, Intersection
from cavenv.metrics import (
    count_stops,
    entry_points,
    free_flow_time,
    min_time_to_collision,
    pair_time_to_collision,
    traffic_metrics,
    world_velocity,
)
from cavenv.schedule import box_speed, build_scenario
from cavenv.status import CRASHED, DRIVING, EXITED, WAITING

SETTINGS = settings(max_examples=60, deadline=None, database=None)
SHORT = {"intersection": {"approach_length": 50.0, "exit_length": 10.0}}
CFG = CAVConfig.from_dict({**SHORT, "demand": {"n_min": 4, "n_max": 4}, "horizon": 20.0, "delta": 2.0})
INTER = Intersection(CFG.intersection)
M, DT = CFG.speed_limit, CFG.dt
STRAIGHT = INTER.route_index("S", "straight")
L = float(INTER.table[STRAIGHT, C_LTOT])  # 83 m


def synthetic(p: np.ndarray, v: np.ndarray, status: np.ndarray, initial: np.ndarray | None = None,
              route: np.ndarray | None = None, present: np.ndarray | None = None, cfg: CAVConfig = CFG,
              arrival: np.ndarray | None = None) -> Trajectory:
    """A Trajectory of (T, N) route positions p [m], speeds v [m/s] and statuses, laid out as
    rollout records it: r*_p is nonzero in a row a vehicle drove in (status DRIVING the row
    before, or in row 0 for the ``initial`` vehicles, on the road from t = 0).  ``arrival`` [s]
    at the map edge; None: each vehicle arrived as it entered (no insertion wait; an ``initial``
    one p_0 / M before t = 0), one that never drove at t = 0."""
    T, N = p.shape
    route = np.full(N, STRAIGHT) if route is None else route
    initial = np.ones(N, bool) if initial is None else initial
    X = np.stack([p, np.zeros_like(p), v, np.zeros_like(p)], axis=-1)
    pose = Intersection(cfg.intersection).poses(np.broadcast_to(route, (T, N)), p)
    pose[status == WAITING] = 0.0
    drove = np.zeros((T, N), bool)
    if T:
        drove[0] = initial & (status[0] != WAITING)
    drove[1:] = status[:-1] == DRIVING
    r_nom = np.zeros((T, N, 2))
    r_nom[..., 0] = np.where(drove, p + 1.0, 0.0)
    zeros = np.zeros((T, N))
    if arrival is None:
        on = status != WAITING
        first = np.argmax(on, axis=0) if T else np.zeros(N, dtype=int)
        cols = np.arange(N)
        p0 = p[first, cols] - np.where(initial, v[first, cols] * cfg.dt, 0.0) if T else np.zeros(N)
        t0 = np.where(initial, 0.0, (first + 1) * cfg.dt)
        arrival = np.where(on.any(axis=0) if T else False, t0 - p0 / cfg.speed_limit, 0.0)
    return Trajectory(t=(np.arange(T) + 1) * cfg.dt, X=X, r=r_nom.copy(), r_nominal=r_nom, f=zeros, f_hat=zeros,
                      limit=np.zeros((T, N), dtype=np.int8),
                      xy=pose[..., :2], heading=pose[..., 2], active=status == DRIVING, status=status.astype(np.int8),
                      nearest=np.full((T, N), np.inf), power=zeros, detected_at=np.full(N, np.inf),
                      route=np.asarray(route), present=np.ones(N, bool) if present is None else present,
                      arrival=np.asarray(arrival, dtype=float), config_json=json.dumps(cfg.to_dict()), seed=0,
                      controller="synthetic")


def drive(v: np.ndarray, p0: float = 0.0, start_row: int = 0, initial: bool = True, length: float = L):
    """(p, status) columns of one vehicle with speed profile ``v`` (T,) [m/s], placed at p0 at
    the end of step ``start_row`` (or, ``initial``, on the road from t = 0 and driving in row 0),
    exiting when p passes ``length``; p integrates v by the trapezoidal rule."""
    T = v.shape[0]
    p = np.zeros(T)
    status = np.full(T, WAITING)
    pos, prev_v = p0, v[start_row]
    for k in range(start_row, T):
        if k > start_row or initial:
            pos += 0.5 * (prev_v + v[k]) * DT
        prev_v = v[k]
        p[k] = pos
        status[k] = DRIVING
        if pos >= length:
            status[k:] = EXITED
            p[k:] = pos
            break
    return p, status


def test_constant_speed_vehicle_has_no_delay_and_no_stop():
    T = 1000
    v = np.full(T, M)
    p, s = drive(v)
    m = traffic_metrics(synthetic(p[:, None], v[:, None], s[:, None]))
    assert m["completed"] == m["entered"] == m["vehicles"] == 1 and m["crashed"] == m["unfinished"] == 0
    assert m["delay_s_per_veh"] == pytest.approx(0.0, abs=1e-9)
    assert m["stops_per_veh"] == 0 and m["stopped_s_per_veh"] == 0.0
    assert m["throughput_window_s"] == pytest.approx(T * DT)
    assert m["throughput_veh_per_min"] == pytest.approx(60.0 / (T * DT))
    assert m["ttc_min_s"] == math.inf  # alone


def test_late_entrant_and_queued_batch_vehicle_have_no_delay_at_constant_speed():
    T = 1500
    v = np.full(T, M)
    late_p, late_s = drive(v, start_row=300, initial=False)  # placed at the end of step 300, at p = 0
    queued_p, queued_s = drive(v, p0=20.0)  # on the road from t = 0, 20 m down the approach
    p, s = np.stack([late_p, queued_p], 1), np.stack([late_s, queued_s], 1)
    route = np.array([STRAIGHT, INTER.route_index("N", "straight")])  # opposite directions: never closing
    m = traffic_metrics(synthetic(p, np.stack([v, v], 1), s, initial=np.array([False, True]), route=route))
    assert m["completed"] == 2
    assert m["delay_s_per_veh"] == pytest.approx(0.0, abs=1e-9) and m["delay_max_s"] == pytest.approx(0.0, abs=1e-9)
    assert m["ttc_min_s"] == math.inf


def test_half_speed_vehicles_are_delayed_by_the_free_flow_time():
    T = 1900
    v = np.full(T, M / 2)
    first_p, first_s = drive(v)  # on the road from t = 0
    late_p, late_s = drive(v, start_row=200, initial=False)  # placed at the end of step 200
    for p, s, initial in ((first_p, first_s, True), (late_p, late_s, False)):
        assert s[-1] == EXITED
        m = traffic_metrics(synthetic(p[:, None], v[:, None], s[:, None], initial=np.array([initial])))
        assert m["delay_s_per_veh"] == pytest.approx(L / M, rel=1e-9)  # 2 L / M - L / M


def test_waiting_to_enter_is_control_delay_and_backlog():
    """Arrives at 1 s, enters at 3 s (end of step 300), then free flow: 2 s of delay, all of it
    insertion wait, and one vehicle off the map for 2 of the 10 s recorded."""
    T = 1000
    v = np.full(T, M)
    p, s = drive(v, start_row=299, initial=False)
    m = traffic_metrics(synthetic(p[:, None], v[:, None], s[:, None], initial=np.array([False]),
                                  arrival=np.array([1.0])))
    assert m["delay_s_per_veh"] == pytest.approx(2.0, abs=1e-9)
    assert m["insertion_wait_s_per_veh"] == pytest.approx(2.0, abs=1e-9)
    assert m["backlog_veh"] == pytest.approx(2.0 / (T * DT)) and m["queue_veh"] == pytest.approx(m["backlog_veh"])
    assert (m["delay_vehicles"], m["delay_unfinished"]) == (1, 0)


LEFT = INTER.route_index("S", "left")


def test_free_flow_runs_each_part_of_a_route_at_its_own_speed_limit():
    row = INTER.table[LEFT]
    l_in, l_box, l_tot = row[C_LIN], row[C_LBOX], row[C_LTOT]
    vbox = box_speed(CFG, row[C_R])
    assert vbox < M  # a left turn is planned below M
    assert free_flow_time(CFG, INTER, LEFT, 10.0) == pytest.approx(10.0 / M)
    assert free_flow_time(CFG, INTER, LEFT, l_in + 0.5 * l_box) == pytest.approx(l_in / M + 0.5 * l_box / vbox)
    assert free_flow_time(CFG, INTER, LEFT, l_tot) == pytest.approx((l_in + row[C_LOUT]) / M + l_box / vbox)
    assert free_flow_time(CFG, INTER, STRAIGHT, L) == pytest.approx(L / M)  # a straight route at M throughout
    np.testing.assert_allclose(free_flow_time(CFG, INTER, np.array([LEFT, STRAIGHT]), np.array([5.0, 5.0])),
                               [5.0 / M, 5.0 / M])


def test_a_turn_at_its_box_speed_is_not_delayed_and_one_slower_is():
    row = INTER.table[LEFT]
    l_in, l_box, l_tot = row[C_LIN], row[C_LBOX], row[C_LTOT]
    vbox = box_speed(CFG, row[C_R])
    T = 2000
    # speed by position: M, the box speed in the box, M again (instant changes); integrated on the grid
    p, v, s = np.zeros(T), np.zeros(T), np.full(T, DRIVING)
    pos = 0.0
    for k in range(T):
        speed = vbox if l_in <= pos < l_in + l_box else M
        pos += speed * DT
        p[k], v[k] = pos, speed
        if pos >= l_tot:
            s[k:], p[k:] = EXITED, pos
            break
    m = traffic_metrics(synthetic(p[:, None], v[:, None], s[:, None], route=np.array([LEFT])))
    assert abs(m["delay_s_per_veh"]) < 2 * DT  # the grid's rounding at the two speed changes only
    slow = np.full(T, vbox)
    p, s = drive(slow, length=l_tot)
    m = traffic_metrics(synthetic(p[:, None], slow[:, None], s[:, None], route=np.array([LEFT])))
    assert m["delay_s_per_veh"] == pytest.approx((l_in + row[C_LOUT]) * (1 / vbox - 1 / M), abs=2 * DT)


def test_warmup_leaves_earlier_arrivals_and_exits_out():
    cfg = CAVConfig.from_dict({**CFG.to_dict(), "warmup": 4.0})
    T = 1500
    v = np.full(T, M)
    early_p, early_s = drive(v)  # arrives at 0 s, exits at 6.2 s
    slow = np.full(T, M / 2)
    late_p, late_s = drive(slow, start_row=499, initial=False)  # arrives and enters at 5 s, exits at 17.4 s?
    p, s = np.stack([early_p, late_p], 1), np.stack([early_s, late_s], 1)
    route = np.array([STRAIGHT, INTER.route_index("N", "straight")])
    m = traffic_metrics(synthetic(p, np.stack([v, slow], 1), s, initial=np.array([True, False]), route=route,
                                  cfg=cfg))
    assert late_s[-1] == DRIVING  # still on the road at 15 s: 10 s driven at M/2, 5 s lost so far
    assert (m["delay_vehicles"], m["delay_unfinished"]) == (1, 1)
    assert m["delay_s_per_veh"] == pytest.approx(5.0, abs=1e-9)
    assert m["throughput_window_s"] == pytest.approx(T * DT - 4.0)
    assert m["throughput_veh_per_min"] == pytest.approx(60.0 / (T * DT - 4.0))  # the early car left at 6.2 s


def test_a_vehicle_the_schedule_could_not_fit_waits_until_the_horizon():
    T = 700  # the recording ends at 7 s, before the 20 s horizon (the other car left at 6.2 s)
    v = np.full(T, M)
    p, s = drive(v)
    wait_p, wait_s = np.zeros(T), np.full(T, WAITING)
    m = traffic_metrics(synthetic(np.stack([p, wait_p], 1), np.stack([v, np.zeros(T)], 1), np.stack([s, wait_s], 1),
                                  present=np.array([True, False]), arrival=np.array([0.0, 3.0])))
    assert (m["vehicles"], m["unscheduled"], m["delay_unfinished"]) == (1, 1, 1)
    assert m["delay_s_per_veh"] == pytest.approx((0.0 + (CFG.horizon - 3.0)) / 2, abs=1e-9)


def test_a_car_standing_on_its_approach_is_in_the_queue_not_the_backlog():
    T = 300
    p, v = np.full((T, 1), 20.0), np.zeros((T, 1))
    m = traffic_metrics(synthetic(p, v, np.full((T, 1), DRIVING)))
    assert m["backlog_veh"] == 0.0 and m["queue_veh"] == pytest.approx(1.0)


def stop_twice_profile() -> np.ndarray:
    """M, brake to 0, stand 1 s, crawl around 0.1 m/s for 2 s, go to M, brake to 0 again,
    stand 0.5 s, go to M: two stops (the crawl is part of the first)."""
    ramp = np.linspace(M, 0.0, 200)
    crawl = np.tile([0.05, 0.15, 0.3, 0.08], 50)  # crosses 0.1 m/s 100 times, never above 1 m/s
    return np.concatenate([np.full(100, M), ramp, np.zeros(100), crawl, ramp[::-1], np.full(50, M), ramp,
                           np.zeros(50), ramp[::-1], np.full(1500, M)])


def test_count_stops_known_answers():
    v = stop_twice_profile()
    act = np.ones(v.shape, bool)
    assert count_stops(v[:, None], act[:, None])[0] == 2
    assert count_stops(v[:, None], act[:, None], stop_speed=0.1, go_speed=0.1)[0] > 40  # no hysteresis: every dip
    assert count_stops(np.zeros((5, 1)), np.ones((5, 1), bool))[0] == 1  # stopped from its first row
    assert count_stops(np.full((5, 1), 3.0), np.ones((5, 1), bool))[0] == 0
    # a stop interrupted by leaving the road (a wreck, an exit) and a stopped but waiting slot
    v = np.array([5.0, 0.0, 0.0, 0.0, 0.0])
    assert count_stops(v[:, None], np.array([True, True, False, False, False])[:, None])[0] == 1
    assert count_stops(np.zeros((3, 1)), np.zeros((3, 1), bool))[0] == 0


def naive_stops(v: np.ndarray, active: np.ndarray, lo: float, hi: float) -> int:
    stopped, count = False, 0
    for vk, ak in zip(v, active, strict=True):
        if not ak or vk > hi:
            stopped = False
        elif vk <= lo:
            count += not stopped
            stopped = True
    return count


@SETTINGS
@given(st.lists(st.tuples(st.sampled_from([0.0, 0.05, 0.1, 0.5, 1.0, 1.5, 10.0]), st.booleans()), min_size=1,
                max_size=60), st.sampled_from([(0.1, 1.0), (0.1, 0.1), (0.5, 1.5)]))
def test_count_stops_equals_a_plain_latch(rows, thresholds):
    v = np.array([r[0] for r in rows])
    act = np.array([r[1] for r in rows])
    lo, hi = thresholds
    got = count_stops(np.stack([v, v[::-1]], 1), np.stack([act, act[::-1]], 1), lo, hi)
    assert got.tolist() == [naive_stops(v, act, lo, hi), naive_stops(v[::-1], act[::-1], lo, hi)]
    assert got[0] <= count_stops(v[:, None], act[:, None], lo, lo)[0]  # hysteresis only merges stops


def test_stops_and_stopped_time_through_traffic_metrics():
    v = stop_twice_profile()
    p, s = drive(v)
    assert s[-1] == EXITED
    m = traffic_metrics(synthetic(p[:, None], v[:, None], s[:, None]))
    assert m["stops_per_veh"] == 2
    standing = np.sum((v <= 0.1) & (s == DRIVING))
    assert m["stopped_s_per_veh"] == pytest.approx(standing * DT)
    assert m["delay_s_per_veh"] > 3.0


def test_pair_time_to_collision_known_answers():
    # 10 m apart, closing at 2 m/s along the line between them, delta = 2 m: (10 - 2) / 2 = 4 s
    assert pair_time_to_collision([10.0, 0.0], [-2.0, 0.0], 2.0) == pytest.approx(4.0)
    assert pair_time_to_collision([0.0, -10.0], [0.0, 2.0], 2.0) == pytest.approx(4.0)
    assert pair_time_to_collision([10.0, 0.0], [2.0, 0.0], 2.0) == math.inf  # opening
    assert pair_time_to_collision([10.0, 0.0], [0.0, 0.0], 2.0) == math.inf  # same velocity
    assert pair_time_to_collision([10.0, 5.0], [-2.0, 0.0], 2.0) == math.inf  # passes 5 m wide
    assert pair_time_to_collision([10.0, 1.0], [-2.0, 0.0], 2.0) == pytest.approx((10.0 - math.sqrt(3.0)) / 2.0)
    assert pair_time_to_collision([1.0, 0.0], [-1.0, 0.0], 2.0) == 0.0  # within delta and closing
    assert pair_time_to_collision([1.0, 0.0], [1.0, 0.0], 2.0) == math.inf  # within delta, separating
    # crossing: A at (-10, 0) heading east, B at (0, -10) heading north, 1 m/s each: head for the
    # same point, closing at sqrt(2) m/s from 10 sqrt(2) m
    assert pair_time_to_collision([10.0, -10.0], [-1.0, 1.0], 2.0) == pytest.approx(10.0 - math.sqrt(2.0))
    # B 10 m further back: it reaches the crossing point 10 s later, closest approach 7.07 m
    assert pair_time_to_collision([10.0, -20.0], [-1.0, 1.0], 2.0) == math.inf
    out = pair_time_to_collision(np.array([[10.0, 0.0], [10.0, 0.0]]), np.array([[-2.0, 0.0], [-5.0, 0.0]]), 2.0)
    np.testing.assert_allclose(out, [4.0, 1.6])


finite = st.integers(-50_000, 50_000).map(lambda mm: mm / 1000.0)  # [m] or [m/s], mm resolution: no underflow


@SETTINGS
@given(finite, finite, finite, finite, st.floats(0.5, 5.0))
def test_pair_time_to_collision_is_the_first_time_the_distance_reaches_delta(x, y, vx, vy, delta):
    tau = float(pair_time_to_collision([x, y], [vx, vy], delta))
    a, b, d2 = vx * vx + vy * vy, x * vx + y * vy, x * x + y * y
    if tau == math.inf:  # not closing, or the closest approach ahead stays at delta or more
        ahead = max(0.0, -b / a) if a > 0 else 0.0
        assert b >= 0.0 or math.hypot(x + vx * ahead, y + vy * ahead) >= delta * (1 - 1e-9)
    elif tau == 0.0:
        assert d2 <= delta * delta and b < 0.0
    else:
        assert math.hypot(x + vx * tau, y + vy * tau) == pytest.approx(delta, rel=1e-6, abs=1e-9)
        for s in np.linspace(0.0, tau, 20)[:-1]:
            assert math.hypot(x + vx * s, y + vy * s) > delta * (1 - 1e-9)


def naive_min_ttc(xy, vel, status, delta):
    T, N, _ = xy.shape
    out = np.full(T, np.inf)
    for k in range(T):
        for i in range(N):
            for j in range(i + 1, N):
                si, sj = status[k, i], status[k, j]
                if si not in (DRIVING, CRASHED) or sj not in (DRIVING, CRASHED) or DRIVING not in (si, sj):
                    continue
                vi = vel[k, i] if si == DRIVING else np.zeros(2)
                vj = vel[k, j] if sj == DRIVING else np.zeros(2)
                dx, dv = xy[k, j] - xy[k, i], vj - vi
                taus = [tau for tau in np.roots([dv @ dv, 2 * dx @ dv, dx @ dx - delta * delta])
                        if abs(tau.imag) < 1e-12 and tau.real >= 0.0] if dv @ dv > 0 else []
                if dx @ dx <= delta * delta:
                    tau = 0.0 if dx @ dv < 0 else np.inf
                elif dx @ dv < 0 and taus:
                    tau = min(t.real for t in taus)
                else:
                    tau = np.inf
                out[k] = min(out[k], tau)
    return out


def test_min_time_to_collision_equals_a_pair_loop():
    rng = np.random.default_rng(7)
    T, N = 40, 7
    xy, vel = rng.uniform(-20, 20, (T, N, 2)), rng.normal(0, 5, (T, N, 2))
    status = rng.choice([WAITING, DRIVING, DRIVING, CRASHED, EXITED], (T, N))
    got = min_time_to_collision(xy, vel, status, 1.8)
    np.testing.assert_allclose(got, naive_min_ttc(xy, vel, status, 1.8), rtol=1e-7)
    assert np.isfinite(got).any() and np.isinf(got).any()


def test_min_time_to_collision_blocks_give_the_same_answer(monkeypatch):
    import cavenv.metrics as metrics

    rng = np.random.default_rng(8)
    xy, vel = rng.uniform(-30, 30, (300, 12, 2)), rng.normal(0, 5, (300, 12, 2))
    status = np.where(rng.random((300, 12)) < 0.8, DRIVING, CRASHED)
    whole = min_time_to_collision(xy, vel, status, 1.8)
    monkeypatch.setattr(metrics, "TTC_CHUNK_PAIR_STEPS", 50)  # one row per block
    np.testing.assert_array_equal(metrics.min_time_to_collision(xy, vel, status, 1.8), whole)


def test_follower_closing_on_its_leader_and_a_wreck():
    T = 50
    lead_v = np.full(T, 10.0)
    foll_v = np.full(T, 10.0)
    foll_v[0] = 12.0  # closing at 2 m/s from 10 m in the first row only
    lead_p = 30.0 + 10.0 * DT * np.arange(1, T + 1)
    foll_p = lead_p - 10.0
    foll_p[1:] += 2.0 * DT  # the follower gained 2 m/s x dt in row 0
    p = np.stack([lead_p, foll_p], 1)
    status = np.full((T, 2), DRIVING)
    m = traffic_metrics(synthetic(p, np.stack([lead_v, foll_v], 1), status))
    assert m["ttc_min_s"] == pytest.approx(4.0)  # delta = 2 m
    assert traffic_metrics(synthetic(p, np.stack([lead_v, foll_v], 1), status), ttc_distance=4.0)["ttc_min_s"] == \
        pytest.approx(3.0)
    # the leader is a wreck (its recorded speed does not count): the follower closes at 12 m/s then 10 m/s
    status[:, 0] = CRASHED
    wreck = synthetic(p, np.stack([lead_v, foll_v], 1), status)
    gap = wreck.X[:, 0, 0] - wreck.X[:, 1, 0]
    assert traffic_metrics(wreck)["ttc_min_s"] == pytest.approx(np.min((gap - 2.0) / foll_v))


def test_vehicle_counts_throughput_and_the_delay_so_far_of_unfinished_vehicles():
    T = 800
    done_p, done_s = drive(np.full(T, M))  # completes (83 m at M: 6.2 s)
    slow_v = np.full(T, M / 2)
    slow_p, slow_s = drive(slow_v)  # still on the road at t = 8 s
    crash_p, crash_s = drive(np.full(T, M), start_row=100, initial=False)
    crash_s[300:] = CRASHED
    crash_p[300:] = crash_p[299]
    wait_p, wait_s = np.zeros(T), np.full(T, WAITING)  # never enters
    p = np.stack([done_p, slow_p, crash_p, wait_p], 1)
    v = np.stack([np.full(T, M), slow_v, np.where(crash_s == DRIVING, M, 0.0), np.zeros(T)], 1)
    s = np.stack([done_s, slow_s, crash_s, wait_s], 1)
    route = np.array([STRAIGHT, INTER.route_index("N", "straight"), INTER.route_index("E", "straight"), STRAIGHT])
    traj = synthetic(p, v, s, initial=np.array([True, True, False, False]), route=route)
    m = traffic_metrics(traj)
    assert (m["vehicles"], m["entered"], m["completed"], m["crashed"], m["unfinished"], m["never_entered"]) == \
        (4, 3, 1, 1, 1, 1)
    assert m["throughput_veh_per_min"] == pytest.approx(1 / (T * DT) * 60)
    # averaged: the finished car (0), the slow one so far (half of its 8 s lost), the one waiting to
    # enter since t = 0 (all 8 s); the wreck is left out
    assert (m["delay_vehicles"], m["delay_unfinished"]) == (3, 2)
    assert m["delay_s_per_veh"] == pytest.approx((0.0 + T * DT / 2 + T * DT) / 3, rel=1e-9)
    assert m["delay_max_s"] == pytest.approx(T * DT)
    assert m["insertion_wait_s_per_veh"] == pytest.approx(T * DT / 3, abs=1e-9)
    assert m["backlog_veh"] == pytest.approx(1.0) and m["queue_veh"] == pytest.approx(1.0)
    assert m["stops_per_veh"] == 0.0  # the wreck stands still but no longer drives
    s_sum = summarize(traj)
    assert (s_sum["exited"], s_sum["collisions"], s_sum["vehicles"]) == (m["completed"], m["crashed"], m["vehicles"])


def test_empty_trajectory_gives_nan_rates():
    traj = synthetic(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2), dtype=int))
    m = traffic_metrics(traj)
    assert math.isnan(m["throughput_veh_per_min"]) and math.isnan(m["delay_s_per_veh"])
    assert math.isnan(m["stops_per_veh"]) and m["ttc_min_s"] == math.inf and m["entered"] == 0


def test_world_velocity_follows_the_heading():
    X = np.array([[0.0, 0.0, 3.0, 1.0]])
    np.testing.assert_allclose(world_velocity(X, np.array([0.0])), [[3.0, 1.0]])
    np.testing.assert_allclose(world_velocity(X, np.array([np.pi / 2])), [[-1.0, 3.0]], atol=1e-12)


def test_bad_input_is_refused():
    v, act = np.ones((3, 2)), np.ones((3, 2), bool)
    with pytest.raises(ValueError, match="stop_speed, go_speed"):
        count_stops(v, act, stop_speed=0.0)
    with pytest.raises(ValueError, match="stop_speed, go_speed"):
        count_stops(v, act, stop_speed=1.0, go_speed=0.5)
    with pytest.raises(ValueError, match="speed: shape"):
        count_stops(v, act[:, :1])
    with pytest.raises(ValueError, match="ttc_distance"):
        min_time_to_collision(np.zeros((3, 2, 2)), np.zeros((3, 2, 2)), np.ones((3, 2)), 0.0)
    with pytest.raises(ValueError, match="xy, velocity"):
        min_time_to_collision(np.zeros((3, 2, 2)), np.zeros((3, 3, 2)), np.ones((3, 2)), 1.8)
    with pytest.raises(ValueError, match="dx, dv"):
        pair_time_to_collision([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], 1.8)
    T = 10
    p, s = drive(np.full(T, M))
    traj = synthetic(p[:, None], np.full((T, 1), M), s[:, None])
    with pytest.raises(ValueError, match="ttc_distance"):
        traffic_metrics(traj, ttc_distance=-1.0)
    with pytest.raises(ValueError, match="stop_speed"):
        traffic_metrics(traj, stop_speed=2.0, go_speed=1.0)


# ------------------------------------------------------------------------------------- real rollouts
POISSON = CAVConfig.from_dict({**SHORT, "demand": {"mode": "poisson", "rate": 0.2, "n_min": 1, "n_max": 12},
                               "horizon": 40.0})


@pytest.mark.parametrize("seed", [3, 11])
def test_real_rollout_is_sane(seed):
    traj = rollout(POISSON, None, seed=seed)
    m, s = traffic_metrics(traj), summarize(traj)
    assert m["completed"] == s["exited"] and m["crashed"] == s["collisions"] and m["vehicles"] == s["vehicles"]
    assert m["entered"] + m["never_entered"] == m["vehicles"]
    assert m["completed"] + m["crashed"] + m["unfinished"] == m["entered"]
    assert m["throughput_window_s"] == pytest.approx(s["duration_s"])
    # throughput cannot exceed what was there to serve over the window
    assert 0 < m["throughput_veh_per_min"] <= m["vehicles"] / m["throughput_window_s"] * 60 + 1e-9
    # the nominal plan never exceeds M, so no vehicle beats free flow (beyond tracking rounding)
    assert m["delay_s_per_veh"] >= -1e-3 and m["delay_max_s"] >= m["delay_s_per_veh"]
    assert m["stops_per_veh"] >= 0.0
    assert s["collisions"] == 0 and 0.0 < m["ttc_min_s"]
    # entries where and when the schedule put them (an entry held for a clear road only later)
    sc = build_scenario(POISSON, Intersection(POISSON.intersection), np.random.default_rng(seed))
    t_in, p_in = entry_points(traj.t, traj.X[..., 0], traj.X[..., 2], traj.active, traj.r_nominal[..., 0], DT)
    due, ran = sc.start_step[sc.present] * DT, t_in[sc.present]
    assert np.all(ran >= due - 1e-9) and np.mean(np.abs(ran - due) < 1e-9) > 0.5
    np.testing.assert_allclose(p_in[sc.present], sc.phases[sc.present, 0, 1], atol=1e-4)
    ttc = min_time_to_collision(traj.xy, world_velocity(traj.X, traj.heading), traj.status, traj.config.delta)
    rows = np.linspace(0, len(traj.t) - 1, 60).astype(int)
    np.testing.assert_allclose(ttc[rows], naive_min_ttc(traj.xy[rows], world_velocity(traj.X, traj.heading)[rows],
                                                        traj.status[rows], traj.config.delta), rtol=1e-9)


def test_real_rollout_with_a_stop_fault():
    cfg = CAVConfig.from_dict({**SHORT, "demand": {"n_min": 4, "n_max": 4}, "horizon": 30.0,
                               "faults": [{"vehicle": 0, "onset": 1.0, "kind": "stop"}]})
    traj = rollout(cfg, None, seed=1)
    m, s = traffic_metrics(traj), summarize(traj)
    assert m["crashed"] == s["collisions"] and m["completed"] == s["exited"]
    assert m["completed"] + m["crashed"] + m["unfinished"] == m["entered"]
    stopped = traj.active[:, 0] & (traj.X[:, 0, 2] <= 0.1)
    assert stopped.any()  # the faulty car stands while it drives: at least its stop counts
    assert m["stops_per_veh"] * m["entered"] >= 1
    assert m["ttc_min_s"] >= 0.0
