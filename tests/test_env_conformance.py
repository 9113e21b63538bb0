"""PettingZoo's and Gymnasium's own conformance tests on the views of cavftc_v0 that
tests/test_env_api.py does not run them on: the ``fixed_agents`` view (parallel and AEC API
tests, seed tests), ``max_cycles_test`` on both views, and Gymnasium's ``check_env`` with its
render check plus a whole episode through ``gymnasium.make``'s wrappers.

The episodes are long enough to see vehicles join: in the default config, seed 0 (what
``reset(seed=0)`` draws) has ``cav_8`` enter at step 13 and ``cav_9`` at step 35, seed 42 (the
seed of PettingZoo's seed tests) at steps 3 and 30.
"""

from __future__ import annotations

import functools
import types
import warnings

import gymnasium
import numpy as np
import pytest
from conftest import known_warnings, same_values
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, seed_test

from cavenv import cavftc_v0

FIXED = {"fixed_agents": True}
VIEWS = {"default": {}, "fixed_agents": FIXED, "fixed_normalized": {**FIXED, "normalize_actions": True},
         "normalized_observations": {"normalize_observations": True}}
POISSON_SHORT = {"demand": {"mode": "poisson", "rate": 0.3, "n_max": 14}, "horizon": 40.0,
                 "intersection": {"approach_length": 50.0, "exit_length": 10.0}}
# PettingZoo's warnings of a parallel env whose dicts do not match its live agents
AGENT_WARNINGS = ("Live agent was not given", "but was dead last turn", "No agents present")
# the known checker warnings these tests accept (conftest.CHECKER_WARNINGS says why)
_WHY = (r"reset options \['options'\] ignored", "Observation numpy array is all zeros", "demand: only",
        "recommend using a symmetric and normalized space")


# ---------------------------------------------------------------------- fixed_agents: API tests
@pytest.mark.parametrize("config", [{}, POISSON_SHORT], ids=["batch", "poisson"])
def test_parallel_api_test_fixed_agents(config):
    env = cavftc_v0.parallel_env(config, **FIXED)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=450)
    agent_warnings = [str(w.message) for w in caught if any(s in str(w.message) for s in AGENT_WARNINGS)]
    assert not agent_warnings, agent_warnings  # every dict holds exactly the (fixed) agents


def test_aec_api_test_fixed_agents():
    with known_warnings(*_WHY[:3]):
        api_test(cavftc_v0.env(horizon=5.0, **FIXED), num_cycles=60)


# ---------------------------------------------------------------------- fixed_agents: seeding
def test_seed_test_fixed_agents_over_joins():
    # no agent is done before the end: seed_test runs all 60 cycles, past both joins of seed 42
    seed_test(lambda: cavftc_v0.env(**FIXED), num_cycles=60)
    seed_test(lambda: cavftc_v0.env(**FIXED, normalize_actions=True), num_cycles=60)


def test_parallel_seed_test_fixed_agents():
    parallel_seed_test(lambda: cavftc_v0.parallel_env(**FIXED))


def _parallel_replay(make, seed, n_steps):
    """Reset with ``seed``, seeded actions for every agent, up to ``n_steps`` steps: the outputs."""
    env = make()
    out = [env.reset(seed=seed)]
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(1000 + i)
    for _ in range(n_steps):
        if not env.agents:
            break
        out.append(env.step({a: env.action_space(a).sample() for a in env.agents}))
    return out


@pytest.mark.parametrize("view", ["fixed_agents", "fixed_normalized"])
def test_fixed_agents_episode_replays_bit_identically(view):
    """pettingzoo's parallel_seed_test stops after its first step (``any(terminations)`` is
    True for any non-empty dict: it tests the keys); this runs the seed-0 episode to its end."""
    make = functools.partial(cavftc_v0.parallel_env, **VIEWS[view])
    a, b = _parallel_replay(make, 0, 1000), _parallel_replay(make, 0, 1000)
    assert len(a) == len(b) > 36
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        assert same_values(x, y), f"step {k} differs"
    flags = np.array([[step[0][ag][-1] for ag in sorted(step[0])] for step in a])
    assert ((flags[:-1] == 0) & (flags[1:] == 1)).any(), "no vehicle joined"
    c = _parallel_replay(make, 1, 40)
    assert not same_values(a[:40], c[:40])


# ---------------------------------------------------------------------- max_cycles
def _seeded(make, seed):
    """``make`` whose env was reset once with ``seed``: the unseeded ``reset()`` of
    max_cycles_test then draws from a seeded generator, so the test is deterministic."""
    def constructor(**kw):
        env = make(**kw)
        env.reset(seed=seed)
        return env

    return constructor


@pytest.mark.parametrize("view", list(VIEWS))
def test_pettingzoo_max_cycles_test(view):
    # max_cycles_test takes a module with parallel_env() and env() that accept max_cycles
    kw = VIEWS[view]
    module = types.SimpleNamespace(parallel_env=_seeded(functools.partial(cavftc_v0.parallel_env, **kw), 0),
                                   env=_seeded(functools.partial(cavftc_v0.env, **kw), 0))
    with known_warnings(*_WHY):
        max_cycles_test(module)


@pytest.mark.parametrize("cycles", [20, 245])
@pytest.mark.parametrize("view", ["default", "fixed_agents"])
def test_max_cycles_truncates_after_joins(view, cycles):
    # seed 0 with zero actions: cav_8 joins at step 13, the first vehicle exits at step 202 and the
    # last at 334; 20 cycles cut the episode with the joined agent on board, 245 after four exits
    env = cavftc_v0.parallel_env(max_cycles=cycles, **VIEWS[view])
    env.reset(seed=0)
    seen = set(env.agents)
    for k in range(1, cycles + 1):
        assert env.agents, f"the episode ended at step {k - 1}, before max_cycles"
        before = list(env.agents)
        _, _, term, trunc, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        seen |= set(env.agents)
        if k < cycles:
            assert not any(trunc.values()), k
    assert "cav_8" in seen
    assert env.agents == []
    assert set(before) <= set(trunc)
    if view == "default":  # every agent still on the road is truncated (none exits at the cut)
        assert all(trunc[a] and not term[a] for a in before)
    else:
        # every agent truncated together, also those whose vehicles exited before the cut:
        # RLlib's ParallelPettingZooEnv ends an episode only when all() agents are terminated or
        # all() truncated (its "__all__" keys); a mix of both never ends it
        assert before == env.possible_agents
        assert all(trunc.values()) and not any(term.values())
    with pytest.raises(RuntimeError):
        env.step({})
    env.reset(seed=0)  # a new episode: the cycle count starts again
    assert env.agents
    env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert env.agents


# ---------------------------------------------------------------------- Gymnasium
def test_gymnasium_check_env_with_render_and_an_episode_through_make():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("cavftc/Centralised-v0", render_mode="rgb_array")
    with known_warnings(_WHY[3]) as caught:
        check_env(env.unwrapped)  # with the render check
    assert len(caught) == 1
    # a whole default episode through make()'s wrappers (order enforcing, passive env checker)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and isinstance(info, dict)
    zero = np.zeros(env.action_space.shape, np.float32)
    for k in range(1, 2000):
        obs, reward, terminated, truncated, info = env.step(zero)
        assert env.observation_space.contains(obs), k
        assert isinstance(reward, float) and np.isfinite(reward)
        if terminated or truncated:
            break
    assert terminated and not truncated and k > 100  # seed 0 ends when the last vehicle exits (step 334)
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    env.close()
