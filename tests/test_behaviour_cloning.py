"""Behaviour cloning of the CBF-QP (cavftc.training.behaviour_cloning): the labels invert the action map, a run
is reproducible and resumable, and its policy runs as a controller."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'rl' extra (torch)")

from cavenv.rollout import rollout  # noqa: E402
from cavftc.controllers.learned import ActionMap, LearnedPolicy  # noqa: E402
from cavftc.training.behaviour_cloning import label_actions, train_cloning  # noqa: E402
from cavftc.training.train_config import TrainConfig  # noqa: E402

TINY = {"method": "cloning", "seed": 1, "speedup": 5.0, "deadzone": 0.3, "eval_episodes": 2,
        "env": {"horizon": 12.0, "max_delta_r": 1000.0, "demand": {"n_min": 2, "n_max": 4}},
        "cloning": {"teacher_episodes": 2, "dagger_rounds": 1, "dagger_episodes": 2, "epochs": 2, "workers": 1},
        "fault_mix": {"weights": [0, 0, 0, 0, 1]}}


@pytest.mark.parametrize("brake_decel", [None, 4.0])
def test_labels_are_the_inverse_of_the_action_map(brake_decel):
    am = ActionMap(speedup=5.0, deadzone=0.3, brake_decel=brake_decel)
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-1.0, -0.31, 200), rng.uniform(0.01, 1.0, 200)])
    ahead, speed = rng.uniform(0.0, 60.0, 400), rng.uniform(0.0, 15.0, 400)
    dr = am(a, ahead, speed, 1.0, 2.0, 3.0)
    keep = (dr != 0.0)  # a full stop with nothing ahead to brake by is not invertible
    back = label_actions(dr, ahead, speed, am, 1.0, 2.0, 3.0, 0.0)
    np.testing.assert_allclose(back[keep], a[keep], atol=1e-9)
    # no correction, and one below the smallest braking fraction: the middle of the dead zone
    assert label_actions(np.array([0.0, -1e-4]), np.array([30.0, 30.0]), np.array([10.0, 10.0]), am, 1.0, 2.0,
                         3.0, 0.01).tolist() == [-0.15, -0.15]


def test_a_run_is_reproducible_resumable_and_its_policy_drives(tmp_path):
    cfg = TrainConfig.from_dict(TINY)
    first = train_cloning(cfg, tmp_path / "a", progress=False)
    second = train_cloning(cfg, tmp_path / "b", progress=False)
    assert first.samples == second.samples > 0 and len(first.crashed) == 2
    assert first.policy.read_bytes() == second.policy.read_bytes()
    again = train_cloning(cfg, tmp_path / "a", progress=False)  # reuses the rounds' demonstrations
    assert again.policy.read_bytes() == first.policy.read_bytes()
    policy = LearnedPolicy.load(first.policy)
    assert policy.route_features and policy.meta["rounds"] == 1 and policy.meta["samples"] == first.samples
    # the learning curve: one held-out evaluation per round, against nominal, FTC and CBF-QP
    from cavftc.training.learning_curve import read_evaluations, read_references

    rows = read_evaluations(tmp_path / "a")
    assert [r["samples"] for r in rows][-1] == first.samples and len(rows) == 2
    assert set(read_references(tmp_path / "a")) == {"nominal", "ftc", "cbf_qp"}
    assert (tmp_path / "a" / "learning_curve.png").stat().st_size > 0
    tr = rollout(cfg.cav_config, policy, seed=3)
    assert tr.t[-1] > 0.0
    other = TrainConfig.from_dict({**TINY, "seed": 2})
    with pytest.raises(ValueError, match="another config"):
        train_cloning(other, tmp_path / "a", progress=False)


@pytest.mark.parametrize("bad, match", [({"cloning": {"epochs": 0}}, "cloning.epochs"),
                                        ({"cloning": {"hidden": []}}, "cloning.hidden"),
                                        ({"cloning": {"teachers": 3}}, "teachers"),
                                        ({"method": "imitation"}, "method"),
                                        ({"cloning": {"loop_gains": [[1.0]]}},
                                         r"cloning.loop_gains\[0\]: expected a pair"),
                                        ({"cloning": {"loop_gains": [[1.0, -2.0]]}},
                                         r"cloning.loop_gains\[0\]: vehicle.kd"),
                                        ({"cloning": {"loop_gains": "fast"}}, r"cloning.loop_gains: expected a list"),
                                        ({"cloning": {"poisson_rate": [0.3, 0.1]}}, r"cloning.poisson_rate"),
                                        ({"cloning": {"poisson_share": 1.5}}, r"cloning.poisson_share")])
def test_bad_cloning_config_names_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig.from_dict({**TINY, **bad})


def test_a_policy_with_a_bad_route_features_flag_is_refused():
    with pytest.raises(ValueError, match="route_features"):
        LearnedPolicy([(np.zeros((1, 3)), np.zeros(1))], np.ones(3),
                      {"action_map": {"speedup": 1.0, "deadzone": 0.0}, "route_features": "yes"})


def test_a_policy_reads_the_set_point_offset_relative_to_its_loops_lead():
    """With meta ahead_scale = lead, r*_p - p is divided by the steady lead (k_d/k_p) M of the config
    the policy runs on: a cruising car of the slow loop (lead 53.6 m) reads as one of the paper's (26.8 m)."""
    from cavenv.config import CAVConfig
    from cavftc.controllers.learned import AHEAD, steady_lead

    fast, slow = CAVConfig(), CAVConfig(vehicle={"kp": 0.25, "kd": 1.0})
    assert steady_lead(fast) == pytest.approx(2.0 * fast.speed_limit) and steady_lead(slow) == 2 * steady_lead(fast)
    shipped = LearnedPolicy.shipped()
    d = len(shipped.scale)
    rng = np.random.default_rng(0)
    W0 = 0.3 * rng.normal(size=(8, d))
    meta = {**shipped.meta, "ahead_scale": "lead"}
    policy = LearnedPolicy([(W0, np.zeros(8)), (0.3 * rng.normal(size=(1, 8)), np.zeros(1))], shipped.scale, meta)
    o = rng.uniform(0.5, 2.0, (5, d)) * shipped.scale
    o_slow = o.copy()
    o_slow[:, AHEAD] *= 2.0
    policy.reset(fast)
    a_fast = policy.forward(o)
    assert np.all(np.abs(a_fast) < 1.0)  # not clipped: the comparison below sees the inputs
    policy.reset(slow)
    np.testing.assert_allclose(policy.forward(o_slow), a_fast, rtol=0, atol=1e-12)
    without = {k: v for k, v in shipped.meta.items() if k != "ahead_scale"}
    fixed = LearnedPolicy(policy.weights, shipped.scale, without)  # a policy without the key: one scale
    fixed.reset(slow)
    assert not np.allclose(fixed.forward(o_slow), a_fast)
    with pytest.raises(ValueError, match="ahead_scale"):
        LearnedPolicy(policy.weights, shipped.scale, {**shipped.meta, "ahead_scale": "loop"})


