"""Tests of the signalized reference schedulers: the fixed-time light and the all-way stop
(cavenv.signal_plan, and their rules in cavenv.schedule's candidate search).

The safety tests run closed-loop rollouts (nominal controller, no fault) and judge them from the
recorded trajectory alone, with their own geometry: a vehicle is in the box when a corner of its
footprint (from ``xy`` and ``heading``) is inside the square |x|, |y| < H, and two movements
conflict when their true footprints (no margin) overlap anywhere along their paths.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cavenv import rollout
from cavenv.config import CAVConfig
from cavenv.geometry import C_LBOX, C_LIN, C_R, Intersection
from cavenv.safety import rectangles_overlap
from cavenv.schedule import N_PHASES, build_scenario, make_stop_phases, profile_eval, time_to_reach
from cavenv.signal_plan import (
    approach_flow,
    critical_flow_ratios,
    plan_capacity,
    plan_phases,
    route_conflicts,
    signal_plan,
    stop_line,
    webster_cycle,
    webster_delay,
)
from cavenv.status import CRASHED

REPO = Path(__file__).resolve().parent.parent
SHORT = {"dt": 0.02, "decision_dt": 0.1, "intersection": {"approach_length": 120.0, "exit_length": 20.0}}
DEMANDS = {"batch": {"n_min": 5, "n_max": 8, "batch_gap": 12.0},
           "poisson": {"mode": "poisson", "rate": 0.06, "n_max": 10}}


def _cfg(kind: str, demand: str, horizon: float = 70.0, **scheduler) -> CAVConfig:
    return CAVConfig.from_dict({**SHORT, "horizon": horizon, "demand": DEMANDS[demand],
                                "scheduler": {"kind": kind, **scheduler}})


def _poisson_cfg(kind: str, **scheduler) -> CAVConfig:
    return CAVConfig.from_dict({"horizon": 60.0, "demand": {"mode": "poisson", "rate": 0.05, "n_max": 40},
                                "scheduler": {"kind": kind, **scheduler}})


def _name(inter: Intersection, r: int) -> str:
    route = inter.routes[r]
    return f"{route.approach}{route.turn[0]}"


# ---------------------------------------------------------------------- Webster and the plan
def test_webster_cycle_known_answer():
    # L = 20 s, Y = 0.4: C0 = (1.5 * 20 + 5) / 0.6
    assert webster_cycle(20.0, 0.4) == pytest.approx(35.0 / 0.6)
    assert webster_cycle(6.0, 0.0) == pytest.approx(14.0)
    assert webster_cycle(20.0, 1.0) == math.inf


def test_approach_plan_known_answer():
    # q = 0.05 veh/s per approach, s = 0.5 veh/s: y = 0.1 per approach, Y = 0.4, L = 4 (3 + 2) s
    cfg = _poisson_cfg("fixed_time")
    plan = signal_plan(cfg, Intersection(cfg.intersection))
    g = (35.0 / 0.6 - 20.0) / 4
    assert plan.cycle == pytest.approx(35.0 / 0.6)
    np.testing.assert_allclose(plan.flow_ratios, [0.1] * 4)
    np.testing.assert_allclose(plan.green, [g] * 4)
    np.testing.assert_allclose(plan.green_start, [0.0, g + 5, 2 * (g + 5), 3 * (g + 5)])
    assert plan.lost_time == 20.0


def test_protected_plan_known_answer():
    # one lane: straight and right share it (0.8 of q), left 0.2 of q; Y = 0.2, C0 = 35 / 0.8 = 43.75 s
    cfg = _poisson_cfg("fixed_time", phase_plan="protected")
    inter = Intersection(cfg.intersection)
    plan = signal_plan(cfg, inter)
    assert [[_name(inter, r) for r in p] for p in plan.phases] == [
        ["Ns", "Nr", "Ss", "Sr"], ["Nl", "Sl"], ["Es", "Er", "Ws", "Wr"], ["El", "Wl"]]
    np.testing.assert_allclose(plan.flow_ratios, [0.08, 0.02, 0.08, 0.02])
    assert plan.cycle == pytest.approx(43.75)
    np.testing.assert_allclose(plan.green, [9.5, 2.375, 9.5, 2.375])


def test_green_windows_known_answer():
    # given cycle 60 s and split: effective green 60 - 4 (3 + 2) = 40 s -> 16, 4, 16, 4 s
    cfg = _poisson_cfg("fixed_time", phase_plan="protected", cycle=60.0, green_split=[0.4, 0.1, 0.4, 0.1])
    plan = signal_plan(cfg, Intersection(cfg.intersection))
    windows = plan.windows(100.0)
    assert [w[0] for w in windows] == [0, 1, 2, 3, 0, 1, 2]
    np.testing.assert_allclose([w[1:] for w in windows], [(0, 16), (21, 25), (30, 46), (51, 55), (60, 76), (81, 85),
                                                          (90, 106)])
    assert [plan.state(0, t) for t in (0.0, 15.9, 16.0, 18.9, 19.0, 59.9, 60.0)] == \
        ["green", "green", "amber", "amber", "red", "red", "green"]
    assert plan.state(2, 47.0) == "amber" and plan.state(2, 49.5) == "red"


def test_webster_cycle_is_clipped():
    low = signal_plan(*_with_inter(_poisson_cfg("fixed_time", amber=1.0, all_red=0.5)))
    assert webster_cycle(6.0, 4 * 0.05 / 0.5) < 30.0 and low.cycle == 30.0
    over = _with_inter(CAVConfig.from_dict({"horizon": 60.0, "demand": {"mode": "poisson", "rate": 0.2, "n_max": 40},
                                            "scheduler": {"kind": "fixed_time"}}))
    assert signal_plan(*over).cycle == 120.0  # Y = 1.6 >= 1: oversaturated


def _with_inter(cfg):
    return cfg, Intersection(cfg.intersection)


def test_batch_demand_flow_and_phases_without_demand_are_left_out():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 8, "n_max": 12}, "horizon": 50.0,
                               "scheduler": {"kind": "fixed_time", "phase_plan": "protected"}})
    assert approach_flow(cfg) == pytest.approx(10 / 4 / 50)
    no_left = cfg.replace(demand={"turn_probs": [0.8, 0.0, 0.2]})
    inter = Intersection(cfg.intersection)
    plan = signal_plan(no_left, inter)
    assert [[_name(inter, r) for r in p] for p in plan.phases] == [["Ns", "Nr", "Ss", "Sr"], ["Es", "Er", "Ws", "Wr"]]
    assert plan.lost_time == 10.0
    np.testing.assert_allclose(critical_flow_ratios(no_left, inter, plan.phases), [0.1, 0.1])
    with pytest.raises(ValueError, match=r"vehicles: route \d+ \(N left\) has no green.*scheduler.green_split"):
        build_scenario(no_left, inter, None, vehicles=[(inter.route_index("N", "left"), 0.0, 0.0)])


def test_route_conflicts_known_answer():
    cfg = _poisson_cfg("fixed_time")
    inter = Intersection(cfg.intersection)
    c = route_conflicts(cfg, inter)
    assert (c == c.T).all() and not c.diagonal().any()
    ns = inter.route_index("N", "straight")
    assert sorted(_name(inter, r) for r in np.flatnonzero(c[ns])) == ["El", "Es", "Sl", "Wl", "Wr", "Ws"]
    nl = inter.route_index("N", "left")
    assert sorted(_name(inter, r) for r in np.flatnonzero(c[nl])) == ["El", "Es", "Sr", "Ss", "Wl", "Ws"]
    assert not c[nl, inter.route_index("S", "left")]  # opposed lefts pass each other
    lanes = np.array([r.entry_lane_id for r in inter.routes])
    assert not c[lanes[:, None] == lanes[None, :]].any()  # one entry lane queues, never conflicts


def test_protected_plan_refused_where_opposed_lefts_cross():
    cfg = _poisson_cfg("fixed_time", phase_plan="protected").replace(intersection={"corner_radius": 0.0})
    with pytest.raises(ValueError, match=r"^scheduler.phase_plan: 'protected' puts conflicting movements.*'approach'"):
        plan_phases(cfg, Intersection(cfg.intersection))


# ---------------------------------------------------------------------- config
@pytest.mark.parametrize("bad, field", [
    ({"kind": "roundabout"}, "scheduler.kind"),
    ({"kind": 3}, "scheduler.kind"),
    ({"phase_plan": "split"}, "scheduler.phase_plan"),
    ({"cycle": 5.0}, "scheduler.cycle"),
    ({"cycle": 700.0}, "scheduler.cycle"),
    ({"cycle": True}, "scheduler.cycle"),
    ({"cycle": "webster"}, "scheduler.cycle"),
    ({"cycle": float("nan")}, "scheduler.cycle"),
    ({"cycle": 22.0}, "scheduler.cycle"),  # less than 1 s of green per phase after the 20 s lost time
    ({"green_split": [0.5, 0.5]}, "scheduler.green_split"),
    ({"green_split": [0.5, 0.5, 0.0, 0.0]}, "scheduler.green_split"),
    ({"green_split": [0.3, 0.3, 0.3, 0.3]}, "scheduler.green_split"),
    ({"green_split": 0.25}, "scheduler.green_split"),
    ({"amber": -1.0}, "scheduler.amber"),
    ({"all_red": 30.0}, "scheduler.all_red"),
    ({"saturation_flow": 0.0}, "scheduler.saturation_flow"),
    ({"stop_time": -0.5}, "scheduler.stop_time"),
    ({"stop": 1.0}, "scheduler"),
])
def test_bad_scheduler_values_are_rejected_naming_the_field(bad, field):
    with pytest.raises(ValueError, match=rf"^{field}[:\s]"):
        CAVConfig.from_dict({"scheduler": bad})


def test_scheduler_config_round_trips_and_int_cycle_is_a_float():
    cfg = CAVConfig.from_dict({"scheduler": {"kind": "fixed_time", "cycle": 60, "green_split": [0.25] * 4}})
    assert cfg.scheduler.cycle == 60.0 and isinstance(cfg.scheduler.cycle, float)
    assert CAVConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.config_hash() == CAVConfig.from_dict({"scheduler": {"kind": "fixed_time", "cycle": 60.0,
                                                                   "green_split": [0.25] * 4}}).config_hash()
    assert CAVConfig().scheduler.cycle is None and CAVConfig().scheduler.kind == "fcfs"


@pytest.mark.parametrize("name, kind", [("fixed_time_light.yaml", "fixed_time"), ("all_way_stop.yaml", "all_way_stop")])
def test_presets_load(name, kind):
    assert CAVConfig.from_yaml(REPO / "configs" / name).scheduler.kind == kind


def test_signal_schedulers_refuse_approaches_too_short_to_stop():
    cfg = CAVConfig.from_dict({"intersection": {"approach_length": 50.0}, "speed_limit": 14.0,
                               "scheduler": {"kind": "all_way_stop"}})
    with pytest.raises(ValueError, match=r"^scheduler.kind: 'all_way_stop' makes vehicles stop at the stop line"):
        build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(0))


def test_fcfs_ignores_the_signal_settings():
    base = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.1, "n_max": 16}, "horizon": 40.0})
    other = base.replace(scheduler={"cycle": 45.0, "amber": 4.0, "stop_time": 2.0})
    inter = Intersection(base.intersection)
    for seed in range(3):
        a = build_scenario(base, inter, np.random.default_rng(seed))
        b = build_scenario(other, inter, np.random.default_rng(seed))
        for name in ("present", "route", "phases", "start_step", "pred", "delay", "inserted_late"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# ---------------------------------------------------------------------- profiles
@pytest.mark.parametrize("s_stop, vbox, t_k, s_k, v_k", [
    # 8 m before the box, less than vbox^2 / (2 acc) = 9 m: one climb to vbox = 6 m/s (3 s, 9 m), held to the box
    # exit at 130 m (19 m), 2 s back to 10 m/s; phases 5 and 6 last 0 s
    (102.0, 6.0, [0.0, 7.7, 12.7, 15.7, 18.7, 18.7 + 19 / 6, 18.7 + 19 / 6, 18.7 + 19 / 6, 20.7 + 19 / 6],
     [0.0, 77.0, 102.0, 102.0, 111.0, 130.0, 130.0, 130.0, 146.0], [10.0, 10.0, 0.0, 0.0, 6.0, 6.0, 6.0, 6.0, 10.0]),
    # 70 m before the box: up to M = 10 m/s (5 s, 25 m), cruise 29 m (2.9 s), brake 2 s (16 m) to vbox = 6 m/s at the
    # box entry 110 m, 20 m through the box at 6 m/s, 2 s back to 10 m/s
    (40.0, 6.0, [0.0, 1.5, 6.5, 9.5, 14.5, 17.4, 19.4, 19.4 + 20 / 6, 21.4 + 20 / 6],
     [0.0, 15.0, 40.0, 40.0, 65.0, 94.0, 110.0, 130.0, 146.0], [10.0, 10.0, 0.0, 0.0, 10.0, 10.0, 6.0, 6.0, 10.0]),
    # 28 m before the box, vbox = 4 m/s: peak v_p = sqrt(2 * 28 + 16 / 2) = 8 m/s below M (4 s, 16 m), no cruise, brake
    # 2 s (12 m) to 4 m/s at the box entry, 5 s through the box, 3 s (21 m) back to 10 m/s
    (82.0, 4.0, [0.0, 5.7, 10.7, 13.7, 17.7, 17.7, 19.7, 24.7, 27.7],
     [0.0, 57.0, 82.0, 82.0, 98.0, 98.0, 110.0, 130.0, 151.0], [10.0, 10.0, 0.0, 0.0, 8.0, 8.0, 4.0, 4.0, 10.0]),
])
def test_make_stop_phases_known_answer(s_stop, vbox, t_k, s_k, v_k):
    # from 0 m at 10 m/s, braking at 2 m/s^2 (25 m, 5 s) to rest at s_stop, holding 3 s; acc 2 m/s^2; box 110-130 m
    out = np.zeros((N_PHASES, 4))
    assert make_stop_phases(out, 0.0, 0.0, 10.0, 2.0, 3.0, s_stop, vbox, 2.0, 110.0, 20.0)
    np.testing.assert_allclose(out[:, 0], t_k, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], s_k, atol=1e-12)
    np.testing.assert_allclose(out[:, 2], v_k, atol=1e-12)
    np.testing.assert_allclose(out[:, 3], [0.0, -2.0, 0.0, 2.0, 0.0, -2.0, 0.0, 2.0, 0.0])


def test_make_stop_phases_refuses_a_stop_it_cannot_brake_for():
    out = np.zeros((N_PHASES, 4))
    assert not make_stop_phases(out, 0.0, 80.0, 10.0, 2.0, 3.0, 100.0, 6.0, 2.0, 110.0, 20.0)  # 25 m to brake, 20 left


@settings(max_examples=60, deadline=None)
@given(dec=st.floats(0.3, 5.0), th=st.floats(0.0, 20.0), s_stop=st.floats(60.0, 105.0), vbox=st.floats(2.0, 10.0),
       frac=st.floats(0.0, 1.0))
@example(dec=1.0, th=0.0, s_stop=60.0, vbox=2.0, frac=0.3)  # the target exactly at the stop (found on a fresh draw)
def test_time_to_reach_inverts_the_profile(dec, th, s_stop, vbox, frac):
    out = np.zeros((N_PHASES, 4))
    if not make_stop_phases(out, 2.0, 0.0, 10.0, dec, th, s_stop, vbox, 2.0, 110.0, 20.0):
        return
    assert np.all(np.diff(out[:, 0]) >= 0.0) and np.all(np.diff(out[:, 1]) >= -1e-9)
    target = frac * 200.0
    t = time_to_reach(out, target)
    assert profile_eval(out, t)[0] == pytest.approx(target, abs=1e-7)
    assert profile_eval(out, t - 1e-3)[0] < target or t == out[0, 0]  # the first time, also at a standstill
    v_box = [profile_eval(out, x)[1] for x in np.linspace(time_to_reach(out, 110.0), time_to_reach(out, 130.0), 20)]
    assert max(v_box) <= vbox + 1e-9  # never faster than the box speed in the box
    v_all = [profile_eval(out, x)[1] for x in np.linspace(out[0, 0], out[-1, 0] + 5.0, 400)]
    assert min(v_all) >= -1e-9 and max(v_all) <= 10.0 + 1e-9  # never backwards, never past M
    if vbox * vbox <= 2 * 2.0 * (110.0 - s_stop):  # room to reach vbox before the box: it enters at vbox
        assert profile_eval(out, time_to_reach(out, 110.0))[1] == pytest.approx(vbox, abs=1e-7)


# ---------------------------------------------------------------------- safety from the trajectory
def _true_conflicts(cfg: CAVConfig, inter: Intersection) -> np.ndarray:
    """Movements whose true footprints overlap somewhere along their paths near the box."""
    n, L, W = len(inter.routes), cfg.vehicle.length, cfg.vehicle.width
    s = [np.arange(row[C_LIN] - L, row[C_LIN] + row[C_LBOX] + L, 0.5) for row in inter.table]
    poses = [inter.poses(np.full(len(s[r]), r), s[r]) for r in range(n)]
    out = np.zeros((n, n), dtype=bool)
    for a in range(n):
        for b in range(a + 1, n):
            if inter.routes[a].entry_lane_id == inter.routes[b].entry_lane_id:
                continue
            out[a, b] = out[b, a] = any(rectangles_overlap(*p, *q, 0.5 * L, 0.5 * W)
                                        for p in poses[a] for q in poses[b] if np.hypot(*(p[:2] - q[:2])) < L + W)
    return out


def _in_box(traj, cfg: CAVConfig, inter: Intersection) -> np.ndarray:
    """(T, N) bool: a corner of the vehicle's footprint strictly inside the crossing box."""
    H, L, W = inter.half_size, cfg.vehicle.length, cfg.vehicle.width
    x, y, h = traj.xy[..., 0], traj.xy[..., 1], traj.heading
    inside = np.zeros(x.shape, dtype=bool)
    for fl, fw in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        cx = x + 0.5 * L * fl * np.cos(h) - 0.5 * W * fw * np.sin(h)
        cy = y + 0.5 * L * fl * np.sin(h) + 0.5 * W * fw * np.cos(h)
        inside |= (np.abs(cx) < H) & (np.abs(cy) < H)
    return inside & traj.active


