"""Tests of cavenv.config: paper defaults, (de)serialisation, hashing, validation messages."""

from __future__ import annotations

import dataclasses
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cavenv.config import (
    CAVConfig,
    DemandConfig,
    FaultConfig,
    VehicleConfig,
    make_config,
)

REPO = Path(__file__).resolve().parents[1]

# A config far from the defaults in every group, used for round trips.
RICH = {
    "dt": 0.005,
    "decision_dt": 0.05,
    "horizon": 42.0,
    "delta": 2.5,
    "speed_limit": 11.0,
    "n_neighbors": 3,
    "vehicle": {"kp": 2.0, "kd": 3.0, "kc": 0.0},
    "intersection": {"lanes": 2, "lane_width": 3.2},
    "demand": {"mode": "poisson", "rate": 0.2, "n_min": 1, "n_max": 30, "turn_probs": [0.5, 0.25, 0.25]},
    "reward": {"delta_penalty": 3.0},
    "faults": [
        {"vehicle": 3, "onset": 7.5, "kind": "ramp", "magnitude": -1.0, "duration": 2.0},
        {"vehicle": 4, "onset": 1.0, "kind": "loss_of_effectiveness", "magnitude": 0.3},
    ],
}


# ---------------------------------------------------------------------- defaults
def test_defaults_are_the_papers_example():
    cfg = CAVConfig()
    assert cfg.demand.n_min == 10 and cfg.demand.n_max == 10
    assert cfg.max_vehicles == 10
    assert cfg.dt == 0.01
    assert cfg.horizon == 100.0
    assert cfg.n_steps == 10_000  # "10000 sample points which equals 100 seconds"
    assert cfg.delta == 1.8
    assert cfg.speed_limit == pytest.approx(13.4112, abs=1e-12)
    assert cfg.speed_limit == pytest.approx(30 * 1609.344 / 3600, abs=1e-12)
    assert cfg.faults == ()
    assert cfg.demand.mode == "batch"
    assert cfg.substeps == 10  # decision_dt 0.1 s / dt 0.01 s


def test_paper_preset_yaml():
    cfg = CAVConfig.from_yaml(REPO / "configs" / "paper.yaml")
    assert cfg.demand.n_min == cfg.demand.n_max == 10
    assert cfg.speed_limit == pytest.approx(13.4112)
    assert len(cfg.faults) == 1
    fc = cfg.faults[0]
    assert (fc.kind, fc.magnitude) == ("bias", -0.5)


@pytest.mark.parametrize("name", ["paper.yaml", "fault_free.yaml", "poisson.yaml"])
def test_presets_load_and_round_trip(name):
    cfg = CAVConfig.from_yaml(REPO / "configs" / name)
    assert CAVConfig.from_dict(cfg.to_dict()) == cfg


def test_substeps_and_n_steps():
    cfg = CAVConfig(dt=0.005, decision_dt=0.05, horizon=3.0)
    assert cfg.substeps == 10
    assert cfg.n_steps == 600
    # 0.3 / 0.1 is 2.9999999999999996 in floating point: still a multiple
    assert CAVConfig(dt=0.1, decision_dt=0.3, horizon=99.9).substeps == 3


def test_horizon_must_be_a_multiple_of_decision_dt():
    with pytest.raises(ValueError, match="^horizon: 0.15 s is not a multiple of decision_dt"):
        CAVConfig(horizon=0.15)


# ---------------------------------------------------------------------- round trips
def test_dict_round_trip_defaults():
    cfg = CAVConfig()
    assert CAVConfig.from_dict(cfg.to_dict()) == cfg


def test_dict_round_trip_rich():
    cfg = CAVConfig.from_dict(RICH)
    assert cfg.dt == 0.005 and cfg.vehicle.kd == 3.0 and cfg.intersection.lanes == 2
    assert cfg.demand.turn_probs == (0.5, 0.25, 0.25)
    assert cfg.faults[0] == FaultConfig(vehicle=3, onset=7.5, kind="ramp", magnitude=-1.0, duration=2.0)
    back = CAVConfig.from_dict(cfg.to_dict())
    assert back == cfg
    assert back.config_hash() == cfg.config_hash()


