"""``cavftc_v1``: :mod:`cavenv.cavftc_v0` with the observation of version 1.

The same environment, dynamics, actions, rewards, infos and views as ``cavftc_v0``; only the
observation differs (``observation_version=1``, table in :mod:`cavenv.observations`): every
neighbour block gains a stopped flag (crashed, or slower than 0.1 m/s as received), and 15 route
features follow the neighbours, from the virtual lanes of the route-pair geometry the CBF-QP and the
FTC use (:mod:`cavenv.route_pairs`): the gap and closing speed to the nearest vehicle ahead on the
ego's own route and to the most urgent vehicle on a route that meets it which is reserved to pass
first (the ego yields; with how far the ego is from that conflict and whether the other car is in
it), each with its braking-distance margin (the CBF-QP's barrier), and to the nearest one reserved
after it (it yields to the ego).  The observation has
``11 + 9 K + 15`` entries (K = ``n_neighbors``; 62 at the default K = 4);
``normalize_observations=True`` divides them by fixed scales, as in v0.

>>> from cavenv import cavftc_v1
>>> env = cavftc_v1.parallel_env()
>>> obs, infos = env.reset(seed=0)
>>> env.observation_space("cav_0").shape
(62,)

Version History
    * v1: the observation of version 1 (PettingZoo versions an env whose observation changes;
      ``cavftc_v0`` keeps its observation).
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from . import cavftc_v0
from .config import CAVConfig

VERSION = 1


def _overrides(overrides: dict) -> dict:
    """The keyword overrides with ``observation_version`` 1; another version is refused."""
    if overrides.get("observation_version", VERSION) != VERSION:
        raise ValueError(f"observation_version: cavftc_v1 has observation version {VERSION}, got "
                         f"{overrides['observation_version']!r} (version 0 is cavftc_v0)")
    return {**overrides, "observation_version": VERSION}


class CAVFTCEnv(cavftc_v0.CAVFTCEnv):
    """The parallel environment of ``cavftc_v0`` with observation version 1 (module docstring)."""

    metadata = {**cavftc_v0.CAVFTCEnv.metadata, "name": "cavftc_v1"}

    def __init__(self, config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
                 **overrides: Any):
        super().__init__(config, render_mode=render_mode, **_overrides(overrides))


def raw_env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
            **overrides: Any) -> CAVFTCEnv:
    """The unwrapped parallel environment."""
    return CAVFTCEnv(config, render_mode=render_mode, **overrides)


def parallel_env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
                 **overrides: Any) -> CAVFTCEnv:
    """The parallel environment (keywords as :func:`cavenv.cavftc_v0.parallel_env`)."""
    return raw_env(config, render_mode=render_mode, **overrides)


def env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None, **overrides: Any):
    """The AEC (agent-by-agent) view of the same environment."""
    return OrderEnforcingWrapper(cavftc_v0._AECView(parallel_env(config, render_mode=render_mode, **overrides)))


def vector_env(num_scenarios: int, seed: int | None = None, config: CAVConfig | dict | str | None = None,
               **overrides: Any):
    """The Gymnasium vector view of :func:`cavenv.cavftc_v0.vector_env`, with observation version 1."""
    return cavftc_v0.vector_env(num_scenarios, seed, config, **_overrides(overrides))


def batched_env(num_envs: int, seed: int | None = None, config: CAVConfig | dict | str | None = None,
                **overrides: Any):
    """The batched view of :func:`cavenv.cavftc_v0.batched_env`, with observation version 1."""
    return cavftc_v0.batched_env(num_envs, seed, config, **_overrides(overrides))
