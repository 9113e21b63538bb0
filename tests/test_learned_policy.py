"""The shipped policies (cloned from the CBF-QP; PPO): load without torch or pickle and run as controllers
(no 'rl' extra needed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import rollout, summarize
from cavenv.config import CAVConfig
from cavftc.controllers.learned import PPO_POLICY, SHIPPED_POLICY, LearnedPolicy, hold_margin
from cavftc.controllers.registry import PPO_FILES

ROOT = Path(__file__).resolve().parent.parent


# every shipped policy file, the preset that trained it, its trainer and whether it reads controller-side features
SHIPPED = [(SHIPPED_POLICY, "train/cloning.yaml", "behaviour cloning of cbf_qp with DAgger", True)] + [
    (PPO_POLICY.with_name(PPO_FILES[name]), f"train/{preset}.yaml", "stable-baselines3 PPO", False)
    for name, preset in (("learned_ppo", "default"), ("learned_ppo_no_cloning", "ablation_no_cloning"),
                         ("learned_ppo_equal_blame", "ablation_equal_blame"),
                         ("learned_ppo_no_route_features", "ablation_no_route_features"))]


def test_every_policy_file_is_registered():
    files = {p.name for p in SHIPPED_POLICY.parent.glob("*.npz")}
    assert files == {path.name for path, *_ in SHIPPED}


@pytest.mark.parametrize("path, trainer, route", [(path, trainer, route) for path, _, trainer, route in SHIPPED])
def test_the_shipped_policies_are_plain_arrays_and_small(path, trainer, route):
    assert path.exists(), f"{path} is missing"
    assert path.stat().st_size < 300_000
    with np.load(path, allow_pickle=False) as z:
        assert all(z[name].dtype != object for name in z.files)
        meta = json.loads(str(z["meta"]))
    assert meta["trainer"] == trainer and meta["samples"] > 0
    assert {"speedup", "deadzone"} <= set(meta["action_map"]) <= {"speedup", "deadzone", "brake_decel"}
    assert LearnedPolicy.load(path).route_features is route


@pytest.mark.parametrize("path, preset", [(path, preset) for path, preset, *_ in SHIPPED])
def test_each_shipped_policy_was_trained_by_its_preset(path, preset):
    """The training config a shipped file records is its preset's (defaults filled in): a changed recipe
    needs the file retrained."""
    from cavftc.presets import preset_path
    from cavftc.training.train_config import TrainConfig

    recorded = TrainConfig.from_dict(LearnedPolicy.load(path).meta["train_config"])
    assert recorded.to_dict() == TrainConfig.from_yaml(preset_path(preset)).to_dict()


def test_the_shipped_policy_runs_without_torch():
    """In a fresh interpreter: load the policy and drive one short episode; torch never imported."""
    code = ("import sys\n"
            "from cavenv import rollout, summarize\n"
            "from cavftc.controllers.learned import LearnedPolicy\n"
            "pol = LearnedPolicy.shipped()\n"
            "cfg = pol.meta['train_config']['env']\n"
            "from cavenv.config import CAVConfig\n"
            "s = summarize(rollout(CAVConfig.from_dict({**cfg, 'horizon': 5.0}), pol, 3))\n"
            "assert s['vehicles'] >= 1\n"
            "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules, 'torch was imported'\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr


def test_the_shipped_policy_drives_its_training_plant_like_a_controller():
    pol = LearnedPolicy.shipped()
    cfg = CAVConfig.from_dict({**pol.meta["train_config"]["env"], "horizon": 20.0})
    traj = rollout(cfg, pol, seed=11)
    s = summarize(traj)
    assert s["vehicles"] == 10 and np.isfinite(s["J"])
    # it acts: its set-points differ from the nominal controller's somewhere
    nominal = rollout(cfg, None, seed=11)
    assert not np.array_equal(traj.X, nominal.X)


def test_the_shipped_policy_drives_the_paper_example_on_its_slow_loop():
    """configs/reproduce.yaml (k_p = 0.25, k_d = 1, the loop's lead 53.6 m against the paper defaults'
    26.8 m), seed 688: every car across, none crashed (the policy trained on the paper's loop alone held
    every car at a standstill from t = 0 and crashed 4); measured mean speed / M 0.83."""
    from cavenv.config import make_config

    cfg = make_config(ROOT / "configs" / "reproduce.yaml").replace(max_delta_r=1000.0)
    s = summarize(rollout(cfg, LearnedPolicy.shipped(), seed=688))
    assert s["collisions"] == 0 and s["exited"] == s["vehicles"] == 10
    assert s["mean_speed_ratio"] > 0.75


def _constant_policy(cfg, a):
    """A policy whose output is ``a`` whatever it observes (zero weights, bias a)."""
    from cavenv.geometry import C_LTOT, Intersection
    from cavftc.controllers.learned import observation_scale

    scale = observation_scale(cfg, float(Intersection(cfg.intersection).table[:, C_LTOT].max()))
    return LearnedPolicy([(np.zeros((4, len(scale))), np.zeros(4)), (np.zeros((1, 4)), np.array([a]))], scale,
                         {"action_map": {"speedup": 5.0, "deadzone": 0.5}})


def test_a_full_brake_holds_a_stopped_car_still_for_60_s():
    """a = -1 held: the car brakes (at the plant's limit, no further) to a standstill and stays
    there while r* runs on for a minute (before the hold margin it crept at 0.27 m/s)."""
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 70.0, "max_delta_r": 1000.0,
                               "intersection": {"approach_length": 400.0}})
    _, sc = single_vehicle(cfg, "S", "straight")
    pol = _constant_policy(cfg, -1.0)
    tr = rollout(cfg, pol, 0, scenario=sc)
    v, p = tr.X[:, 0, 2], tr.X[:, 0, 0]
    stop = int(np.argmax(v == 0.0))
    assert v[stop] == 0.0 and tr.t[stop] < 5.0  # 13.4 m/s at up to 9 m/s^2
    assert tr.t[-1] - tr.t[stop] >= 60.0
    assert p[-1] - p[stop] < 0.01  # displacement < 1 cm over the minute
    assert summarize(tr)["max_decel_mps2"] <= cfg.vehicle.max_brake + 1e-9
    assert hold_margin(cfg) > cfg.speed_limit * cfg.decision_dt  # r* moves at least M dt per decision step