def test_to_dict_is_plain_json():
    d = CAVConfig.from_dict(RICH).to_dict()
    assert json.loads(json.dumps(d)) == d
    assert isinstance(d["demand"]["turn_probs"], list)
    assert isinstance(d["faults"], list) and isinstance(d["faults"][0], dict)
    assert d["vehicle"]["kp"] == 2.0


def test_yaml_round_trip(tmp_path):
    cfg = CAVConfig.from_dict(RICH)
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    assert CAVConfig.from_yaml(path) == cfg
    assert CAVConfig.from_yaml(str(path)) == cfg


def test_yaml_handwritten(tmp_path):
    path = tmp_path / "hand.yaml"
    path.write_text("horizon: 20.0\nvehicle:\n  kp: 3\n  kd: 4.0\nfaults:\n"
                    "  - {vehicle: 2, onset: 1.5, kind: stop}\n")
    cfg = CAVConfig.from_yaml(path)
    assert cfg.horizon == 20.0
    assert cfg.vehicle.kp == 3.0 and isinstance(cfg.vehicle.kp, float)
    assert cfg.faults == (FaultConfig(vehicle=2, onset=1.5, kind="stop"),)
    assert cfg.demand == DemandConfig()


def test_yaml_empty_file_gives_defaults(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    assert CAVConfig.from_yaml(path) == CAVConfig()


def test_yaml_non_mapping_top_raises(tmp_path):
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="mapping"):
        CAVConfig.from_yaml(path)


def test_yaml_unknown_key_raises(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("horizn: 20.0\n")
    with pytest.raises(ValueError, match="horizn"):
        CAVConfig.from_yaml(path)


def test_pickle_and_hashable():
    cfg = CAVConfig.from_dict(RICH)
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    assert hash(cfg) == hash(CAVConfig.from_dict(RICH))
    assert len({cfg, CAVConfig.from_dict(RICH), CAVConfig()}) == 2


# ---------------------------------------------------------------------- hash
def test_config_hash_format_and_stability():
    h = CAVConfig().config_hash()
    assert len(h) == 16 and all(c in "0123456789abcdef" for c in h)
    assert CAVConfig().config_hash() == h
    assert CAVConfig.from_dict({}).config_hash() == h


def test_config_hash_stable_across_processes():
    code = "from cavenv.config import CAVConfig; print(CAVConfig(horizon=12.0).config_hash())"
    hashes = set()
    for seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             cwd=REPO, env={"PYTHONHASHSEED": seed, "PATH": "/usr/bin:/bin"})
        hashes.add(out.stdout.strip())
    assert hashes == {CAVConfig(horizon=12.0).config_hash()}


def test_config_hash_int_and_float_agree():
    assert CAVConfig.from_dict({"speed_limit": 13}).config_hash() == \
        CAVConfig.from_dict({"speed_limit": 13.0}).config_hash()


@pytest.mark.parametrize("change", [
    {"dt": 0.005},
    {"horizon": 99.0},
    {"delta": 1.9},
    {"n_neighbors": 5},
    {"vehicle": {"kp": 1.5}},
    {"intersection": {"lanes": 2}},
    {"demand": {"n_max": 11}},
    {"demand": {"turn_probs": [0.6, 0.3, 0.1]}},
    {"reward": {"collision_penalty": 5.0}},
    {"diagnosis": {"threshold": 0.2}},
    {"faults": [{"vehicle": 1}]},
])
def test_config_hash_changes_with_each_field(change):
    assert CAVConfig.from_dict(change).config_hash() != CAVConfig().config_hash()


def test_config_hash_depends_on_fault_details():
    a = CAVConfig.from_dict({"faults": [{"vehicle": 1, "magnitude": -0.5}]})
    b = CAVConfig.from_dict({"faults": [{"vehicle": 1, "magnitude": -0.6}]})
    assert a.config_hash() != b.config_hash()


