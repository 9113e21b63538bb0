"""The fault mix PPO trains on: one fault (or none) drawn per episode.

Classes, each with its probability (``FaultMix.weights``):

==========  ===========================================================================
none        no fault
small       ``bias`` of -0.3 ... -1 m/s^2 (where the linear theta-law (17) applies)
large_bias  ``bias`` of -3 ... -5 m/s^2
loss        ``loss_of_effectiveness`` of 0.7 ... 0.95 (share of the command lost)
stop        ``stop``: an accident, the car brakes at ``vehicle.emergency_decel`` and stays
==========  ===========================================================================

The faulty vehicle is drawn uniformly among the scenario's vehicles and the onset uniformly
in [``onset_min``, ``onset_max``] [s], so faults happen before, in and after the box.  Drawn
from the episode's generator, so a training run is reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cavenv.config import FAULT_KINDS
from cavenv.schedule import FAULT_NONE, Scenario

CLASSES = ("none", "small", "large_bias", "loss", "stop")
_RANGES = {"small": ("bias", -1.0, -0.3), "large_bias": ("bias", -5.0, -3.0),
           "loss": ("loss_of_effectiveness", 0.7, 0.95), "stop": ("stop", 0.0, 0.0)}


@dataclass(frozen=True)
class FaultMix:
    """Probabilities of the fault classes (module docstring) and the onset window [s]."""

    weights: tuple[float, ...] = (0.2, 0.3, 0.15, 0.15, 0.2)
    onset_min: float = 1.0
    onset_max: float = 15.0

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float)
        if w.shape != (len(CLASSES),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"fault_mix.weights: expected {len(CLASSES)} non-negative numbers for {CLASSES} "
                             f"with a positive sum, got {self.weights!r}")
        if not (0.0 <= self.onset_min <= self.onset_max):
            raise ValueError(f"fault_mix.onset_min, onset_max: expected 0 <= onset_min <= onset_max [s], got "
                             f"{self.onset_min}, {self.onset_max}")

    def __call__(self, scenario: Scenario, rng: np.random.Generator) -> Scenario:
        """``scenario`` with one fault drawn from the mix (the hook of the vector env)."""
        w = np.asarray(self.weights, dtype=float)
        cls = CLASSES[int(rng.choice(len(CLASSES), p=w / w.sum()))]
        fault = scenario.fault.copy()
        fault[:, 0] = FAULT_NONE
        present = np.flatnonzero(scenario.present)
        if cls == "none" or not len(present):
            return replace(scenario, fault=fault)
        kind, lo, hi = _RANGES[cls]
        vehicle = int(rng.choice(present))
        onset = float(rng.uniform(self.onset_min, self.onset_max))
        fault[vehicle] = (FAULT_KINDS.index(kind), onset, float(rng.uniform(lo, hi)), 5.0)
        return replace(scenario, fault=fault)
