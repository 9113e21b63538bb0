"""Identification of a loss of effectiveness from a declared car's estimate and command
(cavftc.controllers.effectiveness)."""

import numpy as np
import pytest
from conftest import COMPARE_LOE

from cavenv.config import CAVConfig, make_config
from cavenv.rollout import rollout
from cavftc.controllers.collaborative_ftc import CollaborativeFTC
from cavftc.controllers.effectiveness import EffectivenessMonitor, commanded_accel

CFG = CAVConfig()
DT = CFG.decision_dt


def _feed(monitor, t, cmd, f_hat, declared=None):
    n = CFG.max_vehicles
    for k in range(len(t)):
        c, f, d = np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool)
        c[3], f[3], d[3] = cmd[k], f_hat[k], True if declared is None else declared[k]
        monitor.update(t[k], c, f, d, np.ones(n, dtype=bool))


def _observed(t, f, delay=0.0):
    """The adaptive observer's estimate of the fault f(t): a first-order lag of 1 / adaptation_rate
    (stepped at 0.01 s), seen ``delay`` [s] late."""
    fine = np.arange(0.0, t[-1] + 1e-9, 0.01)
    f_fine = np.interp(fine, t, f)
    y, a = np.zeros_like(fine), 0.01 * CFG.diagnosis.adaptation_rate
    for k in range(1, len(fine)):
        y[k] = y[k - 1] + a * (f_fine[k - 1] - y[k - 1])
    return np.interp(t - delay, fine, y)


@pytest.mark.parametrize("delay", [0.0, 0.2])
def test_an_estimate_that_follows_the_command_through_the_observers_lag_is_a_loss(delay):
    t = DT * np.arange(110)
    cmd = 8.0 * np.sin(0.8 * t)
    f_hat = _observed(t, -0.7 * cmd, delay)
    mon = EffectivenessMonitor(CFG)
    _feed(mon, t[50:], cmd[50:], f_hat[50:])
    assert mon.loss[3] == pytest.approx(0.7, abs=0.03)
    assert mon.loss[np.arange(10) != 3].max() == 0.0
    (first,) = mon.log
    assert first["vehicle"] == 3 and first["t"] <= t[50] + 3.0 + 0.6 + 1e-9  # the window and the longest lag


@pytest.mark.parametrize("shape", ["bias", "ramp", "bias transient"])
def test_an_additive_fault_is_not_a_loss_whatever_the_command_does(shape):
    """The loop moves the command to compensate an additive fault (here the command mirrors it, and
    swings with the plan on top); the estimate does not follow the swings, so nothing is identified."""
    rng = np.random.default_rng(0)
    t = 5.0 + DT * np.arange(100)
    if shape == "bias":
        f_hat = np.full(len(t), -4.0)
    elif shape == "ramp":
        f_hat = -3.0 * np.minimum((t - 5.0) / 6.0, 1.0)
    else:  # the observer converging onto a bias just after the onset
        f_hat = -4.0 * (1.0 - np.exp(-(t - 5.0) / 0.4))
    cmd = -f_hat + 3.0 * np.sin(0.8 * t)
    mon = EffectivenessMonitor(CFG)
    _feed(mon, t, cmd, f_hat + 0.02 * rng.standard_normal(len(t)))
    assert mon.loss[3] == 0.0 and mon.log == []


def test_a_slot_whose_fault_is_no_longer_declared_starts_again():
    t = DT * np.arange(130)
    cmd = 8.0 * np.sin(0.8 * t)
    declared = t < 10.0
    mon = EffectivenessMonitor(CFG)
    _feed(mon, t[50:], cmd[50:], _observed(t, -0.9 * cmd)[50:], declared[50:])
    assert mon.loss[3] == 0.0
    assert [e["loss"] > 0 for e in mon.log] == [True, False]


