r"""The Gymnasium vector view: every vehicle slot of B scenarios is one sub-environment.

>>> import numpy as np
>>> from cavenv import cavftc_v0
>>> envs = cavftc_v0.vector_env(num_scenarios=4, seed=0)
>>> envs.num_envs, envs.single_observation_space.shape, envs.single_action_space.shape
(40, (44,), (2,))
>>> obs, info = envs.reset(seed=0)
>>> obs, rewards, terminations, truncations, info = envs.step(np.zeros((40, 2), np.float32))

It follows :class:`gymnasium.vector.VectorEnv` so that Gymnasium's vector wrappers
(``RecordEpisodeStatistics``, ``NormalizeObservation``, ``ClipAction``, ``NormalizeReward``) and
CleanRL-style training loops run on it unchanged, with one policy for all vehicles (parameter
sharing, as SuperSuit presents a PettingZoo env as a vector env with one sub-environment per
agent).  Underneath is the batched view :class:`cavenv.vector_env.CAVFTCVectorEnv`, which steps
the B scenarios in one kernel call; its (B, n_max, ...) arrays are flattened row-major, so
sub-environment ``b * n_max + i`` is vehicle ``cav_i`` of scenario b.

Spaces
    ``single_observation_space``: Box of ``obs_dim + 1`` float32: the observation of
    :mod:`cavenv.observations` (raw units, [m], [m/s], [m/s^2]; O(1) by fixed scales with
    ``normalize_observations=True``) and a presence flag, 1 while the slot's vehicle drives.
    ``single_action_space``: Box of 2 float32, (Delta r_p, Delta r_q) [m] within ``max_delta_r``
    (or [-1, 1] scaled to it with ``normalize_actions=True``).
    ``observation_space`` / ``action_space`` are their batches of ``num_envs`` = B x n_max.

Slots without a vehicle
    Before its vehicle enters and after it has left, a slot is *padding*: observation zero
    (presence 0), reward 0, not terminated, not truncated, action ignored.  A sub-environment's
    episode is therefore the padding before a vehicle and the vehicle's life on the road: it
    ends when the vehicle exits or collides (terminated) or drives at the horizon or at
    ``max_cycles`` (truncated), so ``RecordEpisodeStatistics`` reports one episode per vehicle,
    with its return; its length counts the padding steps before the vehicle entered too.
    ``info["alive"]`` marks the slots whose observation returned is of a vehicle still driving.

Auto-reset (``metadata["autoreset_mode"]`` = ``AutoresetMode.NEXT_STEP``, Gymnasium's default)
    The step at which a slot's vehicle ends returns that vehicle's last observation (presence 1)
    with ``terminated`` or ``truncated``; the next step is the slot's reset step: its action is
    ignored, it returns reward 0, not terminated, not truncated, and the slot's next
    observation.  NEXT_STEP is the mode Gymnasium's observation wrappers
    (``NormalizeObservation``) accept.  The batched view underneath restarts a scenario in the
    call in which it ends (all its vehicles finished, or its horizon), so a vehicle that drives
    from the first step of the new scenario in a slot that is at its reset step is driven with
    Delta r = 0 for that one decision step, and that step's reward is in no episode; if it ends
    in that very step (only with ``max_cycles=1`` in practice), its end is not reported.
    Episode seeds are those of the batched view (``info["episode_seed"]``, per
    sub-environment), so results do not depend on B.

Info
    The per-slot step arrays of :func:`cavenv.episode.step_info_arrays` (``min_distance`` [m],
    ``energy_J`` [J], ``objective`` [m^2/s], ``collided``, ...) flattened to (num_envs,), each
    with its ``_key`` mask (the slots that were agents at this step and not at their reset step),
    plus ``alive`` and ``episode_seed``.

Rewards are those of the PettingZoo view (:func:`cavenv.episode.settle_step`), float64.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import CAVConfig, check_int
from .schedule import Scenario
from .vector_env import CAVFTCVectorEnv

__all__ = ["SlotVectorEnv"]

_CORE_INFO = ("alive", "reset", "final_observation", "episode_seed")  # the batched view's own keys


class SlotVectorEnv(VectorEnv):
    """A :class:`gymnasium.vector.VectorEnv` of B x n_max vehicle slots (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_scenarios: int, config: CAVConfig | dict | str | None = None, seed: int | None = None,
                 scenario_pool: int | None = None, normalize_actions: bool = False, max_cycles: int | None = None,
                 scenario_hook: Callable[[Scenario, np.random.Generator], Scenario] | None = None,
                 normalize_observations: bool = False, **overrides: Any):
        num_scenarios = check_int("num_scenarios", num_scenarios, 1)
        self.core = CAVFTCVectorEnv(num_scenarios, config, seed=seed, scenario_pool=scenario_pool,
                                    normalize_actions=normalize_actions, max_cycles=max_cycles,
                                    scenario_hook=scenario_hook, normalize_observations=normalize_observations,
                                    **overrides)
        core = self.core
        self.config = core.config
        self.num_scenarios, self.n_agents = core.num_envs, core.n_agents
        self.num_envs = self.num_scenarios * self.n_agents
        low = np.append(core.obs_low, 0.0).astype(np.float32)
        high = np.append(core.obs_high, 1.0).astype(np.float32)
        self.single_observation_space = gymnasium.spaces.Box(low, high, (core.obs_dim + 1,), np.float32)
        bound = core.action_bound
        self.single_action_space = gymnasium.spaces.Box(-bound, bound, (2,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._alive = np.zeros(self.num_envs, dtype=np.bool_)
        self._pending = np.zeros(self.num_envs, dtype=np.bool_)  # slots at their reset step

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start every scenario anew; ``seed`` (one int) is the root seed of all episodes (None: keep
        the current one, or draw one).  No reset options exist: ``options`` must be None or empty."""
        if options:
            raise ValueError(f"reset: unknown options {sorted(options)}; this env takes none (configure it "
                             f"when building it: cavftc_v0.vector_env(num_scenarios, config=..., **overrides))")
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError(f"reset: seed must be one int, the root seed of all sub-environments (their episode "
                             f"seeds derive from it), got {type(seed).__name__}")
        super().reset(seed=seed)
        obs, info = self.core.reset(seed=seed)
        self._alive = info["alive"].reshape(-1)
        self._pending[:] = False
        return self._flat_obs(obs, info["alive"]), {"alive": self._alive.copy(),
                                                    "episode_seed": self._slot_seeds(info["episode_seed"])}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """One decision step of every slot (module docstring); ``actions`` (num_envs, 2)."""
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"actions: expected real numbers of shape ({self.num_envs}, 2), got "
                             f"{type(actions).__name__}") from None
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions: expected shape ({self.num_envs}, 2) (num_envs = num_scenarios x n_max "
                             f"= {self.num_scenarios} x {self.n_agents}, Delta r), got {a.shape}")
        pending = self._pending
        a = np.where(pending[:, None], 0.0, a)
        B, N = self.num_scenarios, self.n_agents
        obs, rew, term, trunc, core_info = self.core.step(a.reshape(B, N, 2))
        counted = self._alive & ~pending
        term, trunc = term.reshape(-1) & ~pending, trunc.reshape(-1) & ~pending
        ended = term | trunc
        rewards = np.where(pending, 0.0, rew.reshape(-1).astype(np.float64))
        flat = self._flat_obs(obs, core_info["alive"])
        if ended.any():
            flat[ended] = self._flat_obs(core_info["final_observation"], np.ones((B, N)))[ended]
        infos: dict[str, Any] = {}
        for key, value in core_info.items():
            if key not in _CORE_INFO:
                infos[key], infos["_" + key] = value.reshape(-1), counted
        self._alive = core_info["alive"].reshape(-1) & ~ended  # an ended slot returned its last observation
        self._pending = ended
        every = np.ones(self.num_envs, dtype=np.bool_)
        infos.update(alive=self._alive.copy(), _alive=every, episode_seed=self._slot_seeds(core_info["episode_seed"]),
                     _episode_seed=every)
        return flat, rewards, term, trunc, infos

    def close_extras(self, **kwargs: Any) -> None:
        self.core.close()

    def _flat_obs(self, obs: np.ndarray, present: np.ndarray) -> np.ndarray:
        out = np.empty((self.num_envs, obs.shape[-1] + 1), np.float32)
        out[:, :-1] = obs.reshape(self.num_envs, -1)
        out[:, -1] = present.reshape(-1)
        return out

    def _slot_seeds(self, row_seeds: np.ndarray) -> np.ndarray:
        return np.repeat(row_seeds, self.n_agents)