# ---------------------------------------------------------------------- validation
BAD = [
    # (mapping, the field the message must start with)
    ({"horizn": 1.0}, "config"),
    ({"vehicle": {"kpp": 1.0}}, "vehicle"),
    ({"demand": {"rates": 1.0}}, "demand"),
    ({"faults": [{"vehicle": 1, "magnitud": 1.0}]}, "faults[0]"),
    ({"dt": "0.01"}, "dt"),
    ({"dt": None}, "dt"),
    ({"dt": True}, "dt"),
    ({"n_neighbors": True}, "n_neighbors"),
    ({"n_neighbors": 3.0}, "n_neighbors"),
    ({"demand": {"n_max": True}}, "demand.n_max"),
    ({"intersection": {"lanes": 2.0}}, "intersection.lanes"),
    ({"demand": {"mode": 3}}, "demand.mode"),
    ({"dt": 2.0}, "dt"),
    ({"dt": 0.0}, "dt"),
    ({"delta": 0.0}, "delta"),
    ({"speed_limit": 0.5}, "speed_limit"),
    ({"speed_limit": 61.0}, "speed_limit"),
    ({"intersection": {"lanes": 0}}, "intersection.lanes"),
    ({"intersection": {"lanes": 5}}, "intersection.lanes"),
    ({"vehicle": {"kp": 0.0}}, "vehicle.kp"),
    ({"vehicle": {"kd": -1.0}}, "vehicle.kd"),
    ({"reward": {"delta_penalty": -1.0}}, "reward.delta_penalty"),
    ({"dt": float("nan")}, "dt"),
    ({"horizon": float("inf")}, "horizon"),
    ({"vehicle": {"kp": float("nan")}}, "vehicle.kp"),
    ({"faults": [{"onset": float("nan")}]}, "faults[0].onset"),
    ({"decision_dt": 0.015}, "decision_dt"),
    ({"dt": 0.02, "decision_dt": 0.05}, "decision_dt"),
    ({"horizon": 0.05}, "horizon"),
    ({"demand": {"n_min": 5, "n_max": 3}}, "demand.n_min"),
    ({"demand": {"turn_probs": [0.5, 0.2, 0.2]}}, "demand.turn_probs"),
    ({"demand": {"turn_probs": [0.5, 0.5]}}, "demand.turn_probs"),
    ({"demand": {"turn_probs": [1.2, -0.1, -0.1]}}, "demand.turn_probs"),
    ({"demand": {"turn_probs": [float("nan"), 0.5, 0.5]}}, "demand.turn_probs"),
    ({"demand": {"turn_probs": "abc"}}, "demand.turn_probs"),
    ({"demand": {"mode": "burst"}}, "demand.mode"),
    ({"faults": [{"vehicle": 10}]}, "faults[0].vehicle"),
    ({"demand": {"n_min": 1, "n_max": 3}, "faults": [{"vehicle": 0}, {"vehicle": 3}]}, "faults[1].vehicle"),
    ({"faults": [{"vehicle": -1}]}, "faults[0].vehicle"),
    ({"faults": [{"kind": "explode"}]}, "faults[0].kind"),
    ({"faults": [{"kind": "loss_of_effectiveness", "magnitude": 1.5}]}, "faults[0].magnitude"),
    ({"faults": [{"kind": "loss_of_effectiveness", "magnitude": -0.1}]}, "faults[0].magnitude"),
    ({"faults": [{"kind": "ramp", "duration": 0.0}]}, "faults[0].duration"),
    ({"faults": {"vehicle": 1}}, "faults"),
    ({"faults": [3]}, "faults[0]"),
    ({"vehicle": 3}, "vehicle"),
    ({"diagnosis": {"adaptation_rate": 250.0}}, "diagnosis.adaptation_rate"),
    ({"diagnosis": {"estimator": "kalman?"}}, "diagnosis.estimator"),
    ({"diagnosis": {"fault_walk": 0.0}}, "diagnosis.fault_walk"),
    ({"diagnosis": {"min_speed_std": -1.0}}, "diagnosis.min_speed_std"),
    ({"channel": {"drop_model": "erasure"}}, "channel.drop_model"),
    ({"channel": {"drop_rate": 1.0}}, "channel.drop_rate"),
    ({"channel": {"drop_rate": -0.1}}, "channel.drop_rate"),
    ({"channel": {"burst_length": 0.5}}, "channel.burst_length"),
    ({"channel": {"delay": 0.015}}, "channel.delay"),
    ({"channel": {"delay_jitter": 0.005}}, "channel.delay_jitter"),
    ({"channel": {"delay": -0.01}}, "channel.delay"),
    ({"channel": {"coupling": "sometimes"}}, "channel.coupling"),
    ({"channel": {"max_age": 0.0}}, "channel.max_age"),
    ({"channel": {"dropp_rate": 0.1}}, "channel"),
    ({"channel": {"drop_model": "gilbert_elliott", "drop_rate": 0.5, "loss_bad": 0.4}}, "channel.drop_rate"),
    ({"channel": {"drop_model": "gilbert_elliott", "drop_rate": 0.9, "burst_length": 1.0}}, "channel.burst_length"),
    ({"noise": {"position": -0.1}}, "noise.position"),
    ({"noise": {"process_accel": float("nan")}}, "noise.process_accel"),
    ({"noise": {"sped": 0.1}}, "noise"),
    ({"vehicle": {"air_drag": 1}}, "vehicle.air_drag"),
]


