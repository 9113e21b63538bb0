"""The Gymnasium vector view (cavenv.gymnasium_vector_env): Gymnasium's conventions, its wrappers and a
CleanRL-style PPO loop on it unchanged, and the slots against the batched view."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.wrappers.vector import ClipAction, NormalizeObservation, NormalizeReward, RecordEpisodeStatistics

from cavenv import cavftc_v0

SHORT = {"horizon": 8.0, "demand": {"n_min": 4, "n_max": 6}}  # every scenario truncates within 80 steps


def test_spaces_reset_and_autoreset_follow_gymnasiums_conventions():
    envs = cavftc_v0.vector_env(num_scenarios=3, seed=5, **SHORT)
    n = 3 * envs.n_agents
    assert isinstance(envs, VectorEnv) and envs.num_envs == n
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert envs.single_observation_space.shape == (envs.core.obs_dim + 1,)
    assert envs.observation_space.shape == (n, envs.core.obs_dim + 1)
    assert envs.single_action_space.shape == (2,) and envs.action_space.shape == (n, 2)
    obs, info = envs.reset(seed=5, options={})
    assert obs in envs.observation_space and np.array_equal(obs[:, -1] == 1.0, info["alive"])
    rng = np.random.default_rng(0)
    ends, previous = 0, np.zeros(n, dtype=bool)
    for _ in range(100):  # past the horizon
        obs, rew, term, trunc, info = envs.step(rng.uniform(-2, 2, (n, 2)).astype(np.float32))
        assert obs in envs.observation_space
        assert rew.shape == term.shape == trunc.shape == (n,) and rew.dtype == np.float64
        assert not np.any(term & trunc)
        ended = term | trunc
        # the step after an end is the slot's reset step: no reward, no end
        assert np.all(rew[previous] == 0.0) and not np.any(ended[previous])
        assert np.all(obs[ended, -1] == 1.0) and np.all(np.any(obs[ended, :-1] != 0.0, axis=1))  # the last one
        assert not np.any(info["alive"] & ended)
        padding = ~info["alive"] & ~ended
        assert np.all(obs[padding] == 0.0)
        ends += int(ended.sum())
        previous = ended
    assert ends > 10


def _replay(envs, twin, steps, actions):
    """Step the slot view and the batched view with the same actions (zeroed at reset steps, as the
    slot view does); yield both results and the reset-step mask."""
    pending = np.zeros(envs.num_envs, dtype=bool)
    B, N = twin.num_envs, twin.n_agents
    for t in range(steps):
        a = actions(t)
        out = envs.step(a)
        tout = twin.step(np.where(pending[:, None], 0.0, a).reshape(B, N, 2))
        yield out, tout, pending
        pending = out[2] | out[3]


def test_each_slot_is_the_batched_views_vehicle():
    """Same seed, same actions: the flattened observations, rewards and ends of the batched view,
    the vehicle's last observation at its end, nothing at the reset step after it."""
    envs = cavftc_v0.vector_env(num_scenarios=2, seed=9, **SHORT)
    twin = cavftc_v0.batched_env(num_envs=2, seed=9, **SHORT)
    obs, _ = envs.reset()
    tobs, _ = twin.reset()
    np.testing.assert_array_equal(obs[:, :-1], tobs.reshape(obs.shape[0], -1))
    rng = np.random.default_rng(2)
    acts = rng.uniform(-3, 3, (90, envs.num_envs, 2)).astype(np.float32)
    for (obs, rew, term, trunc, info), (tobs, trew, tterm, ttrunc, tinfo), pending in _replay(
            envs, twin, 90, lambda t: acts[t]):
        ended = term | trunc
        want = np.where(ended[:, None], tinfo["final_observation"].reshape(obs.shape[0], -1),
                        tobs.reshape(obs.shape[0], -1))
        np.testing.assert_array_equal(obs[:, :-1], want)
        np.testing.assert_array_equal(rew, np.where(pending, 0.0, trew.reshape(-1)))
        np.testing.assert_array_equal(term, tterm.reshape(-1) & ~pending)
        np.testing.assert_array_equal(trunc, ttrunc.reshape(-1) & ~pending)
        np.testing.assert_array_equal(info["episode_seed"], np.repeat(tinfo["episode_seed"], envs.n_agents))


