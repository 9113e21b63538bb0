"""RLlib (new API stack) trains PPO on the fixed-agent view through its own ParallelPettingZooEnv wrapper,
one shared policy, for one iteration.

RLlib is not an extra of this project: every ``ray[rllib]`` release pins gymnasium exactly (2.54–2.61:
1.2.2), against this project's 1.4.0 in ``constraints.txt``.  Its own environment (README, "RLlib") is
``pip install -c constraints-rllib.txt -e ".[dev]" "ray[rllib]==2.61.0"``; there this test runs, elsewhere
it is skipped, saying so."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("ray.rllib", reason="RLlib is not installed: it needs its own environment "
                                        "(pip install -c constraints-rllib.txt -e '.[dev]' 'ray[rllib]==2.61.0')")


def test_rllib_ppo_trains_one_iteration_on_the_fixed_agent_view():
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    from cavenv import cavftc_v0

    def make(_config):
        return ParallelPettingZooEnv(cavftc_v0.parallel_env(fixed_agents=True, normalize_actions=True,
                                                            normalize_observations=True, horizon=20.0))

    register_env("cavftc_fixed", make)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        config = (PPOConfig()
                  .environment("cavftc_fixed")
                  .env_runners(num_env_runners=0)
                  .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
                  .training(train_batch_size_per_learner=400, minibatch_size=100, num_epochs=1))
        algo = config.build_algo()
        result = algo.train()
        algo.stop()
    finally:
        ray.shutdown()
    sampled = result["env_runners"]["num_env_steps_sampled_lifetime"]
    assert sampled >= 400
    loss = result["learners"]["shared"]["total_loss"]
    assert math.isfinite(float(loss))
