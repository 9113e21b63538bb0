"""The vectorised training view (cavenv.vector_env) against the PettingZoo view, and its contract."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import cavftc_v0
from cavenv.vector_env import episode_seed

SHORT = {"horizon": 8.0, "demand": {"n_min": 4, "n_max": 6}}  # episodes end by truncation in 80 steps


def _random_actions(rng, alive, bound):
    return np.where(alive[..., None], rng.uniform(-bound, bound, alive.shape + (2,)), 0.0).astype(np.float32)


def test_shapes_dtypes_bounds_and_the_alive_mask():
    venv = cavftc_v0.batched_env(num_envs=3, seed=5, **SHORT)
    obs, info = venv.reset()
    B, N, D = 3, venv.n_agents, venv.obs_dim
    assert obs.shape == (B, N, D) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    for _ in range(120):  # past the horizon: every row resets at least once
        alive = info["alive"]
        assert alive.shape == (B, N) and alive.dtype == np.bool_
        assert np.all(obs[~alive] == 0.0) and np.any(obs[alive] != 0.0)
        assert np.all((obs >= venv.obs_low) & (obs <= venv.obs_high))
        obs, rew, term, trunc, info = venv.step(_random_actions(rng, alive, 3.0))
        for a in (rew, term, trunc):
            assert a.shape == (B, N)
        assert rew.dtype == np.float32 and term.dtype == np.bool_ and trunc.dtype == np.bool_
        assert not np.any(term & trunc)
        assert np.all(rew[~alive] == 0.0) and not np.any((term | trunc)[~alive])  # only agents get samples
        ended = term | trunc
        assert np.all(info["final_observation"][~ended] == 0.0)
        assert np.any(info["final_observation"][ended] != 0.0) or not ended.any()
    assert venv.get_state()["episode"].min() >= 1


@pytest.mark.parametrize("demand", [{}, {"mode": "poisson", "rate": 0.1, "n_max": 8},
                                    {"mode": "poisson", "rate": 0.01, "n_max": 6}])  # entries on an empty road
def test_a_batch_of_one_matches_parallel_env_step_for_step(demand):
    """Same scenario (the episode seed), same actions: same observations, rewards, ends.  Where
    the parallel env runs on over steps with nobody on the road, the vector env returns those
    steps with no agent alive."""
    horizon = 150.0 if demand.get("rate") == 0.01 else 60.0
    venv = cavftc_v0.batched_env(num_envs=1, seed=11, demand=demand, horizon=horizon)
    vobs, vinfo = venv.reset()
    env = cavftc_v0.parallel_env(demand=demand, horizon=horizon)
    obs, _ = env.reset(seed=int(vinfo["episode_seed"][0]))
    rng = np.random.default_rng(1)
    zero = np.zeros((1, venv.n_agents, 2), np.float32)

    def catch_up():
        nonlocal vobs, vinfo
        while venv.get_state()["state.k"][0] < round(float(env.state()[-1]) / env.config.dt):
            assert not vinfo["alive"].any()
            vobs, vrew, _, _, vinfo = venv.step(zero)
            assert not vrew.any()

    catch_up()
    slot = {a: i for i, a in enumerate(env.possible_agents)}
    joins = steps = 0
    while env.agents:
        assert sorted(env.agents) == sorted(f"cav_{i}" for i in np.flatnonzero(vinfo["alive"][0]))
        for a in env.agents:
            np.testing.assert_array_equal(obs[a], vobs[0, slot[a]])
        act = _random_actions(rng, vinfo["alive"], 5.0)
        before = set(env.agents)
        obs, rew, term, trunc, info = env.step({a: act[0, slot[a]] for a in env.agents})
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(act)
        steps += 1
        joins += len(set(env.agents) - before)
        for a in rew:
            i = slot[a]
            assert rew[a] == pytest.approx(float(vrew[0, i]), rel=1e-6, abs=1e-9)
            assert term[a] == vterm[0, i] and trunc[a] == vtrunc[0, i]
            assert info[a]["energy_J"] == pytest.approx(vinfo["energy_J"][0, i], rel=1e-12)
            if term[a] or trunc[a]:
                np.testing.assert_array_equal(obs[a], vinfo["final_observation"][0, i])
        if env.agents:
            catch_up()
    assert vinfo["reset"][0] and steps > 100
    assert joins > 0 or demand.get("mode") != "poisson"  # Poisson arrivals join during the episode


def test_rows_do_not_depend_on_the_batch_size_or_on_other_rows_resets():
    a = cavftc_v0.batched_env(num_envs=2, seed=3, **SHORT)
    b = cavftc_v0.batched_env(num_envs=3, seed=3, **SHORT)
    oa, ia = a.reset()
    ob, ib = b.reset()
    rng = np.random.default_rng(2)
    for _ in range(100):
        np.testing.assert_array_equal(oa, ob[:2])
        act = _random_actions(rng, ib["alive"], 2.0)
        oa, ra, ta, _, ia = a.step(act[:2])
        ob, rb, tb, _, ib = b.step(act)
        np.testing.assert_array_equal(ra, rb[:2])
    assert [episode_seed(3, 1, e) for e in range(2)] != [episode_seed(3, 0, e) for e in range(2)]
    assert ia["episode_seed"][1] == episode_seed(3, 1, a.get_state()["episode"][1])


def test_scenario_pool_reuses_scenarios_with_fresh_noise_keys():
    venv = cavftc_v0.batched_env(num_envs=16, seed=0, scenario_pool=2, noise={"position": 0.05})
    venv.reset()
    state = venv.get_state()
    routes = {tuple(r) for r in state["batch.route"].tolist()}
    assert len(routes) <= 2
    assert len(set(state["batch.key"].tolist())) == 16


def test_normalised_actions_are_scaled_to_max_delta_r():
    plain = cavftc_v0.batched_env(num_envs=2, seed=4)
    unit = cavftc_v0.batched_env(num_envs=2, seed=4, normalize_actions=True)
    plain.reset()
    unit.reset()
    act = np.full((2, plain.n_agents, 2), 0.25, np.float32)
    o1, r1, *_ = plain.step(act * plain.config.max_delta_r)
    o2, r2, *_ = unit.step(act)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(r1, r2)


def test_max_cycles_truncates_every_alive_slot_and_resets_the_row():
    venv = cavftc_v0.batched_env(num_envs=2, seed=8, max_cycles=5)
    _, info = venv.reset()
    zero = np.zeros((2, venv.n_agents, 2), np.float32)
    for _ in range(4):
        _, _, term, trunc, info = venv.step(zero)
        assert not trunc.any()
    alive = info["alive"]
    _, _, term, trunc, info = venv.step(zero)
    assert np.array_equal(trunc, alive & ~term) and info["reset"].all()


@pytest.mark.parametrize("kwargs, match", [
    ({"num_envs": 0}, "num_envs"), ({"num_envs": 2.5}, "num_envs"), ({"num_envs": 2, "scenario_pool": 0},
                                                                     "scenario_pool"),
    ({"num_envs": 2, "max_cycles": 0}, "max_cycles"), ({"num_envs": 2, "seed": -1}, "seed"),
    ({"num_envs": 2, "horizon": -1.0}, "horizon")])
def test_bad_construction_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        cavftc_v0.batched_env(**kwargs)


def test_bad_actions_and_order_of_calls():
    venv = cavftc_v0.batched_env(num_envs=2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, venv.n_agents, 2)))
    _, info = venv.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 10, 2\)"):
        venv.step(np.zeros((2, 10)))
    with pytest.raises(ValueError, match="real numbers"):
        venv.step("go")
    bad = np.zeros((2, venv.n_agents, 2))
    b, i = np.argwhere(info["alive"])[0]
    bad[b, i, 1] = np.nan
    with pytest.raises(ValueError, match=rf"actions\[{b}, {i}\]: NaN"):
        venv.step(bad)
    absent = np.argwhere(~info["alive"])
    if len(absent):  # actions of slots that are not agents are ignored, even NaN
        ok = np.zeros((2, venv.n_agents, 2))
        ok[tuple(absent[0])] = np.nan
        venv.step(ok)


@pytest.mark.parametrize("fixed", [False, True])
def test_rewards_and_infos_of_an_episode_sum_to_J_and_the_energy_of_summarize(fixed):
    """The reward is J of (12) / M^2 (penalties off), and a joining vehicle's partial first step
    counts: on configs/reproduce.yaml, seed 688, the infos' energy was 755.95 kJ, short of
    summarize's 756.38 kJ, before the partial step was carried (the same with the physical limits:
    their governor, at M + speed_tolerance, never cuts the nominal loop's overshoots of this run)."""
    from cavenv.metrics import summarize
    from cavenv.rollout import rollout

    reward = {"delta_penalty": 0.0, "speeding_penalty": 0.0, "collision_penalty": 0.0}
    env = cavftc_v0.parallel_env("configs/reproduce.yaml", fixed_agents=fixed, reward=reward)
    env.reset(seed=688)
    R = E = J = 0.0
    while env.agents:
        _, rew, _, _, info = env.step({a: np.zeros(2) for a in env.agents})
        R += sum(rew.values())
        E += sum(i["energy_J"] for i in info.values())
        J += sum(i["objective"] for i in info.values())
    m = summarize(rollout(env.config, None, 688))
    assert m["energy_kJ"] == pytest.approx(756.38, abs=0.005)
    assert E / 1e3 == pytest.approx(m["energy_kJ"], rel=1e-12)
    assert J == pytest.approx(m["J"], rel=1e-12)
    assert R == pytest.approx(-J / env.config.speed_limit ** 2, rel=1e-12)


