"""Observation version 1 (cavftc_v1): known answers of the route features on hand-built states, the
stopped flags, the layout against version 0, PettingZoo's API test, the spaces, normalisation, and
the batched view against the parallel one."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import known_warnings
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from cavenv import CAVConfig, cavftc_v0, cavftc_v1
from cavenv.geometry import C_LTOT, Intersection
from cavenv.observations import (
    NEIGHBOUR_DIM,
    NEIGHBOUR_DIM_V1,
    OWN_DIM,
    ROUTE_DIM,
    build_observations,
    obs_dim,
    observation_scale,
    route_geometry,
)
from cavenv.route_pairs import conflict_lanes
from cavenv.status import CRASHED, DRIVING

CFG = CAVConfig(observation_version=1)
INTER = Intersection(CFG.intersection)
LANES = conflict_lanes(CFG)
NS, ES = INTER.route_index("N", "straight"), INTER.route_index("E", "straight")
K = CFG.n_neighbors
R = OWN_DIM + NEIGHBOUR_DIM_V1 * K  # where the route block starts
B = CFG.vehicle.max_brake  # [m/s^2] the braking of the margins
STOP = {"faults": [{"vehicle": 6, "onset": 5.0, "kind": "stop"}], "horizon": 30.0, "max_delta_r": 1000.0}


def _observe(route, p, v, status=None, plan_p=None):
    """Version-1 observations at step 0 (ideal channel) of vehicles on ``route`` at positions ``p`` [m]
    and speeds ``v`` [m/s] whose reserved profiles cruise from ``plan_p`` (default p) at max(v, 1 m/s):
    vehicle i is planned at s at the time (s - plan_p_i) / max(v_i, 1)."""
    n = len(route)
    route = np.asarray(route, np.int64)
    Y = np.zeros((n, 4))
    Y[:, 0], Y[:, 2] = p, v
    status = np.full(n, DRIVING, np.int8) if status is None else np.asarray(status, np.int8)
    phases = np.zeros((n, 9, 4))
    speed = np.maximum(np.asarray(v, float), 1.0)  # a stopped car's plan still moves on
    phases[:, :, 1] = np.asarray(p if plan_p is None else plan_p, float)[:, None]
    phases[:, :, 2] = speed[:, None]
    lanes, touch = route_geometry(CFG)
    out, pose = np.zeros((n, obs_dim(CFG))), np.zeros((n, 3))
    v_ = CFG.vehicle
    build_observations(Y, status, route, INTER.table, phases, np.full(n, -1, np.int64), np.zeros(n),
                       np.zeros(n, np.bool_), 0, CFG.dt, v_.kp, v_.kd, v_.kc, K, 1000.0, np.zeros((0, 0), np.int64),
                       np.zeros((0, 0, 4)), CFG.channel.max_age, lanes, touch, out, pose)
    return out


def test_the_layout_is_version_0_plus_flags_and_the_route_block():
    assert obs_dim(CFG) == OWN_DIM + 9 * K + ROUTE_DIM == 62 and obs_dim(CFG, 0) == OWN_DIM + NEIGHBOUR_DIM * K
    assert len(observation_scale(CFG, 300.0)) == obs_dim(CFG) and len(observation_scale(CFG, 300.0, 0)) == 43
    with pytest.raises(ValueError, match=r"^observation_version: 2 is not one of \[0, 1\]"):
        CAVConfig(observation_version=2)
    with pytest.raises(ValueError, match=r"^observation_version: cavftc_v1 has observation version 1, got 0"):
        cavftc_v1.parallel_env(observation_version=0)


def test_own_route_leader_stopped_ahead_known_answer():
    out = _observe([NS, NS], [150.0, 170.0], [10.0, 0.0])
    g = LANES.gap[NS, NS]
    np.testing.assert_allclose(out[0, R:R + 5], [1.0, 20.0 - g, 10.0, 1.0, 20.0 - g - 10.0 ** 2 / (2 * B)])
    assert not out[0, R + 5:].any()  # nobody on a crossing route
    assert out[0, OWN_DIM + 7] == 1.0 and out[0, OWN_DIM + 8] == 1.0  # nearest neighbour: stopped, present
    assert not out[1, R:].any()  # the leader follows nobody (the follower behind is on its own route)
    assert out[1, OWN_DIM + 7] == 0.0  # ... and its neighbour drives


def test_a_crossing_car_reserved_first_is_yielded_to_and_one_reserved_after_yields():
    ca, cb = LANES.ref[NS, ES], LANES.ref[ES, NS]
    # ego 40 m before its reference point; car 1 30 m before its own (planned 1 s earlier), car 2 100 m
    p = [ca - 40.0, cb - 30.0, cb - 100.0]
    out = _observe([NS, ES, ES], p, [10.0, 10.0, 10.0])
    u0, u1, u2 = -40.0, -30.0, -100.0
    gap = u1 - u0 - LANES.gap[NS, ES]
    zone = LANES.zone_lo[NS, ES] - 0.25 - u0 - 10.0 ** 2 / (2 * B)  # it can still stop before its zone
    np.testing.assert_allclose(out[0, R + 5:R + 12], [1.0, gap, 0.0, 0.0, max(gap, zone),
                                                        LANES.zone_lo[NS, ES] - u0, 0.0])
    np.testing.assert_allclose(out[0, R + 12:R + 15], [1.0, u0 - u2 - LANES.gap[ES, NS], 0.0])
    # car 1 (reserved first) yields to nobody on NS; the ego is reserved after it
    np.testing.assert_allclose(out[1, R + 12:R + 15], [1.0, u1 - u0 - LANES.gap[ES, NS], 0.0])
    assert out[1, R + 5] == 0.0


def test_a_planned_leader_fallen_a_gap_behind_no_longer_leads():
    ca, cb = LANES.ref[NS, ES], LANES.ref[ES, NS]
    # car 1 has fallen 55 m behind its plan, which still passes its point first (0.5 s, the ego's 2 s),
    # but the ego is 20 m from its own point, car 1 60 m: the ego is a full gap past it
    out = _observe([NS, ES], [ca - 20.0, cb - 60.0], [10.0, 10.0], plan_p=[ca - 20.0, cb - 5.0])
    assert out[0, R + 5] == 0.0  # not yielded to
    np.testing.assert_allclose(out[0, R + 12:R + 15], [1.0, -20.0 + 60.0 - LANES.gap[ES, NS], 0.0])
    # nearer (5 m apart, less than the gap G, 7.75 m) it still leads: the ego yields
    out = _observe([NS, ES], [ca - 20.0, cb - 25.0], [10.0, 10.0], plan_p=[ca - 20.0, cb - 5.0])
    assert LANES.gap[ES, NS] > 5.0 and out[0, R + 5] == 1.0 and out[0, R + 12] == 0.0
    assert out[0, R + 6] == pytest.approx(-5.0 - LANES.gap[NS, ES])
    # and without the lag the same positions make the ego first: car 1 then yields
    out = _observe([NS, ES], [ca - 20.0, cb - 60.0], [10.0, 0.0])  # plans at the points: 2 s, 60 s
    assert out[0, R + 5] == 0.0  # not yielded to
    np.testing.assert_allclose(out[0, R + 12:R + 15], [1.0, -20.0 + 60.0 - LANES.gap[ES, NS], -10.0])


def test_a_wreck_is_yielded_to_until_the_ego_is_a_gap_past_it():
    ca, cb = LANES.ref[NS, ES], LANES.ref[ES, NS]
    # the wreck stands in its zone at its reference point; it would be planned after the ego
    out = _observe([NS, ES], [ca - 50.0, cb], [10.0, 0.0], status=[DRIVING, CRASHED])
    gap, phi = 50.0 - LANES.gap[NS, ES], 10.0 ** 2 / (2 * B)
    margin = max(gap - phi, LANES.zone_lo[NS, ES] - 0.25 + 50.0 - phi)
    np.testing.assert_allclose(out[0, R + 5:R + 12], [1.0, gap, 10.0, 1.0, margin, LANES.zone_lo[NS, ES] + 50.0,
                                                        1.0])
    past = _observe([NS, ES], [ca + LANES.gap[ES, NS] + 1.0, cb], [10.0, 0.0], status=[DRIVING, CRASHED])
    assert not past[0, R:].any()  # past it by a full gap (and past its own zone): nothing to yield to


def _run(module, overrides, seed, steps=None, **kw):
    env = module.parallel_env(overrides, **kw)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(0)
    while env.agents and (steps is None or len(out) < steps):
        obs = env.step({a: rng.uniform(-3.0, 3.0, 2).astype(np.float32) for a in env.agents})[0]
        out.append(obs)
    return env, out


def test_version_1_keeps_version_0s_entries_and_its_values_stay_in_the_space():
    env1, o1 = _run(cavftc_v1, STOP, 3)
    _, o0 = _run(cavftc_v0, STOP, 3)
    assert len(o0) == len(o1) > 100
    stopped = yielding = 0
    for a0, a1 in zip(o0, o1, strict=True):
        assert set(a0) == set(a1)
        for a, x1 in a1.items():
            x0 = a0[a]
            assert env1.observation_space(a).contains(x1)
            np.testing.assert_array_equal(x0[:OWN_DIM], x1[:OWN_DIM])
            for k in range(K):
                b0, b1 = OWN_DIM + NEIGHBOUR_DIM * k, OWN_DIM + NEIGHBOUR_DIM_V1 * k
                np.testing.assert_array_equal(x0[b0:b0 + 7], x1[b1:b1 + 7])
                assert x0[b0 + 7] == x1[b1 + 8]  # the mask, last in either block
                stopped += int(x1[b1 + 7])
            yielding += int(x1[R + 5])
    assert stopped > 0 and yielding > 0  # the stopped car is seen, and crossings are


def test_parallel_api_and_seed_tests_on_version_1():
    env = cavftc_v1.parallel_env(horizon=20.0)
    assert env.metadata["name"] == "cavftc_v1"
    parallel_api_test(env, num_cycles=250)
    parallel_seed_test(lambda: cavftc_v1.parallel_env(horizon=20.0))
    with known_warnings(r"reset options \['options'\] ignored"):
        api_test(cavftc_v1.env(horizon=20.0), num_cycles=250)


def test_normalised_version_1_is_the_raw_one_divided_by_its_scales():
    scale = observation_scale(CAVConfig(**STOP, observation_version=1),
                              float(INTER.table[:, C_LTOT].max())).astype(np.float32)
    _, raw = _run(cavftc_v1, STOP, 5, steps=150)
    env, norm = _run(cavftc_v1, STOP, 5, steps=150, normalize_observations=True)
    for r, n in zip(raw, norm, strict=True):
        for a in r:
            np.testing.assert_allclose(n[a], r[a] / scale, rtol=1e-6, atol=1e-7)
            assert env.observation_space(a).contains(n[a])


def test_the_batched_view_builds_the_same_version_1_observation():
    gym_view = cavftc_v1.vector_env(num_scenarios=2, seed=11, **STOP)
    assert gym_view.single_observation_space.shape == (obs_dim(CFG) + 1,)  # the presence flag last
    venv = cavftc_v1.batched_env(num_envs=2, seed=11, **STOP)
    vobs, vinfo = venv.reset()
    assert venv.obs_dim == obs_dim(CFG)
    env = cavftc_v1.parallel_env(STOP)
    obs, _ = env.reset(seed=int(vinfo["episode_seed"][0]))
    zero = np.zeros((2, venv.n_agents, 2), np.float32)
    for _ in range(80):
        for a in env.agents:
            np.testing.assert_array_equal(obs[a], vobs[0, int(a[4:])])
        obs = env.step({a: np.zeros(2, np.float32) for a in env.agents})[0]
        vobs = venv.step(zero)[0]
