"""The nominal controller: no fault tolerance, r = r* (Delta r = 0)."""

from __future__ import annotations

import numpy as np

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput


class NominalController:
    """Zero set-point increments: every vehicle tracks its nominal set-point r*."""

    name = "nominal"

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        """Nothing to prepare."""

    def act(self, obs: ControllerInput) -> np.ndarray:
        """Delta r = 0, shape (N, 2) [m]."""
        return np.zeros((obs.X.shape[0], 2))
