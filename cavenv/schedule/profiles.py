"""Speed profiles of the reservation: a vehicle's planned position s(t) [m] along its route as
phases of constant acceleration ``(t_k, s_k, v_k, a_k)`` (the FCFS dip, the stop of a signalized
scheduler), their evaluation and the candidate steps of the search (:mod:`cavenv.schedule`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..config import CAVConfig

N_PHASES = 9  # the stop profile's; a dip fills the last two with copies of its final cruise
DIP_SPEED_STEP = 0.2    # [m/s] between candidate dip speeds v_c
STANDSTILL_STEP = 0.1   # [s] between candidate standstill times T_h
MAX_STANDSTILL = 60.0   # [s] longest standstill tried before the entry waits


@njit(cache=True, inline="always")
def profile_eval(ph: np.ndarray, t: float) -> tuple:
    """Planned (s [m], s_dot [m/s], s_ddot [m/s^2]) at time t [s] of a phase table (P, 4)."""
    k = 0
    for m in range(1, ph.shape[0]):
        if ph[m, 0] <= t:
            k = m
    d = t - ph[k, 0]
    a = ph[k, 3]
    return ph[k, 1] + ph[k, 2] * d + 0.5 * a * d * d, ph[k, 2] + a * d, a


@njit(cache=True)
def _integrate_phases(out, t0, s0, v0, durations, accels, rest_after, s_rest):
    """Fill ``out`` (N_PHASES, 4) with the phase starts (t_k, s_k, v_k, a_k) of constant
    accelerations ``accels`` [m/s^2] held for ``durations`` [s] from (t0 [s], s0 [m], v0 [m/s]);
    after phase ``rest_after`` (-1: none) the vehicle is set exactly at rest at ``s_rest`` [m]."""
    t, s, v = t0, s0, v0
    for k in range(N_PHASES):
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = t, s, v, accels[k]
        d = durations[k]
        s += v * d + 0.5 * accels[k] * d * d
        v += accels[k] * d
        t += d
        if k == rest_after:
            s, v = s_rest, 0.0


@njit(cache=True)
def make_phases(out: np.ndarray, t0: float, s0: float, vmax: float, vc: float, th: float,
                b: float, vbox: float, acc: float, l_in: float, l_box: float) -> bool:
    """Fill ``out`` (P, 4) with the dip profile; False if the dip does not fit before the box."""
    d1 = (vmax * vmax - vc * vc) / (2.0 * acc)
    d3 = (vbox * vbox - vc * vc) / (2.0 * acc)
    s_ds = l_in - b - d1 - vc * th - d3
    if s_ds < s0 - 1e-9:
        return False
    durations = ((s_ds - s0) / vmax, (vmax - vc) / acc, th, (vbox - vc) / acc,
                 (b + l_box) / vbox, (vmax - vbox) / acc, 0.0, 0.0, 0.0)
    accels = (0.0, -acc, 0.0, acc, 0.0, acc, 0.0, 0.0, 0.0)
    _integrate_phases(out, t0, s0, vmax, durations, accels, -1, 0.0)
    return True


@njit(cache=True)
def make_stop_phases(out: np.ndarray, t0: float, s0: float, vmax: float, dec: float, th: float,
                     s_stop: float, vbox: float, acc: float, l_in: float, l_box: float) -> bool:
    """Fill ``out`` (P, 4) with a stop profile; False if braking from vmax does not fit before s_stop.

    Cruise at vmax [m/s] from (t0 [s], s0 [m]), brake at ``dec`` [m/s^2] to a standstill at
    ``s_stop`` [m] (arriving at t_a), hold ``th`` [s], then drive on to the box entry ``l_in`` [m]
    as fast as the box speed allows, with ``acc`` [m/s^2] both ways, and cross the box at vbox:

    - from a stop at least vbox^2 / (2 acc) before the box: accelerate to the peak speed
      v_p = min(vmax, sqrt(acc (l_in - s_stop) + vbox^2 / 2)), cruise at v_p (when v_p = vmax), brake
      to vbox at the box entry, hold vbox to the box exit l_in + l_box, accelerate back to vmax;
    - from nearer the box: accelerate to v_x = min(vbox, sqrt(2 acc (l_in + l_box - s_stop))), hold
      v_x to the box exit, accelerate back to vmax (phases 5 and 6 then last 0 s).

    Either way the box is never crossed faster than vbox.  Nine phases (:data:`N_PHASES`); the
    standstill is the hold phase 2, from ``out[2, 0]`` = t_a to ``out[3, 0]`` = t_a + th.
    """
    s_ds = s_stop - vmax * vmax / (2.0 * dec)
    if s_ds < s0 - 1e-9:
        return False
    s_exit = l_in + l_box
    d_in = l_in - s_stop
    if vbox * vbox >= 2.0 * acc * d_in:  # vbox is not reached before the box: the old single climb
        vx = min(vbox, math.sqrt(2.0 * acc * (s_exit - s_stop)))
        vp, down, through = vx, 0.0, 0.0
        cruise = max(s_exit - s_stop - vx * vx / (2.0 * acc), 0.0) / vx
    else:
        vx = vbox
        vp = min(vmax, math.sqrt(acc * d_in + 0.5 * vbox * vbox))
        d_up, d_down = vp * vp / (2.0 * acc), (vp * vp - vx * vx) / (2.0 * acc)
        cruise = max(d_in - d_up - d_down, 0.0) / vp
        down, through = (vp - vx) / acc, l_box / vx
    durations = (max(s_ds - s0, 0.0) / vmax, vmax / dec, th, vp / acc, cruise, down, through, (vmax - vx) / acc, 0.0)
    accels = (0.0, -dec, 0.0, acc, 0.0, -acc, 0.0, acc, 0.0)
    _integrate_phases(out, t0, s0, vmax, durations, accels, 1, s_stop)  # exactly at rest at the stop
    return True


@njit(cache=True)
def time_to_reach(ph: np.ndarray, target: float) -> float:
    """First time [s] the planned profile ``ph`` (P, 4) reaches ``target`` [m] (closed form per phase;
    ``ph[0, 0]`` if it starts beyond).  Within phase k, the first whose end is at or beyond the
    target: s_k + v_k d + a_k d^2 / 2 = target, d = 2 (target - s_k) / (v_k + sqrt(v_k^2 + 2 a_k
    (target - s_k))).  A target at a standstill is reached when the standstill begins."""
    n = ph.shape[0]
    if target <= ph[0, 1]:
        return ph[0, 0]
    for k in range(n):
        if k == n - 1 or ph[k + 1, 1] >= target:
            ds = target - ph[k, 1]
            v, a = ph[k, 2], ph[k, 3]
            root = math.sqrt(max(v * v + 2.0 * a * ds, 0.0))
            if v + root <= 0.0:  # at rest at s_k < target with a <= 0: never reached
                return math.inf
            return ph[k, 0] + 2.0 * ds / (v + root)
    return math.inf


def _time_at(ph: np.ndarray, s_target: float) -> float:
    """First time [s] the planned profile reaches s_target [m] (bisection on monotone s)."""
    lo, hi = ph[0, 0], ph[0, 0] + 1.0
    while profile_eval(ph, hi)[0] < s_target:
        hi = lo + 2.0 * (hi - lo)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if profile_eval(ph, mid)[0] < s_target:
            lo = mid
        else:
            hi = mid
    return hi


def box_speed(cfg: CAVConfig, turn_radius: float) -> float:
    """Planned speed [m/s] through the crossing box on a route of turn radius [m] (0: straight)."""
    M = cfg.speed_limit
    return M if turn_radius == 0.0 else min(M, math.sqrt(cfg.vehicle.lateral_accel * turn_radius))
