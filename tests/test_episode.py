"""The episode layer's compiled step settlement (cavenv.episode.settle_step) against the definitions
written out with numpy, its single-scenario step (one compiled call) against the calls it fuses, and the
env view's fast action path against the checked one."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cavenv.cavftc_v0 import parallel_env
from cavenv.config import make_config
from cavenv.episode import ADDITIVE, REWARD_COLUMNS, empty_carry, reward_weights, settle_step
from cavenv.simulator import (
    A_CRASHED_NOW,
    A_EXITED_NOW,
    A_MAX_DECEL,
    A_MIN_DIST,
    CRASHED,
    DRIVING,
    EXITED,
    N_ACC,
    WAITING,
)


def reference(acc, status_before, status, carry, carrying, weights):
    """The module docstring's three steps, one array operation each."""
    acc, carry = acc.copy(), carry.copy()
    if carrying:
        acc[..., ADDITIVE] += carry[..., ADDITIVE]
        acc[..., A_MIN_DIST] = np.minimum(acc[..., A_MIN_DIST], carry[..., A_MIN_DIST])
        acc[..., A_MAX_DECEL] = np.maximum(acc[..., A_MAX_DECEL], carry[..., A_MAX_DECEL])
    entered = (status_before == WAITING) & (status != WAITING)
    if entered.any() or carrying:
        carry[..., ADDITIVE] = np.where(entered[..., None], acc[..., ADDITIVE], 0.0)
        carry[..., A_MIN_DIST] = np.where(entered, acc[..., A_MIN_DIST], np.inf)
        carry[..., A_MAX_DECEL] = np.where(entered, acc[..., A_MAX_DECEL], 0.0)
    rewards = acc[..., REWARD_COLUMNS] @ weights
    terminated = (acc[..., A_EXITED_NOW] > 0) | (acc[..., A_CRASHED_NOW] > 0)
    return acc, carry, rewards, terminated, bool(entered.any())


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), carrying=st.booleans(), B=st.integers(1, 4), N=st.integers(1, 6))
def test_settle_step_is_the_definition_written_with_numpy(seed, carrying, B, N):
    rng = np.random.default_rng(seed)
    acc = rng.uniform(0.0, 5.0, (B, N, N_ACC))
    acc[..., A_EXITED_NOW] = rng.random((B, N)) < 0.2
    acc[..., A_CRASHED_NOW] = rng.random((B, N)) < 0.2
    statuses = np.array([WAITING, DRIVING, EXITED, CRASHED], dtype=np.int8)
    before, after = statuses[rng.integers(0, 4, (B, N))], statuses[rng.integers(0, 4, (B, N))]
    carry = empty_carry((B, N)) if not carrying else rng.uniform(0.0, 5.0, (B, N, N_ACC))
    weights = reward_weights(make_config())
    want = reference(acc, before, after, carry, carrying, weights)
    rewards, terminated = np.empty((B, N)), np.empty((B, N), dtype=np.bool_)
    got_acc, got_carry = acc.copy(), carry.copy()
    now = settle_step(got_acc, before, after, got_carry, carrying, weights, rewards, terminated)
    np.testing.assert_array_equal(got_acc, want[0])
    np.testing.assert_array_equal(got_carry, want[1])
    np.testing.assert_allclose(rewards, want[2], rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(terminated, want[3])
    assert now == want[4]


def test_a_vehicle_entering_mid_step_carries_its_partial_step_into_the_next():
    acc = np.zeros((1, 2, N_ACC))
    acc[0, 1, ADDITIVE] = 2.0
    acc[0, :, A_MIN_DIST] = [7.0, 3.0]
    carry = empty_carry((1, 2))
    before = np.array([[DRIVING, WAITING]], dtype=np.int8)
    after = np.array([[DRIVING, DRIVING]], dtype=np.int8)
    weights = reward_weights(make_config())
    r, t = np.empty((1, 2)), np.empty((1, 2), dtype=np.bool_)
    assert settle_step(acc, before, after, carry, False, weights, r, t)
    assert (carry[0, 1, ADDITIVE] == 2.0).all() and carry[0, 1, A_MIN_DIST] == 3.0
    assert (carry[0, 0, ADDITIVE] == 0.0).all() and carry[0, 0, A_MIN_DIST] == np.inf
    nxt = np.zeros((1, 2, N_ACC))
    nxt[0, :, A_MIN_DIST] = 5.0
    assert not settle_step(nxt, after, after, carry, True, weights, r, t)
    assert (nxt[0, 1, ADDITIVE] == 2.0).all() and nxt[0, 1, A_MIN_DIST] == 3.0  # added, the closer distance
    assert (nxt[0, 0, ADDITIVE] == 0.0).all() and nxt[0, 0, A_MIN_DIST] == 5.0
    assert (carry[..., ADDITIVE] == 0.0).all() and (carry[..., A_MIN_DIST] == np.inf).all()  # emptied


def test_actions_in_any_key_order_and_type_step_the_same():
    """The fast path (one action per live agent, in bounds) and the checked path (clipping) give the
    same step, for a dict in the agents' order, reversed, and of lists."""
    envs = [parallel_env("configs/reproduce.yaml") for _ in range(3)]
    for e in envs:
        e.reset(seed=5)
    bound = float(envs[0].action_space("cav_0").high[0])
    rng = np.random.default_rng(0)
    clipped = 0
    while envs[0].agents:
        acts = {a: rng.uniform(-1.2, 1.2, 2) * bound for a in envs[0].agents}  # some beyond the bound: clipped
        clipped += any(np.abs(v).max() > bound for v in acts.values())
        out = [envs[0].step(acts), envs[1].step(dict(reversed(list(acts.items())))),
               envs[2].step({a: v.tolist() for a, v in acts.items()})]
        for o in out[1:]:
            assert all(list(o[j]) == list(out[0][j]) for j in range(5))
            for a in out[0][0]:
                np.testing.assert_array_equal(o[0][a], out[0][0][a])
                assert o[1][a] == out[0][1][a] and o[4][a] == out[0][4][a]
    assert clipped > 10


def _step_one_by_one(params, batch, state, dr, carry, carrying, weights, scale, presence):
    """The env step as separate calls: the kernel and settlement (advance_env_step), the observations
    (build_observations, rounded to float32, scaled, the presence column) and the info table."""
    from cavenv.episode import advance_env_step, info_table
    from cavenv.observations import build_observations, obs_dim, route_geometry

    cfg, v = params.cfg, params.cfg.vehicle
    state, acc, rewards, terminated, carrying = advance_env_step(params, batch, state, dr, cfg.substeps, carry,
                                                                 carrying, weights)
    N = batch.present.shape[1]
    work, pose = np.zeros((N, obs_dim(cfg))), np.zeros((N, 3))
    rx_s, rx_y = ((state.rx_s[0, :-1], state.rx_y[0, :-1]) if state.rx_s.shape[1]
                  else (np.zeros((0, 0), dtype=np.int64), np.zeros((0, 0, 4))))
    build_observations(state.Y[0], state.status[0], batch.route[0], params.inter.table, batch.phases[0],
                       batch.pred[0], state.f_hat[0], state.detected[0], state.k, cfg.dt, v.kp, v.kd, v.kc,
                       cfg.n_neighbors, cfg.v2v_range, rx_s, rx_y, cfg.channel.max_age, *route_geometry(cfg), work,
                       pose)
    obs = work.astype(np.float32)
    if scale is not None:
        obs /= scale
    if presence:
        driving = state.status[0] == DRIVING
        obs = np.concatenate([np.where(driving[:, None], obs, np.float32(0.0)),
                              driving[:, None].astype(np.float32)], axis=1)
    info = info_table(acc[0], state.X[0], state.status[0], pose, np.zeros((N, 16)))
    return state, carrying, obs, acc, rewards, terminated, info


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lossy=st.booleans(), scaled=st.booleans(), presence=st.booleans(),
       substeps=st.sampled_from([1, 10]), version=st.sampled_from([0, 1]))
