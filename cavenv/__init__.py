"""cavenv: the plant and everything on board for collaborative fault-tolerant control of CAVs.

``from cavenv import cavftc_v0; env = cavftc_v0.parallel_env()`` gives the PettingZoo
environment; :func:`rollout` runs one closed-loop episode for research code.
"""

import gymnasium

from . import cavftc_v0
from .config import CAVConfig, FaultConfig, make_config
from .controller import Controller, ControllerInput
from .metrics import per_vehicle_objective, summarize
from .rollout import Trajectory, rollout

__all__ = ["cavftc_v0", "CAVConfig", "FaultConfig", "make_config", "Controller", "ControllerInput",
           "Trajectory", "rollout", "summarize", "per_vehicle_objective"]
__version__ = "0.1.0"

# the single-agent Gymnasium view: gymnasium.make("cavftc/Centralised-v0", **config overrides)
gymnasium.register("cavftc/Centralised-v0", entry_point="cavenv.centralised:CentralisedEnv")
