"""The interface every decision law implements, and what it is allowed to see.

A controller never reads simulator internals: at each decision instant it gets a
:class:`ControllerInput` with what the vehicles broadcast over V2V (docs/design.md,
note 11) and returns the set-point increments Delta r (N, 2) [m] of (16).  Controllers live
in the ``controllers`` package; ``cavenv`` only defines the interface, so imports go one way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .config import CAVConfig


@dataclass(frozen=True)
class ControllerInput:
    """What is known at a decision instant t (arrays over the vehicle axis N).

    :param t: time [s].
    :param X: (N, 4) the newest received states [p, q, p_dot, q_dot] ([m], [m], [m/s], [m/s]),
        sent ``age`` seconds ago (:mod:`cavenv.v2v_channel`); zero rows for vehicles not on
        the road or not heard from yet.
    :param active: (N,) bool, vehicle is driving.
    :param r_nominal: (N, 2) [m] nominal set-points r* at t.
    :param f_hat: (N,) [m/s^2] fault estimates from the messages received (:mod:`cavenv.diagnosis`).
    :param detected: (N,) bool, the vehicle has declared a fault.
    :param route: (N,) route index of each vehicle.
    :param pred: (N,) coupled same-lane predecessor, -1 for none.
    :param plan: (N, P, 4) the reserved speed profiles (the reservation every vehicle shares,
        :mod:`cavenv.schedule`), from which r* at future times follows.
    :param f_true: (N,) [m/s^2] the true faults, given only to controllers that declare
        ``privileged = True`` (oracle baselines); None otherwise.
    :param age: (N,) [s] age of each row of X (inf: nothing received); None means all 0.
    :param wrecks: (N, 4) the newest received states of the vehicles that crashed and stand on
        the road as obstacles, NaN rows for the others; None means no wreck is known.
    """

    t: float
    X: np.ndarray
    active: np.ndarray
    r_nominal: np.ndarray
    f_hat: np.ndarray
    detected: np.ndarray
    route: np.ndarray
    pred: np.ndarray
    plan: np.ndarray
    f_true: np.ndarray | None = None
    age: np.ndarray | None = None
    wrecks: np.ndarray | None = None


@runtime_checkable
class Controller(Protocol):
    """A decision law: ``reset`` once per episode, then ``act`` every decision step."""

    name: str

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        """Prepare for a new episode of ``config``."""

    def act(self, obs: ControllerInput) -> np.ndarray:
        """Set-point increments Delta r, shape (N, 2) [m]; rows of inactive vehicles ignored."""


def loop_command(cfg: CAVConfig, obs: ControllerInput, idx: np.ndarray | slice, dr_p: np.ndarray | None = None,
                 forget_stale: bool = False) -> np.ndarray:
    r"""The loop's commanded acceleration of (2) [m/s^2] of vehicles ``idx``, from what ``obs`` holds:

    .. math:: a^{cmd} = k_p (r^*_p + \Delta r_p - p) - k_d \dot p + u^c,\qquad
              u^c = k_c (\dot p_{pred} - \dot p)

    with the increments ``dr_p`` [m] (None: 0) and the coupling while the coupled predecessor is on the
    road (with ``forget_stale``, also only while its newest message is at most ``channel.max_age`` old,
    as the plant's coupling forgets it on a lossy channel).  Without the fault: the controllers add f-hat
    where they model it.  Used by the CBF-QP's model and the FTC's effectiveness monitor."""
    v = cfg.vehicle
    X = obs.X[idx]
    j = obs.pred[idx]
    coupled = (j >= 0) & obs.active[np.maximum(j, 0)]
    if forget_stale and obs.age is not None and not cfg.channel_ideal:
        coupled &= obs.age[np.maximum(j, 0)] <= cfg.channel.max_age + 1e-9
    uc = np.where(coupled, v.kc * (obs.X[np.maximum(j, 0), 2] - X[:, 2]), 0.0)
    r = obs.r_nominal[idx, 0] if dr_p is None else obs.r_nominal[idx, 0] + dr_p
    return v.kp * (r - X[:, 0]) - v.kd * X[:, 2] + uc
