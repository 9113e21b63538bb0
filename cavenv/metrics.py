"""Safety, throughput and objective metrics of a :class:`~cavenv.rollout.Trajectory`.

All metrics are over vehicles while they drive.  ``energy_kJ`` is the total battery energy (25)
of all vehicles and ``energy_kJ_per_km`` that over the distance they drove.  ``max_decel_mps2`` is the hardest braking
[m/s^2] (an emergency stop shows as a value near ``vehicle.emergency_decel``).  ``J`` is the objective of (12),
:math:`\\int (\\tilde x^T \\tilde x + \\vartheta \\Delta r^T \\Delta r) dt` with
:math:`\\tilde x_i = M - \\dot p_i`, in [m^2/s]; ``mean_speed_ratio`` is the mean of
:math:`\\dot p_i / M`.
"""

from __future__ import annotations

import numpy as np

from .rollout import Trajectory
from .simulator import CRASHED, EXITED


def summarize(traj: Trajectory) -> dict:
    """A flat dict of metrics, ready for a table or JSON."""
    cfg = traj.config
    dt, M = cfg.dt, cfg.speed_limit
    act = traj.active
    speed = traj.X[..., 2]
    dr = traj.r - traj.r_nominal
    near = np.where(act, traj.nearest, np.inf)
    viol = act & (traj.nearest < cfg.delta)
    final = traj.status[-1] if len(traj.t) else np.zeros_like(traj.present, dtype=np.int8)
    n = int(traj.present.sum())
    accel = np.diff(speed, axis=0) / dt
    moving = act[1:] & act[:-1]
    J = float(np.sum(np.where(act, (M - speed) ** 2 + cfg.reward.setpoint_weight * np.sum(dr ** 2, -1), 0.0)) * dt)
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
    }
