"""Bad input to the environment and to rollout(): clear errors, and the env stays usable."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from cavenv import cavftc_v0, rollout
from cavenv.centralised import CentralisedEnv
from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput

SHORT = {"horizon": 20.0, "intersection": {"approach_length": 50.0, "exit_length": 10.0}}


def zeros(env):
    return {a: np.zeros(2, dtype=np.float32) for a in env.agents}


def physics_step(env) -> int:
    """The env's physics step, from its public global state (its last entry is t [s])."""
    return round(float(env.state()[-1]) / env.config.dt)


def snapshot(env):
    return physics_step(env), env.state(), list(env.agents)


def assert_unchanged_then_usable(env, before):
    k, state, agents = snapshot(env)
    assert k == before[0] and agents == before[2]
    np.testing.assert_array_equal(state, before[1])  # every X, the driving mask and t
    obs, rew, term, trunc, infos = env.step(zeros(env))  # a valid step afterwards works
    assert physics_step(env) == before[0] + env.config.substeps
    assert set(rew) >= set(before[2])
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


PER_AGENT_BAD = {
    "shape3": np.zeros(3),
    "shape1x2": np.zeros((1, 2)),
    "scalar": 1.0,
    "none": None,
    "ragged": [1.0, [2.0]],
    "string": "ab",
    "numeric_strings": ["1.0", "2.0"],
    "complex": np.array([1.0 + 1.0j, 0.0]),
    "object": np.array([1.0, 2.0], dtype=object),
}


@pytest.mark.parametrize("kind", sorted(PER_AGENT_BAD))
def test_bad_action_names_the_agent_the_shape_and_the_bounds(env, kind):
    agent = env.agents[-1]
    before = snapshot(env)
    with pytest.raises(ValueError) as info:
        env.step({**zeros(env), agent: PER_AGENT_BAD[kind]})
    msg = str(info.value)
    assert f"actions[{agent!r}]" in msg and "(2,)" in msg and "[-30.0, 30.0] m" in msg, msg
    assert_unchanged_then_usable(env, before)


@pytest.mark.parametrize("action", [[1, -2], (0.5, 0.25), np.array([1.0, 2.0], dtype=np.float16)])
def test_other_real_number_actions_are_accepted(env, action):
    agent = env.agents[0]
    a = cavftc_v0.parallel_env(SHORT)
    a.reset(seed=0)
    a.step(zeros(a))
    oa, ra, *_ = a.step({**zeros(a), agent: np.asarray(action, dtype=np.float64)})
    ob, rb, *_ = env.step({**zeros(env), agent: action})
    assert ra == rb
    np.testing.assert_array_equal(oa[agent], ob[agent])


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


def test_step_after_the_episode_is_over_raises_until_reset():
    e = cavftc_v0.parallel_env(SHORT)
    e.reset(seed=0)
    while e.agents:
        e.step(zeros(e))
    k = physics_step(e)
    for _ in range(2):
        with pytest.raises(RuntimeError, match=r"episode is over.*reset\(\)"):
            e.step({})
    assert physics_step(e) == k <= e.config.n_steps  # not advanced any further
    e.reset(seed=1)
    e.step(zeros(e))


# ---------------------------------------------------------------------- the AEC view
AEC_BAD = {"nan": np.array([np.nan, 0.0]), "shape3": np.zeros(3), "none": None, "string": "1.0",
           "numeric_strings": ["1.0", "2.0"]}


@pytest.mark.parametrize("kind", sorted(AEC_BAD))
@pytest.mark.parametrize("turn", ["first", "last"])
def test_aec_bad_action_raises_at_that_agents_turn_and_the_env_stays_usable(kind, turn):
    e = cavftc_v0.env(SHORT)
    e.reset(seed=0)
    agents = list(e.agents)
    assert len(agents) > 1
    ok = np.zeros(2, dtype=np.float32)
    if turn == "last":
        for _ in agents[:-1]:
            e.step(ok)
    agent = e.agent_selection
    with pytest.raises(ValueError, match=re.escape(f"actions[{agent!r}]")):
        e.step(AEC_BAD[kind])
    assert e.agent_selection == agent and physics_step(e.unwrapped) == 0  # nothing stored, nothing stepped
    e.step(ok)  # the same agent, now with a valid action
    if turn == "first":
        for _ in agents[1:]:
            e.step(ok)
    assert physics_step(e.unwrapped) == e.unwrapped.config.substeps  # one parallel step, the cycle completed
    for _agent in e.agent_iter(max_iter=10 * len(agents)):  # and the episode runs on
        _, reward, term, trunc, _ = e.last()
        assert np.isfinite(reward)
        e.step(None if term or trunc else ok)
    assert physics_step(e.unwrapped) > e.unwrapped.config.substeps


def test_aec_action_for_an_agent_that_is_done():
    e = cavftc_v0.env(SHORT)
    e.reset(seed=0)
    for _agent in e.agent_iter(max_iter=20_000):
        _, _, term, trunc, _ = e.last()
        if term or trunc:
            break
        e.step(np.zeros(2, dtype=np.float32))
    else:
        pytest.fail("no agent finished")
    agent = e.agent_selection
    with pytest.raises(ValueError, match=re.escape(f"actions[{agent!r}]: the agent is done")):
        e.step(np.zeros(2))
    assert e.agent_selection == agent
    e.step(None)  # the dead step PettingZoo expects works afterwards
    assert agent not in e.agents


