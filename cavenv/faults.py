r"""Fault signals f_i of (2): the acceleration fault [m/s^2] entering through E_i = e_3.

Kinds (codes are indices into :data:`cavenv.config.FAULT_KINDS`), active for t >= onset:

======================  =====================================================================
bias                    :math:`f = m` (the paper's small actuator fault)
ramp                    :math:`f = m \min((t - t_0)/T, 1)` (incipient fault)
loss_of_effectiveness   :math:`f = -m\, a^{cmd}`: the actuator delivers (1 - m) of the command
sensor_bias             the position sensor reads :math:`p + m` [m]; the vehicle's own loop
                        then acts as :math:`f = -k_p m` (and its broadcast state is biased)
stop                    an accident: :math:`f = -a^{cmd} - a_{emg}` until standstill, then the
                        car is held (``hold``)
======================  =====================================================================
"""

from __future__ import annotations

from numba import njit

BIAS, RAMP, LOSS, SENSOR_BIAS, STOP = 0, 1, 2, 3, 4


@njit(cache=True, inline="always")
def fault_accel(kind: float, onset: float, mag: float, duration: float, t: float,
                a_cmd: float, speed: float, kp: float, emergency_decel: float) -> tuple:
    """(f [m/s^2], hold) for one vehicle at time t [s]; ``hold`` freezes a stopped car."""
    if kind < 0.0 or t < onset:
        return 0.0, False
    k = int(kind)
    if k == BIAS:
        return mag, False
    if k == RAMP:
        return mag * min((t - onset) / duration, 1.0), False
    if k == LOSS:
        return -mag * a_cmd, False
    if k == SENSOR_BIAS:
        return -kp * mag, False
    # STOP
    if speed <= 0.0:
        return -a_cmd, True
    return -a_cmd - emergency_decel, False


@njit(cache=True, inline="always")
def sensor_offset(kind: float, onset: float, mag: float, t: float) -> float:
    """Offset [m] of the measured and broadcast position at time t (``sensor_bias`` only)."""
    if kind >= 0.0 and int(kind) == SENSOR_BIAS and t >= onset:
        return mag
    return 0.0
