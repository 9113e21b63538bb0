"""``cavftc warmup``: compile every numba kernel a run uses, once, so that the first run after an install
starts at once.

numba compiles a kernel on its first call and, with ``cache=True``, keeps the machine code beside the
sources (``__pycache__/*.nbi``, ``*.nbc``), where every later process finds it.  On a fresh install the
first ``reset()`` of the env therefore takes most of a minute (measured on this project's 2-core machine:
45 s cold, 0.1 s cached; README, "Install").  ``scripts/setup.sh`` runs this after each install, so the
checkout's commands and tests start warm; after a wheel install run ``cavftc warmup`` once.

The runs are small but take every compiled path of the usual commands: the PettingZoo env (reset, step),
:func:`cavenv.rollout` with the nominal controller, the collaborative FTC and the CBF-QP through a fault,
the batched and vector views, and scenarios of the fixed-time light and the all-way stop.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import numpy as np

from cavenv import cavftc_v0, make_config, rollout
from cavenv.schedule import UnmetDemandWarning
from cavftc.controllers.prediction import advanced_by_age
from cavftc.controllers.registry import make_controller
from cavftc.presets import preset_path


def _env() -> None:
    env = cavftc_v0.parallel_env()
    env.reset(seed=0)
    env.step({a: np.zeros(2, np.float32) for a in env.agents})


def _rollouts() -> None:
    cfg = make_config(preset_path("reproduce.yaml"), horizon=6.0, max_delta_r=1000.0)  # its fault is at 5 s
    for name in ("nominal", "ftc", "cbf_qp"):
        rollout(cfg, make_controller(name), seed=688)
    # the FTC's carrying forward of old messages, which the ideal channel above never takes (a lossy one does:
    # the safety sweep's workers compiled it on their first cell)
    advanced_by_age(cfg, np.array([[0.0, 0.0, 10.0, 0.0]]), np.array([0.1]), np.zeros(1), np.zeros(1))


def _batched() -> None:
    venv = cavftc_v0.batched_env(num_envs=2, seed=0)
    venv.reset()
    venv.step(np.zeros((2, venv.n_agents, 2), np.float32))
    vec = cavftc_v0.vector_env(num_scenarios=2, seed=0)
    vec.reset(seed=0)
    vec.step(np.zeros((vec.num_envs, 2), np.float32))


def _schedulers() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnmetDemandWarning)  # 20 s cannot schedule the presets' whole demand
        for preset in ("fixed_time_light.yaml", "all_way_stop.yaml"):
            rollout(make_config(preset_path(preset), horizon=20.0), None, seed=0)


STEPS: dict[str, Callable[[], None]] = {"env": _env, "rollouts": _rollouts, "batched": _batched,
                                        "schedulers": _schedulers}


def warm_caches(report: Callable[[str], None] = print) -> dict[str, float]:
    """Run :data:`STEPS` in order; return the seconds each took (compilation included on a cold cache)."""
    seconds = {}
    for name, step in STEPS.items():
        t0 = time.perf_counter()
        step()
        seconds[name] = time.perf_counter() - t0
        report(f"{name}: {seconds[name]:.1f} s")
    return seconds
