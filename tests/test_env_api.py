"""Tests of the PettingZoo environment cavftc_v0: the library's conformance checks, seeding,
spaces, agents joining and leaving, rewards with known answers and parity with rollout()."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import known_warnings, same_values
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from cavenv import cavftc_v0, rollout
from cavenv.config import CAVConfig
from cavenv.geometry import Intersection
from cavenv.schedule import build_scenario
from cavenv.simulator import EXITED

POISSON_SHORT = {"demand": {"mode": "poisson", "rate": 0.3, "n_max": 14}, "horizon": 40.0,
                 "intersection": {"approach_length": 50.0, "exit_length": 10.0}}


def zeros(env):
    return {a: np.zeros(2, dtype=np.float32) for a in env.agents}


# ---------------------------------------------------------------------- library checks
def test_parallel_api_test_batch():
    parallel_api_test(cavftc_v0.parallel_env(horizon=20.0), num_cycles=250)


def test_parallel_api_test_poisson():
    with known_warnings(r"reset options \['options'\] ignored"):
        parallel_api_test(cavftc_v0.parallel_env(POISSON_SHORT), num_cycles=450)


def test_parallel_seed_test():
    parallel_seed_test(lambda: cavftc_v0.parallel_env(horizon=20.0))


def test_aec_api_test():
    with known_warnings(r"reset options \['options'\] ignored", "demand: only"):
        api_test(cavftc_v0.env(horizon=5.0), num_cycles=60)


# ---------------------------------------------------------------------- seeding
LONG = {**POISSON_SHORT, "demand": {"mode": "poisson", "rate": 0.25, "n_max": 60}}


def _episode(seed, n_steps=300, action_seed=123):
    env = cavftc_v0.parallel_env(LONG)
    obs, infos = env.reset(seed=seed)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(action_seed + i)
    out = [(obs, infos)]
    for _ in range(n_steps):
        if not env.agents:
            break
        actions = {a: env.action_space(a).sample() for a in env.agents}
        out.append(env.step(actions))
    return out


def test_long_seed_test_bit_identical():
    a, b = _episode(11), _episode(11)
    assert len(a) == len(b) == 301
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        assert same_values(x, y), f"step {k} differs"
    # the episode was not trivial: agents joined and left during it
    seen = set().union(*(set(step[0]) for step in a))
    terminated = {ag for step in a[1:] for ag, t in step[2].items() if t}
    assert len(seen) > 5 and len(terminated) > 2


def test_different_seed_differs():
    a, b = _episode(11, 40), _episode(12, 40)
    assert not same_values(a, b)


def test_reset_with_the_same_seed_replays():
    env = cavftc_v0.parallel_env(POISSON_SHORT)
    obs1, _ = env.reset(seed=3)
    for _ in range(20):
        env.step(zeros(env))
    obs2, _ = env.reset(seed=3)
    assert same_values(obs1, obs2)
    obs3, _ = env.reset()  # no seed: the generator runs on, a new draw
    env2 = cavftc_v0.parallel_env(POISSON_SHORT)
    env2.reset(seed=3)
    obs4, _ = env2.reset()
    assert same_values(obs3, obs4)


# ---------------------------------------------------------------------- spaces and metadata
def test_spaces_are_the_same_objects_and_obs_are_inside():
    env = cavftc_v0.parallel_env(POISSON_SHORT)
    spaces = {a: (env.observation_space(a), env.action_space(a)) for a in env.possible_agents}
    obs, _ = env.reset(seed=0)
    for _ in range(150):
        for a, o in obs.items():
            assert env.observation_space(a) is spaces[a][0]
            assert env.action_space(a) is spaces[a][1]
            assert o.dtype == np.float32 and spaces[a][0].contains(o), a
        if not env.agents:
            break
        obs, *_ = env.step(zeros(env))
    sp = spaces["cav_0"][0]
    assert sp.shape == (11 + 8 * env.config.n_neighbors,)
    assert np.all(np.isfinite(sp.low)) and np.all(np.isfinite(sp.high))
    act = spaces["cav_0"][1]
    assert act.shape == (2,) and act.high[0] == env.config.max_delta_r and act.low[0] == -env.config.max_delta_r


def test_metadata_and_agents():
    env = cavftc_v0.parallel_env()
    assert env.metadata["name"] == "cavftc_v0"
    assert env.possible_agents == [f"cav_{i}" for i in range(10)]
    assert "rgb_array" in env.metadata["render_modes"]
    assert cavftc_v0.env().metadata["name"] == "cavftc_v0"


def test_render_rgb_array():
    env = cavftc_v0.parallel_env(render_mode="rgb_array", horizon=5.0)
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    env.step(zeros(env))
    assert env.render().shape == frame.shape
    env.close()


def test_state_matches_state_space():
    env = cavftc_v0.parallel_env(horizon=5.0)
    with pytest.raises(RuntimeError):
        env.state()
    env.reset(seed=1)
    env.step(zeros(env))
    s = env.state()
    assert s.shape == env.state_space.shape == (5 * 10 + 1,)
    assert s.dtype == np.float32 and env.state_space.contains(s)
    X = env.controller_input().X  # ideal channel, no noise: what V2V delivers is the plant's state
    np.testing.assert_allclose(s[:40], X.ravel().astype(np.float32))
    driving = [1.0 if a in env.agents else 0.0 for a in env.possible_agents]
    np.testing.assert_array_equal(s[40:50], driving)
    assert s[50] == pytest.approx(0.1)


# ---------------------------------------------------------------------- agents, rewards, episode end
def test_batch_demand_vehicles_without_room_enter_later():
    # batch demand: every vehicle on its approach at reset, except those for which the approach
    # had no room at t = 0 (module docstring); those join at their start step, all by the end
    env = cavftc_v0.parallel_env()
    env.reset(seed=0)
    at_reset = set(env.agents)
    late = {f"cav_{i}" for i in np.flatnonzero(env.scenario.start_step > 0)}
    assert at_reset.isdisjoint(late) and len(at_reset) + len(late) == env.scenario.n_present == 10
    seen = set(at_reset)
    while env.agents:
        env.step(zeros(env))
        seen |= set(env.agents)
    assert late <= seen


def test_module_docstring_examples_run():
    import doctest

    result = doctest.testmod(cavftc_v0, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_agents_are_the_vehicles_on_the_road_and_join_later():
    env = cavftc_v0.parallel_env(POISSON_SHORT)
    obs, infos = env.reset(seed=2)
    assert set(obs) == set(infos) == set(env.agents)
    joined_seen = False
    for _ in range(200):
        before = set(env.agents)
        obs, rew, term, trunc, infos = env.step(zeros(env))
        assert set(rew) == set(term) == set(trunc) == set(infos)
        assert set(obs) >= set(env.agents)
        joined = set(env.agents) - before
        for a in joined:
            joined_seen = True
            assert rew[a] == 0.0 and not term[a] and not trunc[a]
        for a in before:
            assert a in rew
            if term[a] or trunc[a]:
                assert a not in env.agents and a in obs  # final observation of a leaving agent
            else:
                assert a in env.agents
        assert env.agents == sorted(env.agents, key=lambda s: int(s[4:]))
        if not env.agents:
            break
    assert joined_seen


def _alone_env(**extra):
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 30.0, **extra})
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "straight"), 0.0, 0.0)])
    env = cavftc_v0.parallel_env(cfg)
    obs, infos = env.reset(options={"scenario": sc})
    return env, sc, obs, infos


def test_known_first_observation_and_lateral_reward():
    env, sc, obs, infos = _alone_env()
    cfg = env.config
    M, v = cfg.speed_limit, cfg.vehicle
    o = obs["cav_0"]
    np.testing.assert_allclose(o[:9], [0.0, 0.0, M, 0.0, v.kd * M / v.kp, 0.0, 200.0, 323.0, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(o[9:], 0.0)  # nobody else around
    assert infos["cav_0"]["nearest_distance"] == np.inf
    for _ in range(30):  # run in first so that the speed has settled
        env.step({"cav_0": np.array([0.0, 0.0], np.float32)})
    _, rew, _, _, infos = env.step({"cav_0": np.array([0.0, 1.0], np.float32)})
    # only (12)'s vartheta |dr|^2 decision_dt = 0.01 * 1 * 0.1 [m^2/s] is paid, scaled by 1 / M^2
    # (cavenv.objective); the speed term is ~ 1e-9
    assert rew["cav_0"] == pytest.approx(-cfg.reward.setpoint_weight * 1.0 * cfg.decision_dt / M ** 2, rel=1e-4)
    info = infos["cav_0"]
    assert info["speed"] == pytest.approx(M, abs=0.02)
    assert not info["collided"] and not info["exited"] and info["delta_violation_s"] == 0.0


def test_clipping_of_large_finite_actions():
    env_a, *_ = _alone_env()
    env_b, *_ = _alone_env()
    m = env_a.config.max_delta_r
    _, ra, *_ = env_a.step({"cav_0": np.array([1e6, -1e6])})
    _, rb, *_ = env_b.step({"cav_0": np.array([m, -m])})
    assert ra == rb


def test_exit_terminates_and_horizon_truncates():
    env, sc, _, _ = _alone_env()
    steps = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step(zeros(env))
        steps += 1
    assert term == {"cav_0": True} and trunc == {"cav_0": False} and infos["cav_0"]["exited"]
    assert steps == pytest.approx(323.0 / env.config.speed_limit / env.config.decision_dt, abs=1.5)
    env, *_ = _alone_env(horizon=3.0)
    for _ in range(29):
        _, _, term, trunc, _ = env.step(zeros(env))
        assert not trunc["cav_0"] and not term["cav_0"]
    _, _, term, trunc, _ = env.step(zeros(env))
    assert trunc == {"cav_0": True} and term == {"cav_0": False} and env.agents == []


def test_collision_terminates_with_the_penalty():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 30.0,
                               "faults": [{"vehicle": 0, "onset": 1.0, "kind": "stop"}]})
    inter = Intersection(cfg.intersection)
    r = inter.route_index("S", "straight")
    sc = build_scenario(cfg, inter, None, vehicles=[(r, 0.0, 60.0), (r, 0.0, 0.0)])
    env = cavftc_v0.parallel_env(cfg)
    env.reset(options={"scenario": sc})
    while env.agents:
        _, rew, term, trunc, infos = env.step(zeros(env))
    assert term == {"cav_0": True, "cav_1": True}
    assert infos["cav_0"]["collided"] and infos["cav_1"]["collided"]
    # the follower ran into its stopped leader: it caused the collision and pays the penalty, the
    # leader pays the victim's share
    P = cfg.reward.collision_penalty
    assert -P - 1.0 < rew["cav_1"] < -P
    assert -cfg.reward.victim_share * P - 1.0 < rew["cav_0"] < -cfg.reward.victim_share * P


def test_the_car_that_enters_a_conflict_against_its_reservation_causes_the_crash():
    """cav_0 is reserved through the box first; cav_1, on the crossing route, is pushed in early
    (Delta r_p = +100 m): it pays the collision penalty, cav_0 half of it (victim_share 0.5); with
    victim_share 1 both pay it all (the reward before the cause was told apart)."""
    for share in (0.5, 1.0):
        cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 30.0, "max_delta_r": 100.0,
                                   "reward": {"victim_share": share}})
        inter = Intersection(cfg.intersection)
        sc = build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "straight"), 0.0, 150.0),
                                                        (inter.route_index("E", "straight"), 0.0, 140.0)])
        env = cavftc_v0.parallel_env(cfg)
        env.reset(options={"scenario": sc})
        total = dict.fromkeys(env.agents, 0.0)
        while env.agents:
            act = {a: np.array([100.0 if a == "cav_1" else 0.0, 0.0], np.float32) for a in env.agents}
            _, rew, _, _, infos = env.step(act)
            for a in rew:
                total[a] += rew[a]
        assert infos["cav_0"]["collided"] and infos["cav_1"]["collided"]
        P = cfg.reward.collision_penalty
        assert -P - 5.0 < total["cav_1"] < -P
        assert -share * P - 5.0 < total["cav_0"] < -share * P


def test_env_matches_rollout_step_by_step():
    cfg = CAVConfig.from_dict(POISSON_SHORT)
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, np.random.default_rng(4))
    tr = rollout(cfg, None, 4, scenario=sc, stop_when_done=False)
    env = cavftc_v0.parallel_env(cfg)
    obs, infos = env.reset(options={"scenario": sc})
    checked = 0
    while env.agents:
        obs, _, _, _, infos = env.step(zeros(env))
        for a, info in infos.items():
            i = int(a[4:])
            k = int(round(obs[a][8] / cfg.dt)) - 1
            if not tr.active[k, i]:
                continue  # the trajectory does not record poses of exited vehicles
            assert info["x"] == tr.xy[k, i, 0] and info["y"] == tr.xy[k, i, 1], (a, k)
            assert info["speed"] == tr.X[k, i, 2]
            checked += 1
        for a in infos:
            if infos[a]["exited"]:
                assert tr.status[int(round(obs[a][8] / cfg.dt)) - 1, int(a[4:])] == EXITED
    assert checked > 100


def test_reset_options_scenario_validated():
    env = cavftc_v0.parallel_env(horizon=5.0)
    other = CAVConfig.from_dict({"demand": {"n_min": 3, "n_max": 3}})
    sc = build_scenario(other, Intersection(other.intersection), np.random.default_rng(0))
    with pytest.raises(ValueError, match="scenario"):
        env.reset(options={"scenario": sc})
    with pytest.raises(ValueError, match="scenario"):
        env.reset(options={"scenario": "not a scenario"})
    env.reset(seed=0)
    env.step(zeros(env))  # still usable


def test_observations_stay_in_space_with_a_stopped_car():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 2}, "horizon": 40.0, "v2v_range": 1000.0,
                               "vehicle": {"kp": 5.0, "kd": 4.0},
                               "faults": [{"vehicle": 0, "onset": 2.0, "kind": "stop"}]})
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "straight"), 0.0, 0.0),
                                                    (inter.route_index("W", "straight"), 30.0, 0.0)])
    env = cavftc_v0.parallel_env(cfg)
    obs, _ = env.reset(options={"scenario": sc})
    while env.agents:
        obs, *_ = env.step(zeros(env))
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), (a, o)


def test_aec_view_with_agents_joining_and_leaving():
    e = cavftc_v0.env(POISSON_SHORT)
    e.reset(seed=0)
    seen, n = set(), 0
    for a in e.agent_iter(max_iter=20_000):
        obs, rew, term, trunc, info = e.last()
        assert e.observation_space(a).contains(obs) and np.isfinite(rew)
        seen.add(a)
        e.step(None if term or trunc else e.action_space(a).sample())
        n += 1
    assert len(seen) > 5 and n > 100
    assert e.agents == []


@pytest.mark.parametrize(("v2v", "visible"), [(1000.0, True), (150.0, False)])
def test_neighbour_slot_known_answer(v2v, visible):
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}, "horizon": 10.0, "v2v_range": v2v,
                               "n_neighbors": 2})
    inter = Intersection(cfg.intersection)
    sc = build_scenario(cfg, inter, None, vehicles=[(inter.route_index("S", "straight"), 0.0, 0.0),
                                                    (inter.route_index("N", "straight"), 0.0, 0.0)])
    env = cavftc_v0.parallel_env(cfg)
    obs, infos = env.reset(options={"scenario": sc})
    M = cfg.speed_limit
    far = 2 * (cfg.intersection.approach_length + inter.half_size)  # 423 m between the two starts
    o2 = 2 * 0.5 * cfg.intersection.lane_width  # the lanes are 3.5 m apart
    for a in ("cav_0", "cav_1"):
        slot = obs[a][11:19]
        if visible:
            # the oncoming car is ahead, to the left (right-hand traffic), closing at 2 M
            np.testing.assert_allclose(slot, [far, o2, -2 * M, 0.0, 0.0, 0.0, 0.0, 1.0], rtol=1e-6, atol=1e-6)
            assert infos[a]["nearest_distance"] == np.inf  # nothing measured before the first step
        else:
            np.testing.assert_array_equal(slot, 0.0)
        np.testing.assert_array_equal(obs[a][19:], 0.0)  # the second slot is empty


def test_pettingzoo_seed_test_over_joins():
    """Issue 9: seed_test failed ('Incorrect actions' at step 32) because the action spaces of
    agents that join after reset were not seeded; 120 cycles see every join of seed 0's episode."""
    from pettingzoo.test import seed_test

    seed_test(lambda: cavftc_v0.env(), num_cycles=120)
    parallel_seed_test(lambda: cavftc_v0.parallel_env(), num_cycles=120)


