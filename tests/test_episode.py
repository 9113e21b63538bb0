"""The episode layer's compiled step settlement (cavenv.episode.settle_step) against the definitions
written out with numpy, and the env view's fast action path against the checked one."""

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