@pytest.mark.parametrize(("data", "field"), BAD, ids=[f"{i}-{f}" for i, (_, f) in enumerate(BAD)])
def test_bad_input_raises_value_error_naming_the_field(data, field):
    with pytest.raises(ValueError) as info:
        CAVConfig.from_dict(data)
    assert str(info.value).startswith(field), str(info.value)


@pytest.mark.parametrize(("data", "key"), [
    ({"horizn": 1.0}, "horizn"),
    ({"vehicle": {"kpp": 1.0}}, "kpp"),
    ({"faults": [{"vehicle": 1, "magnitud": 1.0}]}, "magnitud"),
])
def test_unknown_key_is_named(data, key):
    with pytest.raises(ValueError, match=key):
        CAVConfig.from_dict(data)


def test_out_of_range_message_gives_the_range():
    with pytest.raises(ValueError, match=r"vehicle\.kp: 0\.0 .*out of range.*\(0\.0, 100\.0\]"):
        CAVConfig.from_dict({"vehicle": {"kp": 0.0}})


def test_keyword_construction_validates():
    with pytest.raises(ValueError, match="^dt"):
        CAVConfig(dt=-1.0)
    with pytest.raises(ValueError, match="^kp"):
        VehicleConfig(kp=-1.0)
    assert CAVConfig(faults=({"vehicle": 1},)).faults[0].vehicle == 1  # mappings are converted
    with pytest.raises(ValueError, match=r"^faults\[0\]\.kind"):
        CAVConfig(faults=({"vehicle": 1, "kind": "melt"},))


def test_ints_are_accepted_for_floats_and_stored_as_float():
    cfg = CAVConfig.from_dict({"horizon": 20, "vehicle": {"kp": 2}})
    assert cfg.horizon == 20.0 and isinstance(cfg.horizon, float)
    assert isinstance(cfg.vehicle.kp, float)


def test_boundaries_are_inclusive_or_open_as_documented():
    CAVConfig(dt=1e-4, decision_dt=1e-4, horizon=0.01)  # lo of dt is closed
    CAVConfig(speed_limit=60.0)  # hi closed
    CAVConfig(delta=50.0)  # hi closed
    with pytest.raises(ValueError, match="^delta"):
        CAVConfig(delta=0.0)  # lo of delta is open