def test_every_possible_agents_action_space_is_seeded_at_reset():
    samples = []
    for _ in range(2):
        env = cavftc_v0.parallel_env()
        env.reset(seed=3)
        samples.append([env.action_space(a).sample() for a in env.possible_agents])
    np.testing.assert_array_equal(samples[0], samples[1])
    assert len({tuple(s) for s in samples[0]}) == len(samples[0])  # each agent its own stream


def test_render_accepts_and_ignores_a_mode():
    env = cavftc_v0.parallel_env(render_mode="rgb_array", horizon=2.0)
    env.reset(seed=0)
    assert np.array_equal(env.render("human"), env.render())


def test_the_centralised_env_is_registered_with_gymnasium():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("cavftc/Centralised-v0", horizon=3.0, demand={"n_min": 4, "n_max": 4})
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert "human" in env.unwrapped.metadata["render_modes"]


def test_controller_input_is_what_a_controller_sees_now():
    env = cavftc_v0.parallel_env()
    with pytest.raises(RuntimeError, match="before reset"):
        env.controller_input()
    env.reset(seed=3)
    env.step(zeros(env))
    view = env.controller_input()
    assert view.t == pytest.approx(float(env.state()[-1]))
    driving = [a in env.agents for a in env.possible_agents]
    np.testing.assert_array_equal(view.active, driving)
    X = env.state()[:4 * len(env.possible_agents)].reshape(-1, 4)
    np.testing.assert_allclose(view.X[view.active], X[view.active], rtol=1e-6)  # ideal channel: the true states