def test_demonstrations_of_other_loop_gains_are_recorded_in_the_training_loops_scale():
    from cavenv.config import CAVConfig
    from cavftc.controllers.learned import AHEAD
    from cavftc.training.behaviour_cloning import Demonstrations

    class Spy(Demonstrations):
        raw: list

        def act(self, obs):
            self.raw.append(self.viewer.observations(obs)[obs.active, AHEAD])
            return super().act(obs)

    cfg = TrainConfig.from_dict(TINY)
    for kp, kd, ratio in ((1.0, 2.0, 1.0), (0.25, 1.0, 0.5)):  # TINY's env: the paper's loop, lead 26.8 m
        rec = Spy(cfg)
        rec.raw = []
        rollout(CAVConfig.from_dict({**cfg.cav_config.to_dict(), "vehicle": {"kp": kp, "kd": kd}}), rec, seed=3)
        recorded = np.concatenate([o[:, AHEAD] for o in rec.obs])
        assert recorded.size > 50
        np.testing.assert_allclose(recorded, (np.concatenate(rec.raw) * ratio).astype(np.float32), rtol=1e-6)


def test_a_share_of_the_demonstration_episodes_has_poisson_arrivals(monkeypatch):
    from cavftc.training import behaviour_cloning as bc

    seen = []
    real = bc.rollout

    def spy(cav, rec, scenario):
        seen.append(cav)
        return real(cav, rec, scenario=scenario)

    monkeypatch.setattr(bc, "rollout", spy)
    cfg = TrainConfig.from_dict({**TINY, "cloning": {**TINY["cloning"], "poisson_share": 0.5,
                                                     "loop_gains": [[0.25, 1.0]]}})
    bc.collect_episodes(cfg.to_dict(), None, [bc.episode_seed(1, 0, e) for e in range(12)])
    poisson = [c for c in seen if c.demand.mode == "poisson"]
    assert len(seen) == 12 and 0 < len(poisson) < 12
    assert all(0.1 <= c.demand.rate <= 0.3 and c.demand.n_max == 16 for c in poisson)
    assert all(c.vehicle.kp == 0.25 for c in seen)  # the loop gains are drawn for every episode