def test_record_episode_statistics_reports_one_episode_per_vehicle_with_its_return():
    """Known answer from the batched view: every vehicle that ends gives one recorded episode whose
    return is the sum of the vehicle's rewards over its life (its first step left out where it
    was the slot's reset step)."""
    envs = RecordEpisodeStatistics(cavftc_v0.vector_env(num_scenarios=2, seed=3, **SHORT))
    twin = cavftc_v0.batched_env(num_envs=2, seed=3, **SHORT)
    envs.reset()
    twin.reset()
    life = np.zeros(envs.num_envs)
    want, got = [], []
    zero = np.zeros((envs.num_envs, 2), np.float32)
    for (_, _, term, trunc, info), (_, trew, _, _, _), pending in _replay(envs, twin, 200, lambda t: zero):
        life += np.where(pending, 0.0, trew.reshape(-1))
        ended = term | trunc
        want += list(life[ended])
        life[ended] = 0.0
        if "episode" in info:
            got += list(info["episode"]["r"][info["_episode"]])
    assert len(got) == len(want) > 10
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_reset_and_step_reject_bad_input():
    envs = cavftc_v0.vector_env(num_scenarios=2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        envs.step(np.zeros((envs.num_envs, 2)))
    with pytest.raises(ValueError, match="unknown options"):
        envs.reset(options={"difficulty": 2})
    with pytest.raises(ValueError, match="one int"):
        envs.reset(seed=[0, 1])
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(20, 2\)"):
        envs.step(np.zeros((2, 10, 2)))
    with pytest.raises(ValueError, match="real numbers"):
        envs.step("brake")
    with pytest.raises(ValueError, match="num_scenarios"):
        cavftc_v0.vector_env(num_scenarios=0)


@pytest.mark.parametrize("module", ["cavenv.gymnasium_vector_env", "cavenv.vector_env", "cavenv.cavftc_v0"])
def test_the_module_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module))
    assert result.attempted > 0 and result.failed == 0


def test_a_cleanrl_style_ppo_loop_runs_on_the_wrapped_env():
    """The loop of CleanRL's ppo_continuous_action.py in miniature (Gaussian policy, GAE, clipped
    objective) over Gymnasium's own wrappers, unchanged: it runs, records episodes and its losses
    are finite."""
    torch = pytest.importorskip("torch", reason="needs the 'rl' extra (torch)")
    from torch import nn

    torch.manual_seed(0)
    envs = cavftc_v0.vector_env(num_scenarios=2, seed=1, **SHORT)
    envs = RecordEpisodeStatistics(envs)
    envs = ClipAction(envs)
    envs = NormalizeObservation(envs)
    envs = NormalizeReward(envs, gamma=0.99)
    n, d, m = envs.num_envs, envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    actor = nn.Sequential(nn.Linear(d, 32), nn.Tanh(), nn.Linear(32, m))
    critic = nn.Sequential(nn.Linear(d, 32), nn.Tanh(), nn.Linear(32, 1))
    logstd = nn.Parameter(torch.zeros(1, m))
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters(), logstd], lr=3e-4)
    steps, gamma, lam = 32, 0.99, 0.95
    obs_b = torch.zeros((steps, n, d))
    act_b, logp_b = torch.zeros((steps, n, m)), torch.zeros((steps, n))
    rew_b, done_b, val_b = torch.zeros((steps, n)), torch.zeros((steps, n)), torch.zeros((steps, n))
    next_obs, _ = envs.reset(seed=1)
    next_obs, next_done = torch.tensor(next_obs), torch.zeros(n)
    recorded = 0
    for _ in range(3):
        for t in range(steps):
            obs_b[t], done_b[t] = next_obs, next_done
            with torch.no_grad():
                dist = torch.distributions.Normal(actor(next_obs), logstd.exp())
                action = dist.sample()
                logp_b[t], val_b[t] = dist.log_prob(action).sum(1), critic(next_obs).squeeze(1)
            act_b[t] = action
            next_obs, reward, term, trunc, info = envs.step(action.numpy())
            rew_b[t] = torch.tensor(reward, dtype=torch.float32)
            next_obs, next_done = torch.tensor(next_obs), torch.tensor(term | trunc, dtype=torch.float32)
            recorded += int(info.get("_episode", np.zeros(n, bool)).sum())
        with torch.no_grad():
            adv, last = torch.zeros_like(rew_b), torch.zeros(n)
            next_value = critic(next_obs).squeeze(1)
            for t in reversed(range(steps)):
                nonterminal = 1.0 - (next_done if t == steps - 1 else done_b[t + 1])
                nv = next_value if t == steps - 1 else val_b[t + 1]
                delta = rew_b[t] + gamma * nv * nonterminal - val_b[t]
                adv[t] = last = delta + gamma * lam * nonterminal * last
            ret = adv + val_b
        dist = torch.distributions.Normal(actor(obs_b.reshape(-1, d)), logstd.exp())
        ratio = (dist.log_prob(act_b.reshape(-1, m)).sum(1) - logp_b.reshape(-1)).exp()
        a = adv.reshape(-1)
        pg = torch.max(-a * ratio, -a * ratio.clamp(0.8, 1.2)).mean()
        vf = 0.5 * ((critic(obs_b.reshape(-1, d)).squeeze(1) - ret.reshape(-1)) ** 2).mean()
        loss = pg + 0.5 * vf - 0.0 * dist.entropy().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert torch.isfinite(loss)
    assert recorded > 0