def _run(kind: str, demand: str, seed: int, **scheduler):
    cfg = _cfg(kind, demand, **scheduler)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unmet demand is allowed here
        traj = rollout(cfg, None, seed)
    return cfg, Intersection(cfg.intersection), traj


def _check_no_conflict_in_box(cfg, inter, traj):
    conflict = _true_conflicts(cfg, inter)
    box = _in_box(traj, cfg, inter)
    routes = traj.route
    assert box.any(axis=0)[traj.present].sum() >= 3  # the episode is not empty
    for k in np.flatnonzero(box.sum(axis=1) >= 2):
        inside = np.flatnonzero(box[k])
        for a in inside:
            for b in inside:
                assert not conflict[routes[a], routes[b]], (
                    f"t = {traj.t[k]:.2f} s: vehicles {a} ({_name(inter, routes[a])}) and {b} "
                    f"({_name(inter, routes[b])}) in the box together")
    assert not (traj.status == CRASHED).any()
    return box


@pytest.mark.parametrize("plan", ["approach", "protected"])
@pytest.mark.parametrize("demand", ["batch", "poisson"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixed_time_light_keeps_conflicting_movements_apart(demand, seed, plan):
    cfg, inter, traj = _run("fixed_time", demand, seed, phase_plan=plan)
    box = _check_no_conflict_in_box(cfg, inter, traj)
    plan = signal_plan(cfg, inter)
    acc, dt = cfg.vehicle.comfort_accel, cfg.dt
    for i in np.flatnonzero(box.any(axis=0)):
        k = int(np.argmax(box[:, i]))
        t_in = traj.t[k]  # first recorded time in the box (it crossed the edge within the step before)
        phase = plan.route_phase[traj.route[i]]
        state = plan.state(phase, t_in)
        assert state in ("green", "amber"), f"vehicle {i} entered on {state} at t = {t_in:.2f} s"
        if state == "amber":  # only when it could not stop at the amber's onset
            onset = t_in - ((t_in - plan.green_start[phase]) % plan.cycle - plan.green[phase])
            m = int(round(onset / dt)) - 1
            p, v = traj.X[m, i, 0], traj.X[m, i, 2]
            edge = inter.table[traj.route[i], C_LIN] - 0.5 * cfg.vehicle.length
            assert v * v / (2 * acc) > edge - p - 0.05, f"vehicle {i} entered on amber but could stop"


@pytest.mark.parametrize("saturation_flow", [0.5, 0.4])
def test_fixed_time_light_discharges_a_queue_at_its_saturation_flow(saturation_flow):
    # a queue on every approach (0.12 veh/s per approach against Webster's capacity of 0.5 / 4 per lane): judged from
    # the recorded trajectory, the vehicles of a lane enter the box at least 1 / s apart, and in the queues they enter
    # close to that; cars that stood far back on a turn drive up faster than the turn's box speed
    cfg = CAVConfig.from_dict({"horizon": 150.0, "demand": {"mode": "poisson", "rate": 0.12, "n_max": 80},
                               "scheduler": {"kind": "fixed_time", "saturation_flow": saturation_flow}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traj = rollout(cfg, None, 4)
    inter = Intersection(cfg.intersection)
    box = _in_box(traj, cfg, inter)
    entered = np.flatnonzero(box.any(axis=0))
    t_in = traj.t[np.argmax(box, axis=0)]
    lane = np.array([inter.routes[r].entry_lane_id for r in traj.route])
    gaps = []
    for ln in np.unique(lane[entered]):
        order = entered[lane[entered] == ln]  # slots are in FCFS order, which a lane keeps
        gaps.extend(np.diff(t_in[order]))
    headway = 1.0 / saturation_flow
    assert len(gaps) >= 20
    assert min(gaps) >= headway - 2 * cfg.dt  # recorded at dt: the box entry is known to a step
    assert np.mean(np.abs(np.array(gaps) - headway) < 0.3) >= 0.3  # the rule binds in the queues
    fast = 0
    for i in entered:
        r = traj.route[i]
        vbox = min(cfg.speed_limit, math.sqrt(cfg.vehicle.lateral_accel * inter.table[r, C_R])) \
            if inter.table[r, C_R] > 0 else cfg.speed_limit
        stood = np.flatnonzero(traj.active[:, i] & (traj.X[:, i, 2] < 0.05))
        if vbox < cfg.speed_limit and len(stood) and inter.table[r, C_LIN] - traj.X[stood[-1], i, 0] > 40.0:
            k0, k1 = stood[-1], int(np.argmax(box[:, i]))
            fast += traj.X[k0:k1, i, 2].max() > vbox + 1.0
    assert fast >= 1  # a turning car stopped 40 m or more back does not crawl to the box at its turn speed
    assert not (traj.status == CRASHED).any()


def _check_footprints_apart_in_box(cfg, inter, traj):
    """Vehicles may share the box (conflicts are resolved where paths cross), but no two footprints
    in it ever touch, and nobody crashes."""
    box = _in_box(traj, cfg, inter)
    assert box.any(axis=0)[traj.present].sum() >= 3  # the episode is not empty
    hl, hw = 0.5 * cfg.vehicle.length, 0.5 * cfg.vehicle.width
    shared = 0
    for k in np.flatnonzero(box.sum(axis=1) >= 2):
        inside = np.flatnonzero(box[k])
        for ia, a in enumerate(inside):
            for b in inside[ia + 1:]:
                pa = (traj.xy[k, a, 0], traj.xy[k, a, 1], traj.heading[k, a])
                pb = (traj.xy[k, b, 0], traj.xy[k, b, 1], traj.heading[k, b])
                assert not rectangles_overlap(*pa, *pb, hl, hw), f"t = {traj.t[k]:.2f} s: {a} and {b} touch"
                shared += 1
    assert not (traj.status == CRASHED).any()
    return box, shared


@pytest.mark.parametrize("demand", ["batch", "poisson"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_all_way_stop_stops_everyone_and_keeps_footprints_apart_where_paths_cross(demand, seed):
    cfg, inter, traj = _run("all_way_stop", demand, seed)
    box, _ = _check_footprints_apart_in_box(cfg, inter, traj)
    dt, stop_time = cfg.dt, cfg.scheduler.stop_time
    stops = {}
    for i in np.flatnonzero(box.any(axis=0)):
        k_in = int(np.argmax(box[:, i]))
        line = stop_line(cfg, inter, traj.route[i])
        at_line = traj.active[:k_in, i] & (np.abs(traj.X[:k_in, i, 0] - line) < 0.05) & \
            (np.abs(traj.X[:k_in, i, 2]) < 0.05)  # 5 cm/s: the loop settles after braking
        assert at_line.any(), f"vehicle {i} entered the box without stopping at the stop line"
        still = np.flatnonzero(at_line)
        assert still[-1] - still[0] + 1 == len(still)  # one standstill
        assert len(still) * dt >= stop_time - 2 * dt, f"vehicle {i} stood {len(still) * dt:.2f} s"
        stops[i] = (traj.t[still[0]], traj.t[still[-1]])
    # first stopped, first to go
    for a, (sa, ga) in stops.items():
        for b, (sb, gb) in stops.items():
            if sa < sb - 2 * dt:
                assert ga <= gb + 2 * dt, f"vehicle {a} stopped before {b} but went after it"


def test_all_way_stop_lets_conflicting_movements_share_the_box_where_their_paths_are_clear():
    """At a busy all-way stop vehicles of conflicting movements (their footprints would touch
    somewhere along their box spans) are in the box together, at different crossing points, and
    their footprints never touch: the conflict is resolved where the paths cross (an earlier rule
    kept them out of the box together)."""
    cfg = CAVConfig.from_dict({"horizon": 120.0, "demand": {"mode": "poisson", "rate": 0.14, "n_max": 80},
                               "scheduler": {"kind": "all_way_stop"}})
    inter = Intersection(cfg.intersection)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traj = rollout(cfg, None, 5)
    box, shared = _check_footprints_apart_in_box(cfg, inter, traj)
    conflict = _true_conflicts(cfg, inter)
    together = 0
    for k in np.flatnonzero(box.sum(axis=1) >= 2):
        inside = np.flatnonzero(box[k])
        together += sum(conflict[traj.route[a], traj.route[b]] for a in inside for b in inside if a < b)
    assert shared > 0 and together > 0


def test_webster_delay_and_capacity_known_answers():
    """C = 120 s, four approach phases of g = (120 - 4 (3 + 2)) / 4 = 25 s, s = 0.5 veh/s, q = 0.05 veh/s:
    lambda = 25/120, x = 0.48; uniform term 120 (1 - lambda)^2 / (2 (1 - lambda x)) = 41.782 s, random
    term x^2 / (2 q (1 - x)) = 4.431 s, correction 0.65 (C / q^2)^(1/3) x^(2 + 5 lambda) = 2.534 s:
    d = 43.679 s.  Capacity: 4 lanes x 0.5 veh/s x 25/120 = 0.4167 veh/s (25 veh/min)."""
    cfg = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.05, "n_max": 100},
                               "scheduler": {"kind": "fixed_time", "cycle": 120.0}})
    inter = Intersection(cfg.intersection)
    assert webster_delay(cfg, inter) == pytest.approx(41.782407 + 4.430769 - 2.533782, rel=1e-6)
    assert plan_capacity(cfg, inter) == pytest.approx(4 * 0.5 * 25 / 120)
    saturated = cfg.replace(demand={"rate": 0.11})  # x = 0.11 / (25/120 * 0.5) > 1
    assert math.isnan(webster_delay(saturated, inter))


# ---------------------------------------------------------------------- delay against FCFS
def test_signalized_references_delay_more_than_fcfs_at_moderate_demand():
    delays = {}
    for kind in ("fcfs", "fixed_time", "all_way_stop"):
        cfg = _poisson_cfg(kind)
        inter = Intersection(cfg.intersection)
        d = []
        for seed in range(4):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sc = build_scenario(cfg, inter, np.random.default_rng(seed))
            d.extend(sc.delay[sc.present])
        delays[kind] = float(np.mean(d))
    assert delays["fcfs"] < 2.0
    assert delays["fixed_time"] > 3 * delays["fcfs"] and delays["all_way_stop"] > 3 * delays["fcfs"]