def test_a_clone_of_observation_version_1_reads_what_cavftc_v1_gives_its_agents(tmp_path):
    """With the training env's observation_version 1 the student's input is the cavftc_v1 observation and
    the presence flag (no controller-side features): the cloned file runs as a controller, and its
    observation of a driving vehicle is the env agent's, divided by the stored scales."""
    from cavenv import cavftc_v1
    from cavenv.observations import obs_dim

    cfg = TrainConfig.from_dict({**TINY, "env": {**TINY["env"], "observation_version": 1}})
    result = train_cloning(cfg, tmp_path / "v1", progress=False)
    policy = LearnedPolicy.load(result.policy)
    assert policy.observation_version == 1 and not policy.route_features
    assert len(policy.scale) == obs_dim(cfg.cav_config) + 1 == 63
    env = cavftc_v1.parallel_env(cfg.cav_config, fixed_agents=True)
    obs, _ = env.reset(seed=3)
    policy.reset(env.config)
    seen = 0
    while env.agents and seen < 20:
        mine = policy.observations(env.controller_input())
        for i, a in enumerate(env.possible_agents):
            if obs[a][-1] == 1.0:
                np.testing.assert_allclose(mine[i], obs[a], rtol=1e-5, atol=1e-4)
                seen += 1
        obs = env.step({a: np.zeros(2, np.float32) for a in env.agents})[0]
    assert seen >= 20
    assert rollout(cfg.cav_config, policy, seed=3).t[-1] > 0.0


def test_a_clone_without_route_features_reads_the_v0_observation_alone(tmp_path):
    """cloning.route_features false (observation version 0): the student reads what cavftc_v0 gives its
    agents and the presence flag, nothing computed by a controller; a PPO run in that env can start from it."""
    from cavenv.observations import obs_dim
    from cavftc.training.ppo_trainer import initial_policy

    cfg = TrainConfig.from_dict({**TINY, "cloning": {**TINY["cloning"], "route_features": False, "dagger_rounds": 0}})
    policy = LearnedPolicy.load(train_cloning(cfg, tmp_path / "v0", progress=False).policy)
    assert not policy.route_features and policy.observation_version == 0
    assert len(policy.scale) == obs_dim(cfg.cav_config) + 1
    clone = tmp_path / "v0" / "policy.npz"
    start = TrainConfig.from_dict({**TINY, "method": "ppo", "ppo": {"init_policy": str(clone)}})
    assert initial_policy(start).weights[0][0].shape == policy.weights[0][0].shape
    assert rollout(cfg.cav_config, policy, seed=3).t[-1] > 0.0
