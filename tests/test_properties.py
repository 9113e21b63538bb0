"""Property tests (hypothesis): random valid configs and random action sequences never crash
the env, every observation lies in observation_space, rewards and infos are finite; configs
round-trip; geometry stays continuous for any valid intersection."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from cavenv import cavftc_v0
from cavenv.config import CAVConfig, IntersectionConfig
from cavenv.geometry import C_LTOT, Intersection
from cavenv.schedule import check_demand

SETTINGS = settings(max_examples=25, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

FINITE_INFO = ("delta_violation_s", "speed", "true_fault", "x", "y")
DISTANCE_INFO = ("nearest_distance", "min_distance")  # finite, or +inf when nobody is around


@st.composite
def env_configs(draw, faults=True):
    dt = draw(st.sampled_from([0.01, 0.02, 0.005]))
    sub = draw(st.integers(1, 20))
    n = draw(st.integers(1, 12))
    kp = draw(st.floats(0.2, 10.0))
    # kd keeps the loop stable (any kd > 0) and bounded in its response: 0.3 .. 3 times critical
    kd = draw(st.floats(0.3, 3.0)) * 2.0 * math.sqrt(kp)
    # the horizon is a multiple of decision_dt, at least 0.5 s
    speed_limit = draw(st.floats(5.0, 20.0))
    # long enough to brake from the speed limit to a turn at the default comfort_accel (2 m/s^2):
    # shorter approaches are refused (cavenv.schedule.check_demand)
    approach = max(draw(st.floats(50.0, 120.0)), speed_limit ** 2 / 4.0 + 10.0)
    data = {
        "dt": dt,
        "decision_dt": round(sub * dt, 10),
        "horizon": round(draw(st.integers(0, 60).map(lambda k: k + math.ceil(0.5 / (sub * dt)))) * sub * dt, 10),
        "speed_limit": speed_limit,
        "n_neighbors": draw(st.integers(0, 6)),
        "max_delta_r": draw(st.floats(0.5, 10.0)),
        "v2v_range": draw(st.floats(20.0, 400.0)),
        "vehicle": {"kp": kp, "kd": min(kd, 20.0), "kc": draw(st.floats(0.0, 2.0))},
        "intersection": {"lanes": draw(st.integers(1, 3)),
                         "approach_length": approach,
                         "exit_length": draw(st.floats(10.0, 40.0)),
                         "corner_radius": draw(st.floats(0.0, 12.0))},
        "demand": {"mode": draw(st.sampled_from(["batch", "poisson"])), "n_min": 1, "n_max": n,
                   "rate": draw(st.floats(0.05, 2.0))},
    }
    if draw(st.booleans()):  # the uncertainty of Sec. VII
        steps = st.integers(0, 8)
        data["channel"] = {"drop_model": draw(st.sampled_from(["none", "bernoulli", "gilbert_elliott"])),
                           "drop_rate": draw(st.floats(0.0, 0.6)), "burst_length": draw(st.floats(2.0, 10.0)),
                           "delay": round(draw(steps) * dt, 10), "delay_jitter": round(draw(steps) * dt, 10),
                           "beacon_period": round(draw(steps) * dt, 10),
                           "coupling": draw(st.sampled_from(["hold", "literal"]))}
        data["noise"] = {"process_accel": draw(st.floats(0.0, 0.1)), "position": draw(st.floats(0.0, 0.05)),
                         "speed": draw(st.floats(0.0, 0.05))}
        data["diagnosis"] = {"estimator": draw(st.sampled_from(["adaptive_observer", "kalman", "none"])),
                             "threshold": 1.0}
        data["vehicle"]["air_drag"] = draw(st.booleans())
        data["intersection"]["grade"] = draw(st.floats(-0.1, 0.1))
    # only demand the scheduler can meet: poisson demand asking for more arrivals than the entry
    # lanes admit within a short horizon is refused at reset, by design (cavenv.schedule.check_demand)
    cfg = CAVConfig.from_dict(data)
    try:
        check_demand(cfg, Intersection(cfg.intersection))
    except ValueError:
        reject()
    if faults and draw(st.booleans()):
        kind = draw(st.sampled_from(["bias", "ramp", "loss_of_effectiveness", "sensor_bias"]))
        mag = draw(st.floats(0.0, 1.0)) if kind == "loss_of_effectiveness" else draw(st.floats(-3.0, 3.0))
        data["faults"] = [{"vehicle": draw(st.integers(0, n - 1)), "onset": draw(st.floats(0.0, 3.0)),
                           "kind": kind, "magnitude": mag, "duration": draw(st.floats(0.1, 3.0))}]
    return data


def _check_step_outputs(env, obs, rewards, terms, truncs, infos):
    for a, o in obs.items():
        space = env.observation_space(a)
        assert o.shape == space.shape and o.dtype == np.float32
        assert space.contains(o), (a, o[~((o >= space.low) & (o <= space.high))])
        if env.config.noise.speed == 0.0:
            assert o[2] >= 0.0  # speeds never go negative (a noisy speed sensor may read below 0)
    for a, r in rewards.items():
        assert isinstance(r, float) and math.isfinite(r), (a, r)
        assert r <= 0.0
    for a in terms:
        assert isinstance(terms[a], bool) and isinstance(truncs[a], bool)
        assert not (terms[a] and truncs[a])
    for a, info in infos.items():
        for key in FINITE_INFO:
            assert math.isfinite(info[key]), (a, key, info[key])
        for key in DISTANCE_INFO:
            assert info[key] >= 0.0 and (math.isfinite(info[key]) or info[key] == math.inf)
        assert isinstance(info["collided"], bool) and isinstance(info["exited"], bool)
    assert set(obs) >= set(env.agents)
    state = env.state()
    assert np.all(state[:-1 - env.config.max_vehicles].reshape(-1, 4)[:, 2] >= 0.0)  # true speeds never go negative
    assert env.state_space.contains(state)


@SETTINGS
@given(data=env_configs(), seed=st.integers(0, 2 ** 16), action_seed=st.integers(0, 2 ** 16),
       scale=st.sampled_from([0.0, 1.0, 3.0]))
def test_random_configs_and_actions_keep_the_env_in_its_spaces(data, seed, action_seed, scale):
    env = cavftc_v0.parallel_env(data)
    obs, infos = env.reset(seed=seed)
    assert set(infos) == set(obs) == set(env.agents)
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
    rng = np.random.default_rng(action_seed)
    m = env.config.max_delta_r
    for _ in range(120):
        if not env.agents:
            break
        actions = {a: (rng.uniform(-1.0, 1.0, 2) * scale * m).astype(np.float32) for a in env.agents}
        out = env.step(actions)
        _check_step_outputs(env, *out)


@SETTINGS
@given(data=env_configs())
def test_config_round_trips(data):
    cfg = CAVConfig.from_dict(data)
    again = CAVConfig.from_dict(cfg.to_dict())
    assert again == cfg
    assert again.config_hash() == cfg.config_hash()
    assert math.isclose(cfg.substeps * cfg.dt, cfg.decision_dt, rel_tol=1e-9)


@SETTINGS
@given(lanes=st.integers(1, 4), w=st.floats(2.0, 5.0), cr=st.floats(0.0, 50.0),
       lin=st.floats(50.0, 300.0), lout=st.floats(10.0, 300.0), q=st.floats(-2.0, 2.0))
def test_geometry_continuous_and_on_the_exit_lane(lanes, w, cr, lin, lout, q):
    it = Intersection(IntersectionConfig(lanes=lanes, lane_width=w, corner_radius=cr, approach_length=lin,
                                         exit_length=lout))
    assert len(it.routes) == 4 * (lanes + 2)
    H = it.half_size
    for r in it.routes:
        L = it.table[r.index, C_LTOT]
        p = np.linspace(0.0, L, 4001)
        pose = it.poses(r.index, p)
        steps = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
        np.testing.assert_allclose(steps, p[1] - p[0], rtol=1e-3)
        end = pose[-1]
        h = np.array([math.cos(end[2]), math.sin(end[2])])
        right = np.array([h[1], -h[0]])
        assert math.isclose(end[:2] @ h, H + lout, rel_tol=1e-9)
        assert math.isclose(end[:2] @ right, (r.exit_lane + 0.5) * w, rel_tol=1e-9, abs_tol=1e-9)
        off = it.poses(r.index, p[::400], np.full(11, q))
        left = np.stack([-np.sin(pose[::400, 2]), np.cos(pose[::400, 2])], axis=1)
        np.testing.assert_allclose(off[:, :2] - pose[::400, :2], q * left, atol=1e-9)