# ---------------------------------------------------------------------- frozen / replace
def test_frozen():
    cfg = CAVConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dt = 0.02
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.vehicle.kp = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.demand.n_max = 3


def test_replace_top_level():
    cfg = CAVConfig.from_dict(RICH)
    new = cfg.replace(horizon=10.0)
    assert new.horizon == 10.0
    assert cfg.horizon == 42.0  # the original is unchanged
    assert dataclasses.replace(new, horizon=42.0) == cfg
    assert new.vehicle == cfg.vehicle and new.faults == cfg.faults


def test_replace_with_dataclasses_and_fault_lists():
    cfg = CAVConfig()
    new = cfg.replace(vehicle=VehicleConfig(kp=4.0, kd=4.0), faults=[FaultConfig(vehicle=2, kind="stop")])
    assert new.vehicle.kp == 4.0 and new.vehicle.kd == 4.0
    assert new.faults == (FaultConfig(vehicle=2, kind="stop"),)
    assert cfg.faults == ()


def test_replace_validates():
    cfg = CAVConfig()
    with pytest.raises(ValueError, match="^dt"):
        cfg.replace(dt=float("nan"))
    with pytest.raises(ValueError, match="bogus"):
        cfg.replace(bogus=1)
    with pytest.raises(ValueError, match=r"^faults\[0\]\.vehicle"):
        cfg.replace(faults=[{"vehicle": 99}])


def test_replace_with_partial_nested_mapping_keeps_other_fields():
    poisson = CAVConfig.from_yaml(REPO / "configs" / "poisson.yaml")
    new = make_config(poisson, demand={"rate": 0.1})
    assert new.demand.rate == 0.1
    assert new.demand.mode == "poisson"  # currently reset to 'batch'
    assert new.demand.n_max == poisson.demand.n_max  # currently reset to 10


def test_keyword_construction_accepts_nested_mapping():
    cfg = CAVConfig(vehicle={"kp": 2.0})
    assert cfg.vehicle.kp == 2.0


def test_turn_probs_reject_bools():
    with pytest.raises(ValueError, match="demand.turn_probs"):
        CAVConfig.from_dict({"demand": {"turn_probs": [True, False, False]}})


def test_poisson_mode_does_not_need_n_min():
    cfg = CAVConfig.from_dict({"demand": {"mode": "poisson", "n_max": 6}})
    assert cfg.max_vehicles == 6


# ---------------------------------------------------------------------- make_config
def test_make_config_accepts_every_form(tmp_path):
    cfg = CAVConfig(horizon=12.0)
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    assert make_config(None) == CAVConfig()
    assert make_config(cfg) is cfg
    assert make_config({"horizon": 12.0}) == cfg
    assert make_config(path) == cfg
    assert make_config(str(path)) == cfg
    assert make_config(None, horizon=12.0) == cfg


@pytest.mark.parametrize("bad", [42, 1.5, ["horizon", 1.0]])
def test_make_config_rejects_other_types(bad):
    with pytest.raises(ValueError, match="^config"):
        make_config(bad)


def test_make_config_bad_override():
    with pytest.raises(ValueError, match="^horizon"):
        make_config(None, horizon=-1.0)
    with pytest.raises(ValueError, match="horizn"):
        make_config(None, horizn=1.0)


def test_diagnosis_stable_range_depends_on_dt_and_pole():
    # stable iff 0 < rate < 2 (1 + pole) / dt (adaptive_observer docstring)
    CAVConfig.from_dict({"diagnosis": {"adaptation_rate": 199.0}})
    with pytest.raises(ValueError, match="^diagnosis.adaptation_rate"):
        CAVConfig.from_dict({"diagnosis": {"adaptation_rate": 200.0}})
    CAVConfig.from_dict({"diagnosis": {"adaptation_rate": 299.0, "observer_pole": 0.5}})
    with pytest.raises(ValueError, match="^diagnosis.adaptation_rate"):
        CAVConfig.from_dict({"dt": 0.02, "decision_dt": 0.1, "diagnosis": {"adaptation_rate": 101.0}})
