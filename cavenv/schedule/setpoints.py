"""The nominal set-point r* of the reserved profiles through the PD loop and coupling of (2)
(:mod:`cavenv.schedule`, "Set-point")."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..config import CAVConfig
from .profiles import profile_eval
from .reservation import Scenario


def nominal_setpoints(cfg: CAVConfig, sc: Scenario, t: np.ndarray) -> np.ndarray:
    """Planned r* (len(t), n, 2) [m] of a scenario at times t [s]; see :func:`plan_setpoints`."""
    return plan_setpoints(cfg, sc.phases, sc.pred, sc.present, t)


def plan_setpoints(cfg: CAVConfig, phases: np.ndarray, pred: np.ndarray, present: np.ndarray,
                   t: np.ndarray) -> np.ndarray:
    """Planned r* (len(t), n, 2) [m] at times t [s] from the reserved profiles ``phases``.

    The coupling is taken as on from the predecessor's start; the simulator evaluates the same
    law with the coupling that is actually on (both on the road), and the two differ only after
    a predecessor leaves.  Zeros before a vehicle starts.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.zeros((t.shape[0], phases.shape[0], 2))
    _setpoints_into(t, phases, pred, present, cfg.vehicle.kp, cfg.vehicle.kd, cfg.vehicle.kc, out)
    return out


@njit(cache=True)
def _setpoints_into(t, phases, pred, present, kp, kd, kc, out):
    for k in range(t.shape[0]):
        for i in range(phases.shape[0]):
            if present[i] and t[k] >= phases[i, 0, 0]:
                j = pred[i]
                coupled = j if j >= 0 and t[k] >= phases[j, 0, 0] else -1
                out[k, i, 0] = setpoint_p(phases, i, coupled, t[k], kp, kd, kc)


@njit(cache=True, inline="always")
def setpoint_p(phases, i, j, t, kp, kd, kc):
    """Longitudinal r*_p [m] of vehicle i at time t [s]; ``j`` is the vehicle it is coupled
    to at t (-1: none), whose planned speed the feedforward cancels (module docstring)."""
    s, v, a = profile_eval(phases[i], t)
    extra = a + kd * v
    if j >= 0:
        _, vj, _ = profile_eval(phases[j], t)
        extra -= kc * (vj - v)
    return s + extra / kp
