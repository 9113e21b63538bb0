"""The single-agent (centralised) Gymnasium view: Gymnasium's own checker and episode ends."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import known_warnings
from gymnasium.utils.env_checker import check_env

from cavenv.centralised import CentralisedEnv


def test_gymnasium_check_env():
    with known_warnings("recommend using a symmetric and normalized space") as caught:
        check_env(CentralisedEnv(horizon=10.0), skip_render_check=True)
    assert len(caught) == 1  # that one, and nothing else


def test_spaces_stack_every_vehicle_slot():
    env = CentralisedEnv()
    n = env.env.config.max_vehicles
    assert env.action_space.shape == (2 * n,)
    assert env.observation_space.shape == (n * env.env.observation_space("cav_0").shape[0],)


def test_episode_terminates_when_every_vehicle_is_done():
    env = CentralisedEnv()
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    total, steps = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        total += reward
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not truncated  # all vehicles left before the 100 s horizon
    assert np.isfinite(total) and total < 0 and steps < 1000


def test_episode_truncates_at_the_horizon():
    env = CentralisedEnv(horizon=3.0)
    env.reset(seed=0)
    for _ in range(30):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
    assert truncated and not terminated


def test_wrong_action_shape_is_a_clear_error():
    env = CentralisedEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected shape \(20,\)"):
        env.step(np.zeros(3))
