"""cavenv: the plant and everything on board for collaborative fault-tolerant control of CAVs.

``from cavenv import cavftc_v0; env = cavftc_v0.parallel_env()`` gives the PettingZoo
environment (``cavftc_v1``: the same with the route-aware observation of version 1);
:func:`rollout` runs one closed-loop episode for research code.
"""

from pathlib import Path

from .numba_cache import drop_stale_caches

# before any kernel loads: numba's caches of this package go when any of its sources changed (numba_cache)
drop_stale_caches(Path(__file__).resolve().parent)

import gymnasium  # noqa: E402

from . import cavftc_v0, cavftc_v1  # noqa: E402
from .config import CAVConfig, FaultConfig, make_config  # noqa: E402
from .controller import Controller, ControllerInput  # noqa: E402
from .metrics import per_vehicle_objective, summarize  # noqa: E402
from .rollout import Trajectory, rollout  # noqa: E402

__all__ = ["cavftc_v0", "cavftc_v1", "CAVConfig", "FaultConfig", "make_config", "Controller", "ControllerInput",
           "Trajectory", "rollout", "summarize", "per_vehicle_objective"]
__version__ = "0.1.0"

# the single-agent Gymnasium view: gymnasium.make("cavftc/Centralised-v0", **config overrides)
gymnasium.register("cavftc/Centralised-v0", entry_point="cavenv.centralised:CentralisedEnv")
