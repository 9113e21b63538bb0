r"""The plant's physical limits: bounded acceleration and braking, and a speed governor.

The paper's loop (2) is linear; Sec. III allows the vehicle-level loop to be nonlinear and (22)
adds :math:`\aleph(x)` for the nonlinear parts.  Saturation is the first of them.  With
``vehicle.limits`` on (the default), the longitudinal acceleration a vehicle's actuators apply is
its loop's command plus the fault, limited to the vehicle's capability, and a speed governor keeps
the speed at or below M:

.. math::

    a^{act}_i = k_p (r_{p,i} - p_i) - k_d \dot p_i + u^c_i + f_i,\qquad
    \ddot p_i = \mathrm{sat}_{[-b_{max},\, a_{max}]}\big(a^{act}_i\big) + a^d_i,
    \qquad 0 \le \dot p_i \le M + \epsilon_v,

with :math:`a_{max}` = ``vehicle.max_accel``, :math:`b_{max}` = ``vehicle.max_brake`` [m/s^2],
:math:`a^d_i` the air drag (21) (a resistance, not the actuator's) and the governor at
M + :math:`\epsilon_v`, M = ``speed_limit`` [m/s] and :math:`\epsilon_v` = ``speed_tolerance``
(0.05 m/s, the tolerance of the speeding count of (8)), so that speeding is impossible while a car
cruising at M on its plan does not push against the governor at every wobble of its loop or of the
process noise.  With the governor at M itself, a cruising car was cut on about half its steps,
and the steps the noise had not pushed up, the only ones the estimators learn from there, biased
f_hat: false alarms in 21 of 104 lossy-channel safety draws (root seed 4242, 320 draws), none
without the limits.  The lateral loop is not limited (Delta r_q = 0 for every shipped
controller).  ``vehicle.limits: false`` gives the unlimited linear plant of (2)-(5), bit for bit.

**Integration.**  The limits are applied per physics step, the way a sampled actuator limiter
works: the command is evaluated at the start of the step, t_k.  If it is inside the limits the
step is the exact ZOH step of the linear loop (:mod:`cavenv.group_model`), unless that step's mean
acceleration (drag aside) leaves the limits (the command drifts within the step: found by the
property test of ``tests/test_vehicle_limits.py``, -3.034 m/s^2 against b_max = 3).  If it is
outside, or leaves them within the step, the step is one of constant acceleration at the bound,
which is integrated exactly (:func:`constant_accel`; a car braking to a standstill inside the step
stops there), and that limit is in the vehicle's message.  Then the
process noise (a disturbance, outside the actuator limits), then the governor (:func:`govern`):
when the step would end above :math:`v_g` = M + :math:`\epsilon_v`, the speed reaches :math:`v_g` at
:math:`t_s = (v_g - \dot p_k)/\bar a` with the step's mean acceleration :math:`\bar a` and is held
there for the rest of the step (exact for a constant-acceleration step; the governor holds the
speed whatever pushed it, so no run speeds); then the speed floor :math:`\dot p \ge 0` as before.
**Brake hold**: a car that stands (:math:`\dot p_k = 0`) and whose applied acceleration is at most
:data:`HOLD_RELEASE` (0.1 m/s^2) stays where it is for the whole step (``LIMIT_HELD``), the process
noise included, as brakes hold a standing car against gusts and road roughness until the drive
asks for more than the noise of its command.  Without noise and with a command <= 0 this is what
the speed floor does anyway.  With noise, the floor alone let the disturbance lift a standing car
on about half its steps and cut it back on the others, and the estimators, which see the floor in
their own prediction but not in the plant's, drifted: a healthy car queued at a standstill for
3 s read as a fault of -0.2 m/s^2 (false alarms in 13 of the first 465 draws of the safety sweep
with root seed 4242, all lossy-channel draws with process noise, each a car standing in a queue).
A hold released at a command of 0 was not enough: a car waiting where its plan stops it has a
command that hovers about 0 with the sensor noise, so it was held on half its steps and free on
the others, and f_hat drifted the same way.
The error of evaluating the limit at t_k rather than at the instant the command crosses it is one step's
worth of the command's change at each switch: against ``scipy.integrate.solve_ivp`` with events on the
continuous saturated loop (an emergency stop at the brake limit, then the drive limit and the governor) it
is 0.34 mm in position and 0.16 mm/s in speed at dt = 0.01 s, and falls as dt^2 (3.7 um at dt = 0.001 s)
(``tests/test_vehicle_limits.py``).

**Diagnosis.**  A vehicle's own controller knows when its drive or brakes are at their limit or its
governor cuts in or its brakes hold it standing, so its message carries the limit that bound each step
(:data:`cavenv.estimator_layout.U_LIMIT`).  The estimators (:mod:`cavenv.adaptive_observer`,
:mod:`cavenv.kalman_estimator`) predict such a step as the plant moves it (:func:`limit_prediction`),
the way they pass every prediction through the speed floor, and hold f_hat on it: while a limit
binds the applied acceleration does not depend on the fault, which is then not observable.  So a
healthy car braking at its limit or held at the governor reads as no fault.  Deciding the regime
from the estimator's own noisy state instead would bias f_hat (a prediction that starts above M is
cut back to M, one that starts below is not) and let a wrong estimate mask itself (a positive
f_hat pushes a cruising car into the governor, where nothing would correct it).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .config import CAVConfig
from .estimator_layout import D_LIM
from .group_model import speed_floor

# what bound a vehicle's step (recorded per physics step: cavenv.simulator R_LIMIT, Trajectory.limit)
LIMIT_FREE, LIMIT_ACCEL, LIMIT_BRAKE, LIMIT_GOVERNOR = 0, 1, 2, 3
# a message's limit code: the actuator's (LIMIT_FREE, LIMIT_ACCEL or LIMIT_BRAKE), plus GOVERNED when the
# governor cut the step (however little), so that a step at the drive limit and then the governor is both
GOVERNED = 4
# a car standing still whose applied acceleration is at most HOLD_RELEASE: its brakes hold it, so nothing
# moves it over the step (the process noise included) and the fault does not act; the record's and the
# message's code (outside the actuator + GOVERNED combinations)
LIMIT_HELD = 8
# [m/s^2] the applied acceleration that releases the brake hold: above the noise of a standing car's
# command (k_p sigma_p + k_d sigma_v + k_c sqrt(2) sigma_v, 0.02-0.04 m/s^2 with the lossy preset's 1 cm
# and 1 cm/s sensor noise), so that the command's noise does not switch a standing car between held
# and free from step to step
HOLD_RELEASE = 0.1
GOVERNOR_TOL = 1e-6  # [m/s] a step counts as governed in the metrics when the governor takes off more than this


def limit_slab(cfg: CAVConfig | None) -> np.ndarray:
    """The (5, 5) slab ``D_LIM`` of the packed matrices: row 0 (k_p, k_d, a_max, b_max, v_max), row
    1 (dt, ...); with ``cfg`` None or ``vehicle.limits`` off the bounds are infinite (the linear plant)."""
    slab = np.zeros((5, 5))
    slab[0, 2:5] = np.inf
    slab[1, 0] = 1.0
    if cfg is not None:
        v = cfg.vehicle
        slab[0, 0], slab[0, 1], slab[1, 0] = v.kp, v.kd, cfg.dt
        if v.limits:
            slab[0, 2:5] = v.max_accel, v.max_brake, cfg.speed_limit + cfg.speed_tolerance
    return slab


@njit(cache=True, inline="always")
def saturate(a, a_max, b_max):
    """(applied acceleration [m/s^2], LIMIT_* code) of the actuator command ``a`` [m/s^2]."""
    if a > a_max:
        return a_max, LIMIT_ACCEL
    if a < -b_max:
        return -b_max, LIMIT_BRAKE
    return a, LIMIT_FREE


@njit(cache=True, inline="always")
def constant_accel(p0, v0, a, dt):
    """(p [m], p_dot [m/s]) after ``dt`` [s] at constant acceleration ``a`` [m/s^2] from ``p0``,
    ``v0``, exactly; braking to a standstill inside the step stops there (the brakes hold)."""
    v1 = v0 + a * dt
    if v1 < 0.0:
        return p0 + 0.5 * v0 * v0 / -a if v0 > 0.0 else p0, 0.0
    return p0 + v0 * dt + 0.5 * a * dt * dt, v1


@njit(cache=True, inline="always")
def govern(p, v, p0, v0, v_max, dt):
    """The speed governor on a step from (``p0``, ``v0``) to (``p``, ``v``) [m, m/s]: if it ends
    above ``v_max``, the speed reaches ``v_max`` at the step's mean acceleration and stays there.
    Returns (p, v, cut) with ``cut`` [m/s] the speed it took off (0: it did not act)."""
    if v <= v_max:
        return p, v, 0.0
    if v0 >= v_max:
        return p0 + v_max * dt, v_max, v - v_max
    a_mean = (v - v0) / dt
    ts = (v_max - v0) / a_mean
    return p0 + v0 * ts + 0.5 * a_mean * ts * ts + v_max * (dt - ts), v_max, v - v_max


@njit(cache=True, inline="always")
def limit_prediction(x, p0, v0, code, a_d, dm):
    """An estimator's one-step prediction ``x`` [p, q, p_dot, q_dot] (the linear ZOH step from
    ``p0`` [m], ``v0`` [m/s], in place) through the limits that bound the plant's step, ``code``
    (from the vehicle's message: LIMIT_FREE, LIMIT_ACCEL or LIMIT_BRAKE, plus GOVERNED; or
    LIMIT_HELD: the brakes held it at ``p0``, standing): at an actuator limit the step at constant
    acceleration at the bound plus the drag ``a_d`` [m/s^2]; if governed, then the step held at M;
    then the speed floor; held, p0 and p_dot = 0.  The limits are packed in
    ``dm[D_LIM]`` (:func:`cavenv.diagnosis.diagnosis_matrices`).  Returns whether a limit bound the
    step: the fault is then not observable (the applied acceleration does not depend on it), and the
    estimators hold f_hat."""
    if code == LIMIT_HELD:  # the brakes held the car where it stood
        x[0], x[2] = p0, 0.0
        return True
    a_max, b_max, v_max, dt = dm[D_LIM, 0, 2], dm[D_LIM, 0, 3], dm[D_LIM, 0, 4], dm[D_LIM, 1, 0]
    actuator = code % GOVERNED
    if actuator == LIMIT_ACCEL:
        x[0], x[2] = constant_accel(p0, v0, a_max + a_d, dt)
    elif actuator == LIMIT_BRAKE:
        x[0], x[2] = constant_accel(p0, v0, -b_max + a_d, dt)
    if code >= GOVERNED:
        p, v, _ = govern(x[0], x[2], p0, v0, v_max, dt)
        x[0], x[2] = p, v
    speed_floor(x, p0)
    return code != LIMIT_FREE
