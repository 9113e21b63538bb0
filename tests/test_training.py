"""PPO training over the vector view: the SB3 adapter, the learned controller, checkpoints and resume."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3", reason="needs the 'rl' extra (torch, stable-baselines3)")
pytest.importorskip("torch", reason="needs the 'rl' extra (torch, stable-baselines3)")

from cavenv import cavftc_v0, cavftc_v1  # noqa: E402
from cavenv.metrics import summarize  # noqa: E402
from cavenv.rollout import rollout  # noqa: E402
from cavenv.vector_env import CAVFTCVectorEnv  # noqa: E402
from cavftc.controllers.learned import LearnedPolicy  # noqa: E402
from cavftc.training.fault_mix import FaultMix  # noqa: E402
from cavftc.training.sb3_vec_env import SlotVecEnv  # noqa: E402
from cavftc.training.train_config import TrainConfig  # noqa: E402

SMALL_ENV = {"horizon": 12.0, "demand": {"n_min": 2, "n_max": 4}}


def _tiny(**kw) -> TrainConfig:
    base = {"seed": 3, "total_timesteps": 2 * 4 * 4 * 8, "num_envs": 4, "scenario_pool": 8, "eval_every": 10**9,
            "eval_episodes": 2, "checkpoint_minutes": 0.0, "env": SMALL_ENV,
            "ppo": {"n_steps": 8, "batch_size": 32, "n_epochs": 2, "hidden": [16, 16]}}
    base.update(kw)
    return TrainConfig.from_dict(base)


def test_slot_vec_env_contract():
    """SB3's VecEnv contract: shapes, dones with terminal observations, padding as one-step episodes."""
    from stable_baselines3.common.vec_env import VecCheckNan, VecNormalize

    venv = CAVFTCVectorEnv(3, {"horizon": 20.0, "demand": {"n_min": 2, "n_max": 4}, "max_delta_r": 1000.0}, seed=1,
                           scenario_hook=FaultMix())
    vec = SlotVecEnv(venv)
    assert vec.num_envs == 3 * 4
    wrapped = VecCheckNan(vec, raise_exception=True)
    obs = wrapped.reset()
    assert obs.shape == (12, vec.observation_space.shape[0])
    rng = np.random.default_rng(0)
    seen_trunc = seen_term = 0
    for _ in range(400):
        alive = obs[:, -1] == 1.0  # the presence flag: a vehicle drives in the slot
        obs, rew, dones, infos = wrapped.step(rng.uniform(-1, 1, (12, 1)).astype(np.float32))
        assert obs.shape == (12, vec.observation_space.shape[0]) and rew.shape == dones.shape == (12,)
        assert np.all(dones[~alive])  # padding samples end at once
        for k in np.flatnonzero(dones & alive):
            info = infos[k]
            assert info["terminal_observation"].shape == vec.observation_space.shape
            assert info["terminal_observation"][-1] == 1.0  # the vehicle's own last observation
            seen_trunc += info["TimeLimit.truncated"]
            seen_term += not info["TimeLimit.truncated"]
            assert info["episode"]["l"] >= 1
    assert seen_trunc and seen_term and 0.0 < vec.padded_share < 1.0
    norm = VecNormalize(vec)  # SB3's own wrappers take it
    norm.reset()
    for _ in range(5):
        norm.step(rng.uniform(-1, 1, (12, 1)).astype(np.float32))


