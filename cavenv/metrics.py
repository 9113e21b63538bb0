"""Safety, throughput and objective metrics of a :class:`~cavenv.rollout.Trajectory`.

All metrics are over vehicles while they drive; the distance metrics (``min_distance_m``,
``delta_violation_*``) also include the step of a crash (:func:`contact_rows`), and a driving
vehicle's distances include wrecks and the step it entered on.  ``energy_kJ`` is the total battery energy (25)
of all vehicles and ``energy_kJ_per_km`` that over the distance they drove.  ``max_decel_mps2`` is the hardest braking
[m/s^2] (an emergency stop shows as a value near ``vehicle.emergency_decel``).  ``J`` is the objective of (12),
:math:`\\int (\\tilde x^T \\tilde x + \\vartheta \\Delta r^T \\Delta r) dt` with
:math:`\\tilde x_i = M - \\dot p_i`, in [m^2/s] (:mod:`cavenv.objective`), over the steps the kernel integrates
it on (:func:`driven_rows`: the steps a vehicle drove, including the one it crashed or left the road on),
so that it equals the sum of the env's ``info["objective"]``; ``mean_speed_ratio`` is the mean of
:math:`\\dot p_i / M`.
"""

from __future__ import annotations

import numpy as np

from .objective import objective_rate
from .rollout import Trajectory
from .status import CRASHED, EXITED


def summarize(traj: Trajectory) -> dict:
    """A flat dict of metrics, ready for a table or JSON."""
    cfg = traj.config
    dt, M = cfg.dt, cfg.speed_limit
    act = traj.active
    speed = traj.X[..., 2]
    dr = traj.r - traj.r_nominal
    contact = contact_rows(traj)
    near = np.where(contact, traj.nearest, np.inf)
    viol = contact & (traj.nearest < cfg.delta)
    final = traj.status[-1] if len(traj.t) else np.zeros_like(traj.present, dtype=np.int8)
    n = int(traj.present.sum())
    accel = np.diff(speed, axis=0) / dt
    moving = act[1:] & act[:-1]
    rate = objective_rate(speed, np.sum(dr ** 2, -1), M, cfg.reward.setpoint_weight)
    J = float(np.sum(np.where(driven_rows(traj), rate, 0.0)) * dt)
    return {
        "controller": traj.controller,
        "seed": traj.seed,
        "vehicles": n,
        "exited": int(np.sum(final == EXITED)),
        "collisions": int(np.sum(final == CRASHED)),
        "min_distance_m": float(near.min()) if np.isfinite(near).any() else float("inf"),
        "delta_violation_steps": int(viol.sum()),
        "delta_violation_s": float(viol.any(axis=1).sum() * dt),
        "mean_speed_ratio": float(speed[act].mean() / M) if act.any() else 0.0,
        "speeding_s": float(np.sum(act & (speed > M + cfg.speed_tolerance)) * dt),
        "max_decel_mps2": float(-accel[moving].min()) if moving.any() else 0.0,
        "J": J,
        "energy_kJ": float(traj.power.sum() * dt / 1e3),
        "energy_kJ_per_km": float(traj.power.sum() * dt / 1e3 / max(np.sum(np.where(act, speed, 0.0)) * dt / 1e3,
                                                                  1e-9)),
        "duration_s": float(traj.t[-1]) if len(traj.t) else 0.0,
        "J27_mean": float(np.nanmean(per_vehicle_objective(traj)["J"])) if act.any() else float("nan"),
    }


def driven_rows(traj: Trajectory) -> np.ndarray:
    """(T, N) bool: the rows the objective integrates, as the kernel does (every physics step a
    vehicle starts driving: those it drove, and the ones it crashed or left the road on); the
    row a vehicle is placed on the road also counts, which adds nothing as it enters at M."""
    out = traj.active.copy()
    for code in (CRASHED, EXITED):
        now = traj.status == code
        out[0] |= now[0]
        out[1:] |= now[1:] & ~now[:-1]
    return out


def contact_rows(traj: Trajectory) -> np.ndarray:
    """(T, N) bool: the rows the distance metrics read, every step a vehicle drove and the
    step it crashed on (its status there is already CRASHED); a wreck's own rows after that
    are not counted again, but the driving vehicles' distances include wrecks."""
    crashed = traj.status == CRASHED
    first = crashed.copy()
    first[1:] &= ~crashed[:-1]
    return traj.active | first


def per_vehicle_objective(traj: Trajectory) -> dict[str, np.ndarray]:
    r"""The objective (27) of every vehicle, over its own interval on the road.

    .. math::

        J_i = \frac{1}{T_{2,i} - T_{1,i}} \int_{T_{1,i}}^{T_{2,i}}
              \big[(M - \dot p_i)^2 + \vartheta\, |\Delta r_i|^2\big] dt + E_{i},

    with :math:`T_{1,i}`, :math:`T_{2,i}` [s] when vehicle i entered and left (or the episode
    ended), :math:`\vartheta` = ``reward.setpoint_weight`` and :math:`E_i` its battery energy
    (23).  The paper adds (m/s)^2 and energy without a scale; here E_i is counted in kJ.  Returns
    arrays over the vehicle axis (NaN for vehicles that never drove): ``T1_s``, ``T2_s``,
    ``tracking`` [(m/s)^2] and ``setpoint`` [m^2] (time averages), ``energy_kJ`` and ``J``.
    """
    cfg = traj.config
    dt, M = cfg.dt, cfg.speed_limit
    act = traj.active
    steps = act.sum(axis=0)
    drove = steps > 0
    first = np.where(drove, np.argmax(act, axis=0), 0)
    duration = np.where(drove, steps * dt, np.nan)
    T1 = np.where(drove, traj.t[first] - dt, np.nan)
    driven = driven_rows(traj)
    speed_err = np.where(driven, objective_rate(traj.X[..., 2], 0.0, M, 0.0), 0.0).sum(axis=0) * dt
    dr2 = np.where(driven, np.sum((traj.r - traj.r_nominal) ** 2, axis=-1), 0.0).sum(axis=0) * dt
    with np.errstate(invalid="ignore", divide="ignore"):
        tracking, setpoint = speed_err / duration, dr2 / duration
    energy = np.where(drove, traj.power.sum(axis=0) * dt / 1e3, np.nan)
    return {"T1_s": T1, "T2_s": T1 + duration, "tracking": tracking, "setpoint": setpoint,
            "energy_kJ": energy, "J": tracking + cfg.reward.setpoint_weight * setpoint + energy}
