"""normalize_observations=True on every view: the raw observation divided by the fixed scales of
cavenv.observations.observation_scale, all O(1), the spaces' bounds scaled alike."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import cavftc_v0
from cavenv.config import CAVConfig
from cavenv.geometry import C_LTOT, Intersection
from cavenv.observations import F_HAT, observation_scale, steady_lead

AHEAD = 4  # r*_p - p

STOP = {"faults": [{"vehicle": 2, "onset": 3.0, "kind": "stop"}], "horizon": 30.0, "max_delta_r": 1000.0}


def _scale(cfg: CAVConfig) -> np.ndarray:
    return observation_scale(cfg, float(Intersection(cfg.intersection).table[:, C_LTOT].max())).astype(np.float32)


def test_the_scales_are_the_documented_ones():
    cfg = CAVConfig()
    s = observation_scale(cfg, 323.0)
    assert s[2] == cfg.speed_limit and s[4] == pytest.approx(26.8224) == steady_lead(cfg)
    assert s[8] == cfg.horizon and s[F_HAT] == cfg.vehicle.max_brake and s[0] == 323.0
    assert steady_lead(CAVConfig(vehicle={"kp": 0.25, "kd": 1.0})) == pytest.approx(4 * cfg.speed_limit)


@pytest.mark.parametrize("fixed", [False, True])
def test_the_parallel_env_divides_its_observation_by_the_scales(fixed):
    raw = cavftc_v0.parallel_env(STOP, fixed_agents=fixed)
    norm = cavftc_v0.parallel_env(STOP, fixed_agents=fixed, normalize_observations=True)
    scale = _scale(raw.config)
    if fixed:
        scale = np.append(scale, np.float32(1.0))
    agent = raw.possible_agents[0]
    np.testing.assert_allclose(norm.observation_space(agent).high, raw.observation_space(agent).high / scale,
                               rtol=1e-6)
    o_raw, _ = raw.reset(seed=4)
    o_norm, _ = norm.reset(seed=4)
    largest, steps = 0.0, 0
    while raw.agents:
        assert set(o_raw) == set(o_norm)
        for a in o_raw:
            np.testing.assert_allclose(o_norm[a], o_raw[a] / scale, rtol=1e-6, atol=1e-7)
            assert norm.observation_space(a).contains(o_norm[a])
            largest = max(largest, float(np.abs(np.delete(o_norm[a], AHEAD)).max()))
        act = {a: np.array([-5.0, 0.0], np.float32) for a in raw.agents}
        o_raw = raw.step(act)[0]
        o_norm = norm.step(act)[0]
        steps += 1
    # O(1): a stopped car's fault estimate reads at most f_max / max_brake (raw it is tens of m/s^2 and
    # positions hundreds of metres); only r*_p - p grows while a car is held behind its plan (13.5 here)
    assert steps > 100 and largest <= raw.config.diagnosis.f_max / raw.config.vehicle.max_brake + 1e-5


def test_the_batched_and_gymnasium_vector_views_divide_alike():
    raw = cavftc_v0.batched_env(3, seed=7, config=STOP)
    norm = cavftc_v0.batched_env(3, seed=7, config=STOP, normalize_observations=True)
    scale = _scale(raw.config)
    np.testing.assert_allclose(norm.obs_high, raw.obs_high / scale, rtol=1e-6)
    a, _ = raw.reset()
    b, _ = norm.reset()
    for _ in range(60):
        np.testing.assert_allclose(b, a / scale, rtol=1e-6, atol=1e-7)
        act = np.zeros((3, raw.n_agents, 2))
        a, b = raw.step(act)[0], norm.step(act)[0]
    gym_raw = cavftc_v0.vector_env(2, seed=5, config=STOP)
    gym_norm = cavftc_v0.vector_env(2, seed=5, config=STOP, normalize_observations=True)
    np.testing.assert_allclose(gym_norm.single_observation_space.high, gym_raw.single_observation_space.high
                               / np.append(scale, np.float32(1.0)), rtol=1e-6)
    x, _ = gym_raw.reset()
    y, _ = gym_norm.reset()
    for _ in range(30):
        np.testing.assert_allclose(y[:, :-1], x[:, :-1] / scale, rtol=1e-6, atol=1e-7)
        assert np.array_equal(y[:, -1], x[:, -1]) and gym_norm.observation_space.contains(y)
        act = np.zeros((gym_raw.num_envs, 2), np.float32)
        x, y = gym_raw.step(act)[0], gym_norm.step(act)[0]


@pytest.mark.parametrize("make", [lambda: cavftc_v0.parallel_env(normalize_observations="yes"),
                                  lambda: cavftc_v0.batched_env(2, normalize_observations=1),
                                  lambda: cavftc_v0.vector_env(2, normalize_observations=None)])
def test_a_flag_that_is_not_a_bool_is_refused_by_name(make):
    with pytest.raises(ValueError, match="normalize_observations: expected True or False"):
        make()
