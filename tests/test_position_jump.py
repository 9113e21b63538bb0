"""A position-sensor fault identified from the messages (controllers.position_jump): the bound no
actuator can pass, no identification of an actuator fault or a car at its limits, and a sensor
bias found at its onset with its size."""

from __future__ import annotations

import numpy as np
import pytest

from cavenv import CAVConfig, rollout
from cavftc.controllers.position_jump import PositionJumpMonitor, jump_bound

#: the safety sweep's draws of this root are the test's sample (fixed before the tests were written)
ROOT = 5


class Monitored:
    """The nominal controller (Delta r = 0) that runs a PositionJumpMonitor on what it receives."""

    name = "monitored"

    def reset(self, config, seed=None):
        self.monitor = PositionJumpMonitor(config)

    def act(self, obs):
        self.monitor.update(obs.t, obs.X, obs.age, obs.active, obs.route)
        return np.zeros((obs.X.shape[0], 2))


def _batch_draws(sensor: bool, n: int):
    from cavftc.eval.safety_sweep import sample_draw

    out = []
    for i in range(200):
        d = sample_draw(ROOT, i)
        if d.demand == "batch" and (d.kind == "sensor_bias") == sensor:
            out.append(d)
        if len(out) == n:
            return out
    raise AssertionError("too few batch draws")


def test_the_bound_is_half_the_largest_acceleration_times_dt_squared_without_noise_or_drag():
    cfg = CAVConfig.from_dict({"vehicle": {"air_drag": False, "max_accel": 3.0, "max_brake": 9.0}})
    assert jump_bound(cfg, np.array([0.1, 0.5])) == pytest.approx([0.045, 1.125])
    noisy = CAVConfig.from_dict({"vehicle": {"air_drag": False}, "noise": {"position": 0.01}})
    assert jump_bound(noisy, 0.0) == pytest.approx(8.0 * np.sqrt(2.0) * 0.01)


@pytest.mark.parametrize("d", _batch_draws(sensor=False, n=6), ids=lambda d: f"{d.index}-{d.kind}-{d.channel}")
def test_no_actuator_fault_or_limit_is_taken_for_a_sensor_fault(d):
    """Actuator faults (a stop at full brake included), cars at their limits, noise and a lossy
    channel: the messages never jump past the bound."""
    c = Monitored()
    rollout(d.config(), c, d.seed)
    assert c.monitor.log == []


@pytest.mark.parametrize("d", _batch_draws(sensor=True, n=3), ids=lambda d: f"{d.index}-{d.channel}")
def test_a_sensor_bias_is_identified_at_its_onset_within_the_bound(d):
    c = Monitored()
    cfg = d.config()
    rollout(cfg, c, d.seed)
    (found,) = c.monitor.log
    assert found["vehicle"] == d.vehicle
    assert d.onset <= found["t"] <= d.onset + 0.5
    assert abs(found["offset"] - d.magnitude) <= jump_bound(cfg, 0.5)


def test_a_new_car_in_a_slot_or_on_another_route_starts_again():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 2, "n_max": 2}})
    m = PositionJumpMonitor(cfg)
    on = np.array([True, True])
    X = np.array([[100.0, 0.0, 10.0, 0.0], [100.0, 0.0, 10.0, 0.0]])
    m.update(0.0, X, None, on, np.array([0, 3]))
    X[:, 0] = 1.0, 101.0  # car 0: a new car on another route; car 1 drove on
    assert not m.update(0.1, X, None, on, np.array([1, 3])).any()
    X[:, 0] = 2.0, 150.0  # car 0 drives on, car 1 jumps
    assert list(m.update(0.2, X, None, on, np.array([1, 3]))) == [False, True]
    assert m.offset[1] == pytest.approx(150.0 - (101.0 + 10.0 * 0.1))
    assert m.log == [{"t": 0.2, "vehicle": 1, "offset": m.offset[1]}]
    # car 0 leaves, a new car takes its slot on the same route; car 1's message is the old one
    m.update(0.3, X, np.array([np.inf, 0.1]), np.array([False, True]), np.array([1, 3]))
    X[0, 0] = 0.0
    assert not m.update(0.4, X, np.array([0.0, 0.2]), on, np.array([1, 3])).any()
    assert m.identified.tolist() == [False, True]


def test_without_the_plants_limits_nothing_is_identified():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "vehicle": {"limits": False}})
    m = PositionJumpMonitor(cfg)
    X = np.array([[0.0, 0.0, 10.0, 0.0]])
    m.update(0.0, X, None, np.array([True]), np.array([0]))
    X[0, 0] = 50.0
    assert not m.update(0.1, X, None, np.array([True]), np.array([0])).any()