def test_training_checkpoints_and_resumes_to_the_same_parameters(tmp_path):
    import torch

    from cavftc.training.ppo_trainer import train

    cfg = _tiny()
    whole = train(cfg, tmp_path / "whole", progress=False)
    stopped = train(cfg, tmp_path / "split", progress=False, stop_after=cfg.total_timesteps // 2)
    assert stopped.samples == cfg.total_timesteps // 2
    resumed = train(cfg, tmp_path / "split", resume=True, progress=False)
    assert whole.samples == resumed.samples == cfg.total_timesteps
    a, b = LearnedPolicy.load(whole.last), LearnedPolicy.load(resumed.last)
    for (W1, b1), (W2, b2) in zip(a.weights, b.weights, strict=True):
        np.testing.assert_array_equal(W1, W2)
        np.testing.assert_array_equal(b1, b2)
    # the exported numpy policy is the SB3 actor's deterministic action
    from stable_baselines3 import PPO

    model = PPO.load(tmp_path / "whole" / "checkpoint" / "model.zip", device="cpu")
    x = np.random.default_rng(0).normal(size=(6, len(a.scale))).astype(np.float32)
    np.testing.assert_allclose(a.forward(x * a.scale), model.predict(x, deterministic=True)[0], atol=1e-6)
    assert torch.get_num_threads() >= 1
    for name in ("policy_best.npz", "evaluations.csv", "progress.json", "checkpoint/model.zip", "reference.json",
                 "learning_curve.png"):
        assert (tmp_path / "whole" / name).exists()


def test_resume_refuses_a_missing_or_different_run(tmp_path):
    from cavftc.training.ppo_trainer import train

    with pytest.raises(ValueError, match="no checkpoint"):
        train(_tiny(), tmp_path / "none", resume=True, progress=False)
    train(_tiny(total_timesteps=4 * 4 * 8), tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="already holds a run"):
        train(_tiny(), tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="config differs"):
        train(_tiny(seed=4), tmp_path / "run", resume=True, progress=False)


@pytest.mark.parametrize("version", [0, 1])
def test_learned_policy_loads_without_torch_or_pickle_and_matches_the_env_observation(tmp_path, version):
    """The policy file is plain arrays; as a controller it sees what the env's agents see (cavftc_v0, or
    cavftc_v1 for a policy of observation version 1)."""
    rng = np.random.default_rng(0)
    module = cavftc_v1 if version else cavftc_v0
    cfg = module.parallel_env(**SMALL_ENV).config
    from cavenv.geometry import C_LTOT, Intersection
    from cavenv.observations import obs_dim, observation_scale

    D = obs_dim(cfg) + 1
    scale = np.append(observation_scale(cfg, float(Intersection(cfg.intersection).table[:, C_LTOT].max())), 1.0)
    pol = LearnedPolicy([(rng.normal(size=(8, D)) * 0.3, np.zeros(8)), (rng.normal(size=(1, 8)), np.zeros(1))], scale,
                        {"note": "random", "action_map": {"speedup": 5.0, "deadzone": 0.5},
                         "observation_version": version})
    path = pol.save(tmp_path / "p.npz")
    with np.load(path, allow_pickle=False) as z:
        assert all(z[name].dtype != object for name in z.files)
    pol = LearnedPolicy.load(path)
    assert pol.observation_version == version
    with pytest.raises(ValueError, match=r"meta\['observation_version'\] must be 0 or 1 .*got 2"):
        LearnedPolicy(pol.weights, pol.scale, {**pol.meta, "observation_version": 2})
    with pytest.raises(ValueError, match=rf"observations of {D - 1} values.*observation version {version}"):
        pol.reset(module.parallel_env(**SMALL_ENV, n_neighbors=2).config)
    # the controller's observation equals the env's (ideal channel), for every driving vehicle
    env = module.parallel_env(fixed_agents=True, **SMALL_ENV)
    obs, _ = env.reset(seed=5)
    pol.reset(env.config)
    for _ in range(30):
        view = env.controller_input()
        mine = pol.observations(view)
        for i, a in enumerate(env.possible_agents):
            o = obs[a]
            if o[-1] == 1.0:
                np.testing.assert_allclose(mine[i], o, rtol=1e-5, atol=1e-4)
        obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
    tr = rollout(env.config, pol, 5)
    assert summarize(tr)["vehicles"] >= 2


def test_learned_policy_rejects_bad_files_and_configs(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a cavftc learned policy"):
        LearnedPolicy.load(bad)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a cavftc learned policy"):
        LearnedPolicy.load(tmp_path / "junk.npz")
    pol = LearnedPolicy([(np.zeros((4, 5)), np.zeros(4)), (np.zeros((1, 4)), np.zeros(1))], np.ones(5),
                        {"action_map": {"speedup": 5.0, "deadzone": 0.5}})
    with pytest.raises(ValueError, match="n_neighbors"):
        pol.reset(cavftc_v0.parallel_env().config)


@pytest.mark.parametrize("bad, match", [({"seed": -1}, "seed"), ({"ppo": {"hidden": []}}, "ppo.hidden"),
                                        ({"brake_decel": "hard"}, "brake_decel"), ({"brake_decel": 0.0}, "brake_decel"),
                                        ({"fault_mix": {"weights": [0, 0, 0, 0, 0]}}, "fault_mix.weights"),
                                        ({"env": {"dt": 0}}, "env.dt"), ({"nope": 1}, "unknown key")])
def test_bad_train_config_names_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig.from_dict(bad)


def test_cli_train_rejects_a_bad_config_and_resume_without_a_run(tmp_path, capsys):
    from cavftc.eval.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("num_envs: 0\n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "num_envs" in capsys.readouterr().err
    good = tmp_path / "good.yaml"
    good.write_text("total_timesteps: 64\nnum_envs: 2\n")
    assert main(["train", "--config", str(good), "--out", str(tmp_path / "o"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_the_action_map_brakes_by_a_fraction_of_the_lead_and_hurries_by_at_most_speedup():
    from cavftc.controllers.learned import ActionMap

    a = np.array([-1.0, -0.75, -0.5, -0.2, 0.0, 0.5, 1.0, 3.0, -2.0, -1.0])
    ahead = np.array([54.0, 54.0, 54.0, 54.0, 54.0, 54.0, 54.0, 54.0, 10.0, -3.0])
    v = np.full(10, 13.5)
    np.testing.assert_allclose(ActionMap(5.0, 0.5)(a, ahead, v, 0.25, 1.0, 0.0),
                               [-54.0, -27.0, 0.0, 0.0, 0.0, 2.5, 5.0, 5.0, -10.0, 0.0])
    np.testing.assert_allclose(ActionMap(5.0, 0.0)(a, ahead, v, 0.25, 1.0, 0.0)[:3], [-54.0, -40.5, -27.0])
    # the hold margin m moves a braking set-point m further back: 54 + 6 = 60 m at a full brake
    np.testing.assert_allclose(ActionMap(5.0, 0.5)(a[:3], ahead[:3], v[:3], 0.25, 1.0, 6.0), [-60.0, -30.0, 0.0])
    # a braking limit b = 4 m/s^2 at 13.5 m/s with k_p = 0.25, k_d = 1: the full brake keeps the set-point
    # l = (13.5 - 4) / 0.25 = 38 m ahead, so the loop commands k_p l - k_d v = -4 m/s^2
    limited = ActionMap(0.0, 0.0, 4.0)
    dr = limited(np.array([-1.0, -1.0, -0.5]), np.array([54.0, 30.0, 54.0]), np.array([13.5, 13.5, 13.5]), 0.25, 1.0,
                 0.0)
    np.testing.assert_allclose(dr, [-16.0, 0.0, -8.0])
    assert 0.25 * (54.0 + dr[0]) - 13.5 == pytest.approx(-4.0)
    assert limited(np.array([-1.0]), np.array([2.0]), np.array([1.0]), 0.25, 1.0, 0.0)[0] == -2.0  # slow: onto the car
    for bad in ({"speedup": -1.0}, {"deadzone": 1.0}, {"speedup": "5"}, {"brake_decel": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ActionMap(**bad)


def test_the_policy_maps_its_output_through_the_action_map():
    from cavenv.geometry import C_LTOT, Intersection
    from cavftc.controllers.learned import AHEAD, hold_margin, observation_scale

    env = cavftc_v0.parallel_env(**SMALL_ENV, max_delta_r=1000.0)
    env.reset(seed=2)
    cfg = env.config
    scale = observation_scale(cfg, float(Intersection(cfg.intersection).table[:, C_LTOT].max()))
    view = env.controller_input()
    for out, speedup in ((0.5, 4.0), (-0.5, 4.0)):
        pol = LearnedPolicy([(np.zeros((4, len(scale))), np.zeros(4)), (np.zeros((1, 4)), np.array([out]))], scale,
                            {"action_map": {"speedup": speedup, "deadzone": 0.0}})
        pol.reset(cfg)
        dr = pol.act(view)
        assert dr.shape == (cfg.max_vehicles, 2)
        ahead = pol.observations(view)[view.active, AHEAD]
        want = 0.5 * speedup if out > 0 else -0.5 * np.maximum(ahead + hold_margin(cfg), 0.0)
        np.testing.assert_allclose(dr[view.active, 0], want)
        assert not dr[:, 1].any() and not dr[~view.active].any()
    assert (pol.observations(view)[view.active, AHEAD] > 10.0).all()  # the loop's lead at speed


def test_a_policy_without_a_valid_action_map_is_refused():
    with pytest.raises(ValueError, match="action_map"):
        LearnedPolicy([(np.zeros((1, 3)), np.zeros(1))], np.ones(3), {})
    with pytest.raises(ValueError, match="deadzone"):
        LearnedPolicy([(np.zeros((1, 3)), np.zeros(1))], np.ones(3), {"action_map": {"speedup": 1.0, "deadzone": 2}})
    with pytest.raises(ValueError, match="expected 1"):
        LearnedPolicy([(np.zeros((2, 3)), np.zeros(2))], np.ones(3), {"action_map": {"speedup": 1.0, "deadzone": 0}})


def test_closing_in_penalty_of_a_neighbour_ahead_closing_in():
    """tau = (10 - 3) / 2 = 3.5 s for a neighbour 10 m ahead closing at 2 m/s (distance 3 m): with
    tau_0 = 7 s the term is 1 - 3.5 / 7 = 0.5; a receding, absent or following neighbour adds nothing."""
    from cavenv.observations import NEIGHBOUR_DIM, OWN_DIM

    venv = CAVFTCVectorEnv(1, {**SMALL_ENV, "n_neighbors": 2}, seed=0)
    vec = SlotVecEnv(venv, ttc_weight=1.0, ttc_horizon=7.0, ttc_distance=3.0)
    obs = np.zeros((1, vec.N, venv.obs_dim))
    k0, k1 = OWN_DIM, OWN_DIM + NEIGHBOUR_DIM
    obs[0, 0, k0:k0 + 4] = (10.0, 0.0, -2.0, 0.0)
    obs[0, 0, k0 + 7] = 1.0
    obs[0, 0, k1:k1 + 4] = (-10.0, 0.0, -2.0, 0.0)  # behind and falling back
    obs[0, 0, k1 + 7] = 1.0
    obs[0, 1, k0:k0 + 4] = (10.0, 0.0, -2.0, 0.0)   # same numbers, but the slot is empty (mask 0)
    obs[0, 2, k0:k0 + 4] = (-10.0, 0.0, 2.0, 0.0)   # behind and closing in: the follower's to brake
    obs[0, 2, k0 + 7] = 1.0
    np.testing.assert_allclose(vec.closing_in(obs)[0, :3], [0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="ttc_horizon"):
        SlotVecEnv(venv, ttc_horizon=0.0)


def test_the_policy_sees_wrecks_as_the_env_does(tmp_path):
    """After the crash of configs/reproduce.yaml (two cars at t = 19.0 s, seed 688, no FTC) the
    wrecks are neighbours in the controller's observations exactly as in the env's."""
    from pathlib import Path

    from cavenv.config import CAVConfig
    from cavenv.geometry import C_LTOT, Intersection
    from cavftc.controllers.learned import observation_scale

    cfg = CAVConfig.from_yaml(Path(__file__).parent.parent / "configs" / "reproduce.yaml").replace(horizon=22.0)
    env = cavftc_v0.parallel_env(fixed_agents=True, config=cfg)
    obs, _ = env.reset(seed=688)
    scale = observation_scale(env.config, float(Intersection(cfg.intersection).table[:, C_LTOT].max()))
    pol = LearnedPolicy([(np.zeros((1, len(scale))), np.zeros(1))], scale, {"action_map": {"speedup": 0.0,
                                                                                          "deadzone": 0.0}})
    pol.reset(env.config)
    compared = 0
    while env.agents:
        view = env.controller_input()
        if view.wrecks is not None and np.isfinite(view.wrecks[:, 0]).any():
            mine = pol.observations(view)
            for a, o in obs.items():
                if o[-1] == 1.0:
                    np.testing.assert_allclose(mine[env.possible_agents.index(a)], o, rtol=1e-5, atol=1e-4)
                    compared += 1
        obs, *_ = env.step({a: np.zeros(2) for a in env.agents})
    assert compared > 0  # there were wrecks on the road while others drove


def test_the_learners_reward_is_12_plus_the_closing_in_term_on_a_logged_episode():
    """With the safety penalties off, the adapter's reward of every driving slot is -w_J/M^2 times
    the step's J of (12) (the env's info["objective"]) minus w_tau dt times the closing-in term of
    the observation the action was taken on (checked against a twin vector env stepped with the
    same Delta r); over the logged steps the rewards sum to that.  tau_0 = 20 s makes the term
    non-zero on some steps, where the term of the observation after the step differs."""
    from cavenv.objective import reward_scale
    from cavftc.controllers.learned import AHEAD, hold_margin

    env = {**SMALL_ENV, "horizon": 20.0, "max_delta_r": 1000.0,
           "reward": {"delta_penalty": 0.0, "collision_penalty": 0.0, "speeding_penalty": 0.0}}
    vec = SlotVecEnv(CAVFTCVectorEnv(2, env, seed=4, scenario_hook=FaultMix()), ttc_weight=2.0, ttc_horizon=20.0)
    twin = CAVFTCVectorEnv(2, env, seed=4, scenario_hook=FaultMix())
    vec.seed(4)
    vec.reset()
    obs, info = twin.reset(seed=4)
    cfg = twin.config
    scale, dt = reward_scale(cfg.reward.objective_weight, cfg.speed_limit), cfg.decision_dt
    rng = np.random.default_rng(1)
    total = logged = 0.0
    charged = 0
    for _ in range(150):
        a = rng.uniform(-1, 1, (2, vec.N)).astype(np.float32).astype(np.float64)  # what the adapter receives
        alive, closing = info["alive"], vec.closing_in(obs)
        dr = np.zeros((2, vec.N, 2), np.float32)
        v = twin.config.vehicle
        dr[..., 0] = vec.action_map(a, obs[..., AHEAD].astype(np.float64), obs[..., 2].astype(np.float64),
                                    v.kp, v.kd, hold_margin(twin.config))
        obs, rew_env, _, _, info = twin.step(dr)
        _, rew, _, _ = vec.step(a.reshape(-1, 1).astype(np.float32))
        charged += int(np.count_nonzero(alive & (closing > 0)))
        rew = rew.reshape(2, vec.N)
        np.testing.assert_allclose(rew_env[alive], -scale * info["objective"][alive], rtol=1e-6, atol=1e-12)
        want = np.where(alive, rew_env - 2.0 * dt * closing, 0.0)
        np.testing.assert_allclose(rew, want, rtol=1e-5, atol=1e-9)
        total += float(rew.sum())
        logged += float(want.sum())
    assert total == pytest.approx(logged) and total < 0.0
    assert charged > 10  # slot-steps on which the term is charged


def test_the_horizon_can_be_reported_as_a_termination():
    """horizon_terminal=True: the vehicles still driving at the horizon end with done and no
    TimeLimit.truncated (no bootstrap); by default they are truncations."""
    seen = {}
    for flag in (False, True):
        venv = CAVFTCVectorEnv(2, {**SMALL_ENV, "horizon": 3.0}, seed=2)
        vec = SlotVecEnv(venv, horizon_terminal=flag)
        vec.reset()
        ends = []
        for _ in range(40):
            _, _, dones, infos = vec.step(np.zeros((vec.num_envs, 1), np.float32))
            ends += [infos[k]["TimeLimit.truncated"] for k in np.flatnonzero(dones) if "episode" in infos[k]]
        seen[flag] = ends
    assert any(seen[False]) and seen[True] and not any(seen[True])


def test_ppo_starts_from_a_policy_of_the_env_s_observation_and_refuses_one_that_does_not_fit(tmp_path):
    """ppo.init_policy: the actor starts as the given policy (exported before any update it is that policy,
    weights, scales and deterministic actions), on observation version 1; a policy the run cannot take
    (controller-side features, another version or widths) is refused naming what differs."""
    from cavenv.observations import obs_dim
    from cavftc.training.ppo_trainer import build_model, export_policy

    env = {**SMALL_ENV, "observation_version": 1}
    cav = TrainConfig.from_dict({"env": env}).cav_config
    d = obs_dim(cav) + 1
    rng = np.random.default_rng(0)
    scale = rng.uniform(0.5, 2.0, d)
    meta = {"action_map": {"speedup": 5.0, "deadzone": 0.5, "brake_decel": None}, "observation_version": 1,
            "ahead_scale": "lead"}
    start = LearnedPolicy([(rng.normal(size=(16, d)) * 0.3, rng.normal(size=16)),
                           (rng.normal(size=(16, 16)) * 0.3, rng.normal(size=16)),
                           (rng.normal(size=(1, 16)) * 0.3, rng.normal(size=1))], scale, meta)
    path = start.save(tmp_path / "start.npz")
    cfg = _tiny(env=env, ppo={"n_steps": 8, "batch_size": 32, "n_epochs": 2, "hidden": [16, 16],
                              "init_policy": str(path)})
    model, vec = build_model(cfg)
    np.testing.assert_array_equal(vec.scale, scale.astype(np.float32))
    out = export_policy(model, cfg, 0)
    for (W, b), (W0, b0) in zip(out.weights, start.weights, strict=True):
        np.testing.assert_allclose(W, W0, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(b, b0, rtol=1e-6, atol=1e-7)
    assert out.observation_version == 1 and out.ahead_scale == "lead"
    obs = vec.reset()
    sb3_action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(np.clip(sb3_action, -1, 1), start.forward(obs * vec.scale), atol=1e-5)
    for bad_meta, match in (({**meta, "route_features": True}, "controller-side route features"),
                            ({**meta, "observation_version": 0}, "observation version 0, the env's is 1")):
        bad = LearnedPolicy(start.weights, scale, bad_meta).save(tmp_path / "bad.npz")
        with pytest.raises(ValueError, match=rf"^ppo.init_policy: .*bad.npz: .*{match}"):
            build_model(_tiny(env=env, ppo={"hidden": [16, 16], "init_policy": str(bad)}))
    with pytest.raises(ValueError, match=r"hidden widths \[16, 16\], ppo.hidden is \[8\]"):
        build_model(_tiny(env=env, ppo={"hidden": [8], "init_policy": str(path)}))
    with pytest.raises(ValueError, match=r"^ppo.init_policy: .*nothing.npz"):
        build_model(_tiny(env=env, ppo={"hidden": [16, 16], "init_policy": str(tmp_path / "nothing.npz")}))


def test_a_run_with_init_policy_cloning_clones_first_and_starts_ppo_from_that_clone(tmp_path):
    """ppo.init_policy 'cloning': the run's first stage is the cloning run of its cloning group (seed
    cloning.seed), in <out>/cloning, byte for byte the policy of that run alone; PPO's actor starts as it;
    without the run's folder there is nothing to start from."""
    from cavftc.training.behaviour_cloning import train_cloning
    from cavftc.training.learning_curve import read_references
    from cavftc.training.ppo_trainer import build_model, cloned_start, cloning_stage, export_policy, train

    cfg = _tiny(env={**SMALL_ENV, "max_delta_r": 1000.0, "observation_version": 1}, deadzone=0.3,
                fault_mix={"weights": [0, 0, 0, 0, 1]},
                cloning={"seed": 7, "teacher_episodes": 2, "dagger_rounds": 0, "epochs": 1, "workers": 1,
                         "hidden": [16, 16]},
                ppo={"n_steps": 8, "batch_size": 32, "n_epochs": 2, "hidden": [16, 16], "init_policy": "cloning"})
    stage = cloning_stage(cfg)
    assert (stage.method, stage.seed, stage.ppo) == ("cloning", 7, cfg.ppo)
    assert cloning_stage(TrainConfig.from_dict({"seed": 4})).seed == 4  # null: the run's seed
    result = train(cfg, tmp_path / "run", progress=False)
    clone = cloned_start(tmp_path / "run")
    assert clone == tmp_path / "run" / "cloning" / "policy.npz"
    alone = train_cloning(stage, tmp_path / "alone", progress=False)
    assert clone.read_bytes() == alone.policy.read_bytes()
    assert read_references(tmp_path / "run") == read_references(tmp_path / "alone")  # the same held-out episodes
    start = LearnedPolicy.load(clone)
    model, vec = build_model(cfg, tmp_path / "run")
    np.testing.assert_array_equal(vec.scale, start.scale.astype(np.float32))
    for (W, b), (W0, b0) in zip(export_policy(model, cfg, 0, tmp_path / "run").weights, start.weights, strict=True):
        np.testing.assert_allclose(W, W0, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(b, b0, rtol=1e-6, atol=1e-7)
    trained = LearnedPolicy.load(result.last)
    assert trained.observation_version == 1 and trained.meta["train_config"]["ppo"]["init_policy"] == "cloning"
    with pytest.raises(ValueError, match="^ppo.init_policy: 'cloning' .* none was given"):
        build_model(cfg)
