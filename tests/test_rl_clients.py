"""Multi-agent RL libraries on the ``fixed_agents`` view of cavftc_v0.

SuperSuit's vector envs, TorchRL's ``PettingZooWrapper`` (and RLlib's ``ParallelPettingZooEnv``)
expect the same agents at every step; ``fixed_agents=True`` keeps ``agents == possible_agents``
until the episode ends, with a presence flag as the observation's last element.  The first test
checks, without any of those libraries, the contract that they rely on; the others run each
client and skip, naming the extra, where it is not installed (``pip install -e .[rl,marl]``).
RLlib has no test: every ``ray[rllib]`` release pins an older gymnasium than ours.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cavenv import cavftc_v0

# four vehicles on short roads: an episode is ~100-130 env steps, and in the draws of seeds 0-2
# the fourth vehicle enters ~3 s after reset (no room on its approach at t = 0)
SMALL = {"demand": {"n_min": 4, "n_max": 4}, "intersection": {"approach_length": 50.0, "exit_length": 10.0}}
MARL_SKIP = "needs the 'marl' extra (pip install -e .[rl,marl])"


def _fixed(**kw):
    return cavftc_v0.parallel_env(fixed_agents=True, **kw)


# ---------------------------------------------------------------------- the contract the clients rely on
def test_fixed_agents_contract_of_the_clients():
    """What SuperSuit's MarkovVectorEnv, TorchRL's PettingZooWrapper and RLlib's
    ParallelPettingZooEnv read: every possible agent in every dict of every step, observations
    float32 inside the space (TorchRL's check_env_specs checks the bounds), one info key set
    for all agents and steps (TorchRL builds its info spec from the reset infos of every agent),
    scalar info values, everyone done at the same step, spaces the same objects."""
    import cloudpickle  # a gymnasium dependency; SuperSuit copies the env this way

    env = _fixed(normalize_actions=True, **SMALL)
    agents = list(env.possible_agents)
    spaces = {a: (env.observation_space(a), env.action_space(a)) for a in agents}
    base_dim = cavftc_v0.parallel_env(**SMALL).observation_space(agents[0]).shape[0]
    for a in agents:
        obs_sp, act_sp = spaces[a]
        assert obs_sp.shape == (base_dim + 1,) and obs_sp.dtype == np.float32
        assert obs_sp.low[-1] <= 0.0 and obs_sp.high[-1] >= 1.0
        assert act_sp.shape == (2,) and act_sp.dtype == np.float32
        np.testing.assert_array_equal(act_sp.low, -1.0)
        np.testing.assert_array_equal(act_sp.high, 1.0)
    env = cloudpickle.loads(cloudpickle.dumps(env))  # before reset, as SuperSuit does
    env.reset(seed=0)
    env = cloudpickle.loads(cloudpickle.dumps(env))  # and after
    spaces = {a: (env.observation_space(a), env.action_space(a)) for a in agents}
    obs, infos = env.reset(seed=0)
    assert env.agents == agents
    assert set(obs) == set(infos) == set(agents)
    info_keys = set(infos[agents[0]])
    prev_flag = {a: obs[a][-1] for a in agents}
    joined = left = False
    rng = np.random.default_rng(0)
    steps = 0
    while env.agents:
        assert env.agents == agents
        # every agent acts, present or not (absent agents' actions are ignored)
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in agents}
        obs, rew, term, trunc, infos = env.step(actions)
        steps += 1
        for d in (obs, rew, term, trunc, infos):
            assert set(d) == set(agents)
        for a in agents:
            o = obs[a]
            assert isinstance(o, np.ndarray) and o.dtype == np.float32 and spaces[a][0].contains(o), a
            assert env.observation_space(a) is spaces[a][0] and env.action_space(a) is spaces[a][1]
            assert o[-1] in (0.0, 1.0)
            if o[-1] == 0.0:
                np.testing.assert_array_equal(o, 0.0)
            if prev_flag[a] == 0.0 and o[-1] == 0.0:
                assert rew[a] == 0.0, (a, steps)
            joined |= prev_flag[a] == 0.0 and o[-1] == 1.0
            left |= prev_flag[a] == 1.0 and o[-1] == 0.0
            prev_flag[a] = o[-1]
            assert isinstance(rew[a], (float, int, np.floating)) and math.isfinite(rew[a])
            assert isinstance(term[a], bool) and isinstance(trunc[a], bool)
            assert set(infos[a]) == info_keys, a
            for key, value in infos[a].items():
                assert np.ndim(value) == 0 and isinstance(value, (bool, int, float, np.number, np.bool_)), (a, key)
        done = {a: term[a] or trunc[a] for a in agents}
        if any(done.values()):
            assert all(done.values()), f"step {steps}: agents are done at different steps: {done}"
            assert env.agents == []
        assert steps < 2000
    assert joined and left
    assert 50 < steps < 400


def test_actions_of_absent_agents_are_ignored():
    def run(absent_action):
        env = _fixed(**SMALL)
        obs, _ = env.reset(seed=1)
        out = []
        while env.agents:
            actions = {a: (np.full(2, 0.5, np.float32) if obs[a][-1] == 1.0 else absent_action)
                       for a in env.agents}
            obs, rew, *_ = env.step(actions)
            out.append((obs, rew))
        return out

    a = run(np.zeros(2, np.float32))
    b = run(np.array([3.0, -3.0], np.float32))
    assert len(a) == len(b)
    for (oa, ra), (ob, rb) in zip(a, b, strict=True):
        assert ra == rb
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])


# ---------------------------------------------------------------------- SuperSuit + Stable-Baselines3
def test_supersuit_vec_env_and_sb3_ppo():
    ss = pytest.importorskip("supersuit", reason=MARL_SKIP)
    sb3 = pytest.importorskip("stable_baselines3", reason="needs the 'rl' extra (pip install -e .[rl])")
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed

    env = _fixed(normalize_actions=True, **SMALL)
    n_agents = len(env.possible_agents)
    vec = ss.pettingzoo_env_to_vec_env_v1(env)
    vec = ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="stable_baselines3")
    assert vec.num_envs == 2 * n_agents
    assert vec.observation_space == env.observation_space("cav_0")
    assert vec.action_space == env.action_space("cav_0")
    # PPO(seed=...) calls VecEnv.seed(), which SuperSuit's ConcatVecEnv (a gymnasium 1.x
    # VectorEnv) lacks: seed torch and the envs' generators instead
    set_random_seed(0)
    vec.venv.reset(seed=0)

    class Episodes(BaseCallback):
        def __init__(self):
            super().__init__()
            self.ends = self.terminal_obs = 0

        def _on_step(self):
            dones, infos = self.locals["dones"], self.locals["infos"]
            self.ends += int(dones.sum())
            self.terminal_obs += sum("terminal_observation" in infos[i] for i in np.flatnonzero(dones))
            return True

    cb = Episodes()
    model = sb3.PPO("MlpPolicy", vec, n_steps=128, batch_size=256, n_epochs=2, device="cpu", verbose=0)
    model.learn(total_timesteps=2048, callback=cb)
    assert model.num_timesteps >= 2048
    # 256 vector steps: every copy ran past the end of an episode (and was reset by SuperSuit)
    assert cb.ends >= 2 * n_agents and cb.terminal_obs == cb.ends
    obs = vec.reset()
    assert obs.shape == (2 * n_agents, env.observation_space("cav_0").shape[0]) and obs.dtype == np.float32
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2 * n_agents, 2) and np.all(np.isfinite(action))
    obs, rewards, dones, infos = vec.step(action)
    assert rewards.shape == dones.shape == (2 * n_agents,) and len(infos) == 2 * n_agents
    vec.close()


# ---------------------------------------------------------------------- TorchRL
def test_torchrl_pettingzoo_wrapper_specs_and_rollout():
    pytest.importorskip("tensordict", reason=MARL_SKIP)
    pytest.importorskip("torchrl", reason=MARL_SKIP)
    import torch
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    base = _fixed(normalize_actions=True, **SMALL)
    n_agents = len(base.possible_agents)
    env = PettingZooWrapper(base, return_state=True, seed=0)
    assert env.group_map == {"cav": base.possible_agents}
    check_env_specs(env, seed=0)
    torch.manual_seed(0)
    td = env.rollout(300, break_when_any_done=False)  # random actions; resets at each episode end
    assert td.batch_size == torch.Size([300])
    flag = td["next", "cav", "observation"][..., -1]  # (steps, agents): the presence flag
    assert flag.shape == (300, n_agents)
    assert set(flag.unique().tolist()) <= {0.0, 1.0}
    rise = (td["cav", "observation"][..., -1] == 0) & (flag == 1)
    fall = (td["cav", "observation"][..., -1] == 1) & (flag == 0)
    assert rise.any(), "no vehicle joined during the rollout"
    assert fall.any(), "no vehicle left during the rollout"
    done = td["next", "done"].squeeze(-1)
    assert done.sum() >= 2  # at least two episodes ended in 300 steps
    # all agents are done together, at the steps where the env is done
    agent_done = td["next", "cav", "done"].squeeze(-1)
    assert torch.equal(agent_done.all(-1), done) and torch.equal(agent_done.any(-1), done)
    reward = td["next", "cav", "reward"].squeeze(-1)
    assert torch.isfinite(reward).all()
    absent = (td["cav", "observation"][..., -1] == 0) & (flag == 0)
    assert (reward[absent] == 0).all()
    assert env.observation_spec["cav", "observation"].is_in(td["next", "cav", "observation"])
    assert td["next", "state"].shape == (300, *base.state_space.shape)
    env.close()
