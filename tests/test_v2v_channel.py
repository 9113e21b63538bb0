"""The V2V channel of (20): the ideal case bit for bit, drop rates, delays, range, ages, coupling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from cavenv import CAVConfig, cavftc_v0, rollout
from cavenv.observations import NEIGHBOUR_DIM, OWN_DIM
from cavenv.schedule import build_scenario
from cavenv.simulator import DRIVING, BatchScenario, SimParams, SimState, advance
from cavenv.v2v_channel import channel_parameters, link_delay

BASE = CAVConfig.from_dict({"horizon": 30.0, "v2v_range": 1e4,
                            "faults": [{"vehicle": 3, "onset": 4.0, "kind": "bias", "magnitude": -0.8}]})


def _run_steps(cfg: CAVConfig, seed: int = 1, steps: int = 1500):
    """States after every physics step of one scenario (single steps, so every arrival is seen)."""
    params = SimParams.from_config(cfg)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, np.random.default_rng(seed))])
    st = SimState.initial(params, batch)
    out = [st.copy()]
    zero = np.zeros((1, cfg.max_vehicles, 2))
    for _ in range(steps):
        st, _, _ = advance(params, batch, st, zero, 1)
        out.append(st)
    return out


def _episode(cfg: CAVConfig, seed: int = 0):
    env = cavftc_v0.parallel_env(cfg)
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    while env.agents:
        obs, rew, term, trunc, info = env.step({a: np.array([0.3, 0.0], np.float32) for a in env.agents})
        frames.append((obs, rew, term, trunc, info))
    return frames


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def test_zero_drops_and_zero_delay_reproduce_the_ideal_channel_bit_for_bit():
    lossless = BASE.replace(channel={"drop_model": "bernoulli", "drop_rate": 0.0})
    assert BASE.channel_ideal and not lossless.channel_ideal  # the second runs the channel code
    assert _same(_episode(BASE), _episode(lossless))
    a, b = rollout(BASE, None, 4), rollout(lossless.replace(channel={"coupling": "literal"}), None, 4)
    for name in ("X", "f_hat", "power", "xy", "status", "detected_at"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _link_samples(states, cfg):
    """(received, sent) flags over every directed link and step with both ends on the road."""
    got, sent = [], []
    N = cfg.max_vehicles
    for prev, st in zip(states[:-1], states[1:], strict=True):
        on = st.status[0] == DRIVING
        for i in range(N + 1):  # row N: the coordinator, always in range
            for j in range(N):
                if i == j or not on[j] or (i < N and not on[i]) or not (prev.status[0, j] == DRIVING):
                    continue
                sent.append(True)
                got.append(bool(st.rx_new[0, i, j]))
    return np.array(got), np.array(sent)


def test_bernoulli_drop_rate_matches_the_configured_one():
    p = 0.3
    cfg = BASE.replace(channel={"drop_model": "bernoulli", "drop_rate": p})
    got, _ = _link_samples(_run_steps(cfg), cfg)
    n = len(got)
    assert n > 50_000
    rate = 1.0 - got.mean()
    assert rate == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / n))  # 4 binomial standard errors


def test_gilbert_elliott_drops_in_bursts_at_the_configured_rate():
    p, burst = 0.3, 5.0
    cfg = BASE.replace(channel={"drop_model": "gilbert_elliott", "drop_rate": p, "burst_length": burst})
    states = _run_steps(cfg)
    got, _ = _link_samples(states, cfg)
    r = 1.0 / burst
    g = r * p / (1 - p)
    rho = 1 - g - r  # lag-one correlation of the chain: inflates the variance of the mean
    n_eff = len(got) * (1 - rho) / (1 + rho)
    assert 1.0 - got.mean() == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / n_eff))
    # runs of drops on the coordinator's links are the bad spells: geometric, mean `burst`
    N = cfg.max_vehicles
    runs = []
    for j in range(N):
        seq = [not st.rx_new[0, N, j] for prev, st in zip(states[:-1], states[1:], strict=True)
               if prev.status[0, j] == DRIVING and st.status[0, j] == DRIVING]
        length = 0
        for dropped in seq + [False]:
            if dropped:
                length += 1
            elif length:
                runs.append(length)
                length = 0
    runs = np.array(runs)
    assert len(runs) > 300
    assert runs.mean() == pytest.approx(burst, rel=5 * np.sqrt(1 - r) / np.sqrt(len(runs)) / 1.0 + 0.02)


def test_a_delayed_message_arrives_exactly_tau_later():
    tau = 5  # steps
    cfg = BASE.replace(channel={"delay": tau * BASE.dt})
    states = _run_steps(cfg, steps=800)
    checked = 0
    for k in range(tau + 1, len(states)):
        st, sent = states[k], states[k - tau]
        on_now, on_then = st.status[0] == DRIVING, sent.status[0] == DRIVING
        for i in range(cfg.max_vehicles):
            for j in range(cfg.max_vehicles):
                if i != j and on_now[i] and on_then[j] and on_then[i]:
                    assert st.rx_s[0, i, j] == k - tau
                    assert st.rx_new[0, i, j]
                    np.testing.assert_array_equal(st.rx_y[0, i, j], sent.Y[0, j])
                    checked += 1
    assert checked > 10_000


def test_random_delays_stay_within_their_bounds():
    lo, jitter = 2, 10
    cfg = BASE.replace(channel={"delay": lo * BASE.dt, "delay_jitter": jitter * BASE.dt})
    states = _run_steps(cfg, steps=800)
    # the drawn delays: uniform over lo .. lo + jitter steps
    cpar = channel_parameters(cfg)
    key = _scenario(cfg).key
    d = np.array([link_delay(cpar, key, s, 1, 2) for s in range(22_000)])
    counts = np.bincount(d - lo, minlength=jitter + 1)
    assert d.min() == lo and d.max() == lo + jitter
    assert stats.chisquare(counts).pvalue > 1e-3
    # what arrives: a newer message is never older than lo, and never beyond lo + jitter
    ages = np.array([k - st.rx_s[0, -1, j] for k, st in enumerate(states) for j in range(cfg.max_vehicles)
                     if st.rx_new[0, -1, j]])
    assert ages.min() == lo and ages.max() <= lo + jitter


def test_vehicles_out_of_range_do_not_hear_each_other():
    rng_m = 40.0
    cfg = BASE.replace(v2v_range=rng_m, channel={"drop_model": "bernoulli", "drop_rate": 0.0})
    params = SimParams.from_config(cfg)
    states = _run_steps(cfg, steps=600)
    far = near = 0
    for st in states[1:]:
        xy = params.inter.poses(np.asarray(_scenario(cfg).route), st.Y[0, :, 0], st.Y[0, :, 1])[:, :2]
        on = st.status[0] == DRIVING
        for i in np.flatnonzero(on):
            for j in np.flatnonzero(on):
                if i == j:
                    continue
                d = np.hypot(*(xy[i] - xy[j]))
                if d > rng_m + 1e-9:
                    assert not st.rx_new[0, i, j]
                    far += 1
                else:
                    assert st.rx_new[0, i, j]
                    near += 1
    assert far > 1000 and near > 100


def _scenario(cfg: CAVConfig, seed: int = 1):
    params = SimParams.from_config(cfg)
    return build_scenario(cfg, params.inter, np.random.default_rng(seed))


def test_observations_carry_the_message_age():
    cfg = BASE.replace(channel={"delay": 0.1})
    env = cavftc_v0.parallel_env(cfg)
    obs, _ = env.reset(seed=0)
    seen = 0
    for _ in range(40):
        obs, *_ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        for o in obs.values():
            slots = o[OWN_DIM:].reshape(cfg.n_neighbors, NEIGHBOUR_DIM)
            used = slots[:, -1] == 1.0
            np.testing.assert_allclose(slots[used, 6], 0.1, atol=1e-6)
            seen += used.sum()
    assert seen > 100


def test_batch_size_and_step_splitting_do_not_change_the_draws():
    cfg = BASE.replace(channel={"drop_model": "gilbert_elliott", "drop_rate": 0.2, "delay": 0.02,
                                "delay_jitter": 0.05},
                       noise={"process_accel": 0.05, "position": 0.01, "speed": 0.01},
                       diagnosis={"estimator": "kalman"})
    params = SimParams.from_config(cfg)
    scenarios = [build_scenario(cfg, params.inter, np.random.default_rng(s)) for s in range(40)]
    big = BatchScenario.stack(scenarios)  # B = 40 runs the parallel kernel
    dr = np.zeros((40, cfg.max_vehicles, 2))
    whole, _, _ = advance(params, big, SimState.initial(params, big), dr, 300)
    for b in (0, 17, 39):
        one = BatchScenario.stack([scenarios[b]])
        st = SimState.initial(params, one)
        for _ in range(3):
            st, _, _ = advance(params, one, st, dr[b:b + 1], 100)
        for name in ("X", "Y", "f_hat", "rx_s", "rx_y", "P"):
            assert np.array_equal(getattr(st, name)[0], getattr(whole, name)[b]), name


def test_literal_coupling_differs_from_hold_only_when_messages_are_lost():
    lossy = BASE.replace(channel={"drop_model": "bernoulli", "drop_rate": 0.5})
    hold = rollout(lossy, None, 2, stop_when_done=False)
    literal = rollout(lossy.replace(channel={"coupling": "literal"}), None, 2, stop_when_done=False)
    assert not np.array_equal(hold.X, literal.X)
    # in (20) read literally a lost message removes C_ij X_j but keeps -k_c p_dot_i: followers
    # are pulled back, so they are slower on average than with the held message
    followers = np.asarray(_scenario(BASE, 2).pred) >= 0
    on = hold.active[:, followers] & literal.active[:, followers]
    assert followers.any() and literal.X[:, followers, 2][on].mean() < hold.X[:, followers, 2][on].mean()


SEC_VII = {"demand": {"n_min": 3, "n_max": 12}, "horizon": 20.0,
           "channel": {"drop_model": "gilbert_elliott", "drop_rate": 0.2, "delay": 0.03, "delay_jitter": 0.04,
                       "beacon_period": 0.05, "coupling": "literal"},
           "noise": {"process_accel": 0.05, "position": 0.01, "speed": 0.01},
           "diagnosis": {"estimator": "kalman"}, "vehicle": {"air_drag": True}, "intersection": {"grade": 0.03}}


def test_everything_of_sec_vii_at_once_passes_the_pettingzoo_tests_with_random_n():
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    parallel_api_test(cavftc_v0.parallel_env(**SEC_VII), num_cycles=300)
    parallel_seed_test(lambda: cavftc_v0.parallel_env(**SEC_VII), num_cycles=100)
    sizes = set()
    for seed in range(6):
        env = cavftc_v0.parallel_env(**SEC_VII)
        env.reset(seed=seed)
        sizes.add(int(env.scenario.present.sum()))
        for _ in range(20):
            if not env.agents:
                break
            obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
            assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert len(sizes) > 1  # N differs between episodes (VII.A)