@pytest.mark.parametrize("kwargs, match", [({"max_cycles": 0}, "max_cycles"), ({"max_cycles": 2.5}, "max_cycles"),
                                           ({"fixed_agents": "yes"}, "fixed_agents"),
                                           ({"normalize_actions": 1}, "normalize_actions")])
def test_bad_parallel_env_options_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        cavftc_v0.parallel_env(**kwargs)


def test_get_state_and_set_state_continue_bit_for_bit():
    """A snapshot taken mid-run, set into a fresh env of the same config, continues exactly as the original
    does, across resets of rows; a snapshot of another size or with a missing entry is refused."""
    a = cavftc_v0.batched_env(num_envs=3, seed=5, **SHORT)
    a.reset()
    rng = np.random.default_rng(0)
    alive = np.ones((3, a.n_agents), bool)
    for _ in range(40):
        a.step(_random_actions(rng, alive, 2.0))
    snap = a.get_state()
    b = cavftc_v0.batched_env(num_envs=3, seed=99, **SHORT)  # another root seed: set_state replaces it
    b.set_state(snap)
    for _ in range(150):
        act = _random_actions(rng, alive, 2.0)
        oa, ra, ta, ua, ia = a.step(act)
        ob, rb, tb, ub, ib = b.step(act)
        for x, y in ((oa, ob), (ra, rb), (ta, tb), (ua, ub), (ia["reset"], ib["reset"])):
            np.testing.assert_array_equal(x, y)
    assert ia["reset"].any() or a.get_state()["episode"].max() > 0  # rows were reset on the way
    with pytest.raises(ValueError, match=r"missing \['root'\]"):
        b.set_state({k: v for k, v in snap.items() if k != "root"})
    with pytest.raises(ValueError, match=r"state\['episode'\]: shape \(3,\), expected \(2,\)"):
        cavftc_v0.batched_env(num_envs=2, seed=5, **SHORT).set_state(snap)
    with pytest.raises(RuntimeError, match="before reset"):
        cavftc_v0.batched_env(num_envs=2, seed=5, **SHORT).get_state()