# ---------------------------------------------------------------------- render before reset
@pytest.mark.parametrize("make", [lambda: cavftc_v0.parallel_env(SHORT, render_mode="rgb_array"),
                                  lambda: CentralisedEnv(SHORT, render_mode="rgb_array")],
                         ids=["parallel", "centralised"])
def test_render_before_reset_says_to_call_reset(make):
    e = make()
    with pytest.raises(RuntimeError, match=r"render\(\) before reset\(\)"):
        e.render()
    e.reset(seed=0)
    assert e.render().ndim == 3


def test_aec_render_before_reset_says_to_call_reset():
    e = cavftc_v0.env(SHORT, render_mode="rgb_array")
    with pytest.raises(AssertionError, match=r"reset\(\)"):  # PettingZoo's OrderEnforcingWrapper
        e.render()
    e.reset(seed=0)
    assert e.render().ndim == 3


# ---------------------------------------------------------------------- the centralised view
def test_centralised_time_limit_is_a_truncation_and_stepping_after_the_end_raises():
    env = CentralisedEnv(horizon=3.0, demand={"n_min": 4, "n_max": 4})
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape)
    ends = [env.step(zero)[2:4] for _ in range(30)]
    assert ends[:-1] == [(False, False)] * 29 and ends[-1] == (False, True)  # truncated, not terminated
    for _ in range(2):
        with pytest.raises(RuntimeError, match=r"episode is over.*reset\(\)"):
            env.step(zero)
    env.reset(seed=0)
    assert env.step(zero)[2:4] == (False, False)


@pytest.mark.parametrize("action", [np.full(20, "0"), np.zeros(20, dtype=complex), [None] * 20])
def test_centralised_refuses_actions_that_are_not_real_numbers(action):
    env = CentralisedEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real numbers"):
        env.step(action)
    env.step(np.zeros(env.action_space.shape))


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


# ---------------------------------------------------------------------- config values
def test_yaml_exponent_floats_are_floats(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("dt: 1e-2\ndecision_dt: 1E-1\nhorizon: 2.0e1\nvehicle: {kp: +5e-1, kd: 2e0}\n")
    assert CAVConfig.from_yaml(path) == CAVConfig(dt=0.01, decision_dt=0.1, horizon=20.0,
                                                  vehicle={"kp": 0.5, "kd": 2.0})


@pytest.mark.parametrize("text", ["dt: '1e-2'\n", "dt: 1e-2s\n", "dt: one\n"])
def test_yaml_strings_stay_strings(tmp_path, text):
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match="dt: expected a number"):
        CAVConfig.from_yaml(path)


def test_numpy_scalars_count_as_the_python_numbers_they_stand_for():
    cfg = CAVConfig(dt=np.float32(0.01), horizon=np.int64(50), n_neighbors=np.int32(3),
                    vehicle={"air_drag": np.bool_(True), "kp": np.float16(0.5)},
                    demand={"n_min": np.int64(2), "n_max": np.uint8(5),
                            "turn_probs": tuple(np.array([0.6, 0.2, 0.2], dtype=np.float32))},
                    faults=[{"vehicle": np.int64(1), "onset": np.float64(2.5)}])
    plain = CAVConfig(dt=0.01, horizon=50.0, n_neighbors=3, vehicle={"air_drag": True, "kp": 0.5},
                      demand={"n_min": 2, "n_max": 5, "turn_probs": (0.6, 0.2, 0.2)},
                      faults=[{"vehicle": 1, "onset": 2.5}])
    assert cfg == plain and cfg.config_hash() == plain.config_hash()
    assert type(cfg.horizon) is float and type(cfg.n_neighbors) is int and type(cfg.vehicle.air_drag) is bool
    assert json.loads(json.dumps(cfg.to_dict())) == plain.to_dict()


@pytest.mark.parametrize(("data", "field"), [
    ({"dt": np.bool_(True)}, "dt"),
    ({"n_neighbors": np.float64(3.0)}, "n_neighbors"),
    ({"n_neighbors": np.float32(3.0)}, "n_neighbors"),
    ({"dt": np.complex128(0.01)}, "dt"),
    ({"vehicle": {"air_drag": np.int64(1)}}, "vehicle.air_drag"),
    ({"dt": np.float32("nan")}, "dt"),
])
def test_numpy_scalars_follow_the_same_type_rules(data, field):
    with pytest.raises(ValueError, match=f"^{re.escape(field)}: "):
        CAVConfig.from_dict(data)


@pytest.mark.parametrize(("text", "problem"), [
    ("dt: [0.01, 0.02\nhorizon: 10\n", "line 2"),
    ("dt: !!python/object/apply:os.system ['true']\n", "no tags such as !!python"),
    ("vehicle:\n\tkp: 1\n", "line 2"),
])
def test_invalid_yaml_names_the_file_and_the_place(tmp_path, text, problem):
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: not valid YAML") as info:
        CAVConfig.from_yaml(path)
    assert problem in str(info.value)


def test_config_errors_in_a_yaml_file_name_the_file(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("dt: -1\n")
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: dt: -1.0 s is out of range"):
        cavftc_v0.parallel_env(path)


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
