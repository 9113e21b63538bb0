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
