"""Bad input to the environment and to rollout(): clear errors, and the env stays usable."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import cavftc_v0, rollout
from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput

SHORT = {"horizon": 20.0, "intersection": {"approach_length": 50.0, "exit_length": 10.0}}


def zeros(env):
    return {a: np.zeros(2, dtype=np.float32) for a in env.agents}


def snapshot(env):
    st = env._state
    return st.k, st.X.copy(), st.status.copy(), list(env.agents)


def assert_unchanged_then_usable(env, before):
    k, X, status, agents = snapshot(env)
    assert k == before[0] and agents == before[3]
    np.testing.assert_array_equal(X, before[1])
    np.testing.assert_array_equal(status, before[2])
    obs, rew, term, trunc, infos = env.step(zeros(env))  # a valid step afterwards works
    assert env._state.k == before[0] + env.config.substeps
    assert set(rew) >= set(before[3])
    assert all(np.isfinite(r) for r in rew.values())


@pytest.fixture()
def env():
    e = cavftc_v0.parallel_env(SHORT)
    e.reset(seed=0)
    e.step(zeros(e))
    return e


def _first(env):
    return env.agents[0]


BAD_ACTIONS = {
    "nan": lambda a: {a: np.array([np.nan, 0.0])},
    "inf": lambda a: {a: np.array([0.0, np.inf])},
    "-inf": lambda a: {a: np.array([-np.inf, -np.inf])},
    "shape3": lambda a: {a: np.zeros(3)},
    "shape1x2": lambda a: {a: np.zeros((1, 2))},
    "scalar": lambda a: {a: 1.0},
    "none": lambda a: {a: None},
    "string": lambda a: {a: "ab"},
    "ragged": lambda a: {a: [1.0, [2.0]]},
    "unknown_agent": lambda a: {"cav_99": np.zeros(2)},
    "not_a_name": lambda a: {0: np.zeros(2)},
}


@pytest.mark.parametrize("kind", sorted(BAD_ACTIONS))
def test_bad_action_raises_value_error_and_leaves_env_unchanged(env, kind):
    before = snapshot(env)
    with pytest.raises(ValueError, match="actions"):
        env.step(BAD_ACTIONS[kind](_first(env)))
    assert_unchanged_then_usable(env, before)


def test_one_bad_action_among_good_ones(env):
    before = snapshot(env)
    actions = zeros(env)
    actions[env.agents[-1]] = np.array([np.nan, 1.0])
    with pytest.raises(ValueError, match=env.agents[-1]):
        env.step(actions)
    assert_unchanged_then_usable(env, before)


@pytest.mark.parametrize("actions", [[np.zeros(2)], (np.zeros(2),), np.zeros((10, 2)), None, "cav_0"])
def test_non_dict_actions(env, actions):
    before = snapshot(env)
    with pytest.raises(ValueError, match="dict"):
        env.step(actions)
    assert_unchanged_then_usable(env, before)


def test_action_for_an_agent_that_has_left():
    e = cavftc_v0.parallel_env(SHORT)
    e.reset(seed=0)
    gone = None
    for _ in range(300):
        _, _, term, _, _ = e.step(zeros(e))
        done = [a for a, t in term.items() if t]
        if done:
            gone = done[0]
            break
    assert gone is not None and gone not in e.agents
    if not e.agents:
        pytest.skip("the last agent left at the same step")
    before = snapshot(e)
    with pytest.raises(ValueError, match="not on the road"):
        e.step({**zeros(e), gone: np.zeros(2)})
    assert_unchanged_then_usable(e, before)


def test_action_for_an_agent_not_yet_entered():
    e = cavftc_v0.parallel_env({**SHORT, "demand": {"mode": "poisson", "rate": 0.05, "n_min": 1, "n_max": 6}})
    e.reset(seed=1)
    waiting = [a for a in e.possible_agents if a not in e.agents]
    assert waiting
    before = snapshot(e)
    with pytest.raises(ValueError, match="not on the road"):
        e.step({waiting[0]: np.zeros(2)})
    assert_unchanged_then_usable(e, before)


def test_missing_actions_mean_zero():
    a = cavftc_v0.parallel_env(SHORT)
    b = cavftc_v0.parallel_env(SHORT)
    a.reset(seed=5)
    b.reset(seed=5)
    oa, ra, *_ = a.step({})
    ob, rb, *_ = b.step(zeros(b))
    assert ra == rb
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])


def test_step_before_reset():
    e = cavftc_v0.parallel_env(SHORT)
    with pytest.raises(RuntimeError, match="reset"):
        e.step({})
    e.reset(seed=0)
    e.step(zeros(e))


@pytest.mark.parametrize("mode", ["rgb", "ansi", "", 3])
def test_bad_render_mode(mode):
    with pytest.raises(ValueError, match="render_mode"):
        cavftc_v0.parallel_env(render_mode=mode)


def test_render_without_mode_returns_none(env):
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"horizon": -1.0}, "horizon"),
    ({"dt": "fast"}, "dt"),
    ({"horizn": 10.0}, "horizn"),
    ({"decision_dt": 0.015}, "decision_dt"),
    ({"vehicle": {"kp": float("nan")}}, "vehicle.kp"),
    ({"faults": [{"vehicle": 50}]}, "faults[0].vehicle"),
])
def test_bad_config_overrides(kwargs, field):
    with pytest.raises(ValueError) as info:
        cavftc_v0.parallel_env(**kwargs)
    assert field in str(info.value)
    with pytest.raises(ValueError):
        cavftc_v0.env(**kwargs)


@pytest.mark.parametrize("config", [42, ["horizon"], "/nonexistent/dir/cfg.yaml"])
def test_bad_config_argument(config):
    with pytest.raises((ValueError, FileNotFoundError)):
        cavftc_v0.parallel_env(config)


def test_unknown_agent_in_space_lookup(env):
    with pytest.raises(ValueError, match="unknown agent"):
        env.observation_space("cav_99")
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("robot")


# ---------------------------------------------------------------------- rollout controllers
class Const:
    """A controller returning a fixed array every step."""

    def __init__(self, value, name="const"):
        self.value = value
        self.name = name

    def reset(self, config, seed=None):
        self.n = config.max_vehicles

    def act(self, obs: ControllerInput):
        return self.value(self.n) if callable(self.value) else self.value


ROLL = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 3}, "horizon": 2.0})


@pytest.mark.parametrize("value", [
    lambda n: np.full((n, 2), np.nan),
    lambda n: np.where(np.arange(2 * n).reshape(n, 2) == 3, np.inf, 0.0),
    lambda n: np.zeros((n, 3)),
    lambda n: np.zeros(2 * n),
    lambda n: np.zeros((n + 1, 2)),
    lambda n: np.zeros((2, n)) if n != 2 else np.zeros((3, 3)),
])
def test_rollout_rejects_bad_controller_output_naming_the_controller(value):
    with pytest.raises(ValueError, match=r"my_ctrl\.act"):
        rollout(ROLL, Const(value, "my_ctrl"), seed=0)


def test_rollout_reports_which_rows_are_not_finite():
    def bad(n):
        out = np.zeros((n, 2))
        out[1, 0] = np.nan
        return out
    with pytest.raises(ValueError, match=r"\[1\]"):
        rollout(ROLL, Const(bad, "rows"), seed=0)


def test_rollout_bad_config():
    with pytest.raises(ValueError, match="horizon"):
        rollout({"horizon": 0.0}, None, 0)


def test_rollout_bounds_delta_r_like_the_env():
    m = ROLL.max_delta_r
    try:
        tr = rollout(ROLL, Const(lambda n: np.full((n, 2), 100.0 * m), "big"), seed=0)
    except ValueError:
        return  # rejecting it is consistent too
    dr = (tr.r - tr.r_nominal)[tr.active]
    assert np.abs(dr).max() <= m + 1e-9
