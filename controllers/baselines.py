"""Baselines a reviewer expects beside the collaborative FTC, all behind one interface.

* :class:`LocalAccommodation`: the faulty vehicle cancels its own estimate,
  Delta r_{p,i} = -f_hat_i / k_p (exact for a constant acceleration fault in steady state, since
  k_p Delta r_p enters p_ddot like f); nobody else reacts.  Breaks (17b) on purpose.
* :class:`FixedTheta`: the law (17a) with one constant gain for every healthy vehicle,
  Delta r_{p,j} = theta f_hat_i p_dot_j, no optimisation.
* :class:`OracleFTC`: the collaborative FTC fed the true fault and its true onset instead of
  the observer's estimate and detection (needs privileged information: ``privileged = True``).

:class:`~cavftc.controllers.nominal.NominalController` (no FTC) lives in ``nominal.py``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput

from .collaborative_ftc import CollaborativeFTC


def _primary_fault(obs: ControllerInput) -> tuple[np.ndarray, float]:
    """(faulty mask, estimate of the largest declared fault)."""
    faulty = obs.detected & obs.active
    if not faulty.any():
        return faulty, 0.0
    f = obs.f_hat[faulty]
    return faulty, float(f[np.argmax(np.abs(f))])


class LocalAccommodation:
    """Only the faulty vehicle acts: Delta r_{p,i} = -f_hat_i / k_p [m]."""

    name = "local"

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.kp = config.vehicle.kp

    def act(self, obs: ControllerInput) -> np.ndarray:
        dr = np.zeros((obs.X.shape[0], 2))
        faulty = obs.detected & obs.active
        dr[faulty, 0] = -obs.f_hat[faulty] / self.kp
        return dr


class FixedTheta:
    """(17a) with a fixed gain: Delta r_{p,j} = theta f_hat_i p_dot_j for every healthy j.

    :param theta: the gain [s^3/m]; > 0 slows healthy vehicles down when the fault brakes.
    """

    name = "fixed_theta"

    def __init__(self, theta: float = 0.3):
        if not np.isfinite(theta):
            raise ValueError(f"theta: expected a finite gain [s^3/m], got {theta}")
        self.theta = float(theta)

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        """Nothing to prepare."""

    def act(self, obs: ControllerInput) -> np.ndarray:
        dr = np.zeros((obs.X.shape[0], 2))
        faulty, f = _primary_fault(obs)
        if faulty.any():
            healthy = obs.active & ~faulty
            dr[healthy, 0] = self.theta * f * obs.X[healthy, 2]
        return dr


class OracleFTC(CollaborativeFTC):
    """The collaborative FTC with the true fault f and its true onset (an upper bound)."""

    privileged = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.name = "oracle_ftc"

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        super().reset(config, seed)
        self._faulty = np.zeros(config.max_vehicles, dtype=bool)
        self._f_last = np.zeros(config.max_vehicles)

    def act(self, obs: ControllerInput) -> np.ndarray:
        if obs.f_true is None:
            raise ValueError("OracleFTC needs the true fault: run it with cavenv.rollout, which passes f_true "
                             "to controllers with privileged = True")
        # latched from the onset like a declared fault (f reads 0 once the car has left the road)
        on = obs.f_true != 0.0
        self._faulty |= on
        self._f_last = np.where(on, obs.f_true, self._f_last)
        return super().act(replace(obs, f_hat=self._f_last.copy(), detected=self._faulty.copy()))