def test_the_single_scenario_step_is_the_env_step_made_of_separate_calls(seed, lossy, scaled, presence, substeps,
                                                                         version):
    """cavenv.episode.SingleScenarioStep (one compiled call) against the calls it fuses, bit for bit, over
    whole episodes with random increments, on the ideal and a lossy, delayed, noisy channel, for both
    observation versions."""
    from cavenv.episode import SingleScenarioStep
    from cavenv.geometry import C_LTOT
    from cavenv.observations import observation_scale
    from cavenv.schedule import build_scenario
    from cavenv.simulator import BatchScenario, SimParams, SimState

    overrides = {"decision_dt": 0.01 * substeps, "horizon": 30.0, "observation_version": version}
    if lossy:
        overrides.update(channel={"drop_model": "bernoulli", "drop_rate": 0.3, "delay": 0.03},
                         noise={"position": 0.05, "speed": 0.05})
    cfg = make_config(**overrides)
    params = SimParams.from_config(cfg)
    rng = np.random.default_rng(seed)
    batch = BatchScenario.stack([build_scenario(cfg, params.inter, rng)])
    weights = reward_weights(cfg)
    longest = float(params.inter.table[:, C_LTOT].max())
    scale = observation_scale(cfg, longest).astype(np.float32) if scaled else None
    fused, separate = SimState.initial(params, batch), SimState.initial(params, batch)
    carry_f, carry_s = empty_carry((1, cfg.max_vehicles)), empty_carry((1, cfg.max_vehicles))
    carrying_f = carrying_s = False
    core = SingleScenarioStep(params, batch, fused, cfg.substeps, weights, scale, presence)
    while fused.k < cfg.n_steps and (fused.status[0] <= DRIVING).any():
        dr = rng.uniform(-cfg.max_delta_r, cfg.max_delta_r, (1, cfg.max_vehicles, 2))
        fused, carrying_f, obs = core.step(fused, dr, carry_f, carrying_f)
        separate, carrying_s, obs_s, acc, rewards, terminated, info = _step_one_by_one(
            params, batch, separate, dr, carry_s, carrying_s, weights, scale, presence)
        assert fused.k == separate.k and carrying_f == carrying_s
        for mine, theirs in zip(fused.arrays(), separate.arrays(), strict=True):
            np.testing.assert_array_equal(mine, theirs)
        np.testing.assert_array_equal(obs, obs_s)
        assert obs.dtype == np.float32
        np.testing.assert_array_equal(core.acc, acc)
        np.testing.assert_array_equal(core.rewards, rewards)
        np.testing.assert_array_equal(core.terminated, terminated)
        np.testing.assert_array_equal(core.info, info)
        np.testing.assert_array_equal(carry_f, carry_s)
        np.testing.assert_array_equal(core.observe(fused), obs_s)