def test_the_ftc_identifies_the_compare_presets_loss():
    ftc = CollaborativeFTC()
    rollout(COMPARE_LOE, ftc, 226015437)
    found = ftc.effectiveness_log[0]
    assert found["vehicle"] == 2 and found["t"] < 11.0 and 0.75 <= found["loss"] <= 1.0


@pytest.mark.parametrize("kind,magnitude", [("bias", -4.0), ("bias", 3.0), ("ramp", -5.0)])
def test_the_ftc_identifies_no_loss_on_an_additive_fault(kind, magnitude):
    cfg = CAVConfig.from_yaml("configs/reproduce.yaml").replace(faults=[
        {"vehicle": 3, "onset": 5.0, "kind": kind, "magnitude": magnitude, "duration": 5.0}])
    ftc = CollaborativeFTC()
    rollout(cfg, ftc, 0)
    assert ftc.effectiveness_log == []


@pytest.mark.xfail(strict=True, reason="known false identification: a bias whose estimate was frozen at the "
                   "governor converges together with the command when the car leaves it")
def test_a_bias_released_from_the_governor_is_not_a_loss():
    """``sample_draw(20261218, 7)`` of the safety sweep: +0.79 m/s^2 on car 12 at 9.8 s; the estimate stays
    at 0.11 while the governor holds the car, then rises to 0.79 over 12.2-14.4 s as the command falls to
    -2.8 with the plan, both first-order, so the multiplicative fit passes (loss 0.29 at 14.4 s; no
    collision either way).  A discriminator for the next change: an additive fault keeps its sign, a
    loss of effectiveness changes sign with the command."""
    from cavftc.eval.safety_sweep import sample_draw

    draw = sample_draw(20261218, 7)
    ftc = CollaborativeFTC()
    rollout(draw.config(), ftc, draw.seed)
    assert ftc.effectiveness_log == []


def test_the_loop_command_is_that_of_2_with_the_coupling_while_the_predecessor_is_heard():
    """cavenv.controller.loop_command against (2) by hand: k_p (r* + dr - p) - k_d p_dot + k_c (p_dot_pred -
    p_dot); the coupling off for a predecessor not on the road and, with forget_stale on a lossy channel,
    for one whose newest message is older than channel.max_age."""
    from cavenv.controller import ControllerInput, loop_command

    cfg = make_config(channel={"drop_model": "bernoulli", "drop_rate": 0.1, "max_age": 0.5})
    v = cfg.vehicle
    X = np.array([[50.0, 0.0, 12.0, 0.0], [30.0, 0.0, 10.0, 0.0], [10.0, 0.0, 9.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    obs = ControllerInput(t=3.0, X=X, active=np.array([True, True, True, False]),
                          r_nominal=np.array([[52.0, 0.0], [31.0, 0.0], [12.0, 0.0], [0.0, 0.0]]),
                          f_hat=np.zeros(4), detected=np.zeros(4, bool), route=np.zeros(4, dtype=np.int64),
                          pred=np.array([-1, 0, 1, 2]), plan=np.zeros((4, 1, 4)), age=np.array([0.0, 0.8, 0.1, 0.0]))
    dr = np.array([0.0, -2.0, 1.0])
    want = np.array([v.kp * 2.0 - v.kd * 12.0,
                     v.kp * (31.0 - 2.0 - 30.0) - v.kd * 10.0 + v.kc * (12.0 - 10.0),
                     v.kp * (12.0 + 1.0 - 10.0) - v.kd * 9.0 + v.kc * (10.0 - 9.0)])
    idx = np.arange(3)
    np.testing.assert_allclose(loop_command(cfg, obs, idx, dr), want, rtol=1e-14)
    stale = want.copy()
    stale[2] -= v.kc * (10.0 - 9.0)  # vehicle 2's predecessor (1) was last heard 0.8 s ago > 0.5 s
    np.testing.assert_allclose(loop_command(cfg, obs, idx, dr, forget_stale=True), stale, rtol=1e-14)
    np.testing.assert_array_equal(commanded_accel(cfg, obs, np.append(dr, 5.0)), np.append(want, 0.0))
