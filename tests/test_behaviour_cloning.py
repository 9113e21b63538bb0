"""Behaviour cloning of the CBF-QP (training.behaviour_cloning): the labels invert the action map, a run
is reproducible and resumable, and its policy runs as a controller."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch", reason="needs the 'rl' extra (torch)")

from cavenv.rollout import rollout  # noqa: E402
from controllers.learned import ActionMap, LearnedPolicy  # noqa: E402
from training.behaviour_cloning import label_actions, train_cloning  # noqa: E402
from training.train_config import TrainConfig  # noqa: E402

TINY = {"method": "cloning", "seed": 1, "speedup": 5.0, "deadzone": 0.3,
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
    tr = rollout(cfg.cav_config, policy, seed=3)
    assert tr.t[-1] > 0.0
    other = TrainConfig.from_dict({**TINY, "seed": 2})
    with pytest.raises(ValueError, match="another config"):
        train_cloning(other, tmp_path / "a", progress=False)


@pytest.mark.parametrize("bad, match", [({"cloning": {"epochs": 0}}, "cloning.epochs"),
                                        ({"cloning": {"hidden": []}}, "cloning.hidden"),
                                        ({"cloning": {"teachers": 3}}, "teachers"),
                                        ({"method": "imitation"}, "method")])
def test_bad_cloning_config_names_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig.from_dict({**TINY, **bad})


def test_a_policy_with_a_bad_route_features_flag_is_refused():
    with pytest.raises(ValueError, match="route_features"):
        LearnedPolicy([(np.zeros((1, 3)), np.zeros(1))], np.ones(3),
                      {"action_map": {"speedup": 1.0, "deadzone": 0.0}, "route_features": "yes"})
