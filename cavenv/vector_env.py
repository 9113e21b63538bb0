r"""The vectorised training view: B scenarios of ``n_max`` agent slots stepped in one kernel call.

>>> from cavenv import cavftc_v0
>>> venv = cavftc_v0.batched_env(num_envs=8, seed=0)
>>> obs, info = venv.reset()
>>> obs.shape, obs.dtype, info["alive"].shape
((8, 10, 43), dtype('float32'), (8, 10))
>>> obs, rewards, terminations, truncations, info = venv.step(np.zeros((8, 10, 2), np.float32))

Slots and agents
    Slot (b, i) is vehicle ``cav_i`` of scenario b.  ``info["alive"]`` (B, n_max) marks the slots
    whose vehicle is driving in the observations returned: only they are agents at this step.
    Observations of other slots are zero, their actions are ignored (Delta r = 0, as the
    PettingZoo view does for agents without an action), and their rewards, terminations and
    truncations are 0 / False.

Observations, actions
    ``(B, n_max, obs_dim)`` float32, built in compiled code, the layout of
    :mod:`cavenv.observations` (with ``normalize_observations=True`` divided by its fixed
    scales, all O(1): :func:`cavenv.observations.observation_scale`); actions ``(B, n_max, 2)``:
    Delta r [m] clipped to ``max_delta_r``, or with ``normalize_actions=True`` values in [-1, 1] scaled to it.
    NaN or infinite actions of alive slots raise ``ValueError``.

Rewards, terminations, truncations
    ``(B, n_max)`` each, kept apart (:mod:`cavenv.episode`; the same reward as the PettingZoo
    view).  A slot terminates when its vehicle exits or collides; every alive slot of a
    scenario truncates at the horizon or after ``max_cycles`` env steps of the scenario.

Auto-reset
    A scenario whose vehicles have all finished, or that was truncated, restarts in the same
    call with a new scenario; ``info["final_observation"]`` (B, n_max, obs_dim) holds, for the
    slots that ended at this step, their last observation (zeros elsewhere) and
    ``info["reset"]`` (B,) the rows that restarted.  Episode e of row b is drawn from the seed
    ``SeedSequence((seed, b, e))`` (``info["episode_seed"]``): with ``scenario_pool=None``
    (the default) its scenario is exactly that of ``parallel_env().reset(seed=episode_seed)``,
    so results do not depend on the batch size or on when other rows reset.  Building a
    scenario (the FCFS reservation) takes milliseconds; ``scenario_pool=P`` builds P scenarios
    once (from seeds ``SeedSequence((seed, "pool", p))``) and each reset takes one of them
    (drawn from the episode seed) with a fresh noise and channel key, for training where
    episodes are short against the build time.  ``scenario_hook(scenario, rng)`` may change each
    new scenario (e.g. draw its fault: a training curriculum), with the episode's generator.

Info
    ``info`` holds (B, n_max) arrays of the step (:func:`cavenv.episode.step_info_arrays`:
    distances, violation times, energy, the part of J of (12)), ``alive``, ``reset``,
    ``episode_seed`` (B,), ``final_observation``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import fields, replace
from typing import Any

import numpy as np

from .config import CAVConfig, check_int, make_config
from .counter_rng import draw_key
from .episode import (
    advance_env_step,
    empty_carry,
    episode_over,
    horizon_reached,
    reset_rows,
    reward_weights,
    step_info_arrays,
)
from .geometry import C_LTOT
from .observations import build_observations_batch, obs_bounds, obs_dim, observation_scale, route_geometry
from .schedule import Scenario, build_scenario
from .simulator import DRIVING, BatchScenario, SimParams, SimState

# the env's own arrays of a get_state() snapshot: name -> attribute
_STATE_ARRAYS = {"episode": "_episode", "episode_seeds": "episode_seeds", "cycles": "_cycles", "carry": "_carry",
                 "carrying": "_carrying", "obs": "_obs"}

__all__ = ["CAVFTCVectorEnv", "episode_seed"]


def episode_seed(root: int, row: int, episode: int) -> int:
    """The seed of episode ``episode`` of row ``row`` for the root seed ``root``."""
    return int(np.random.SeedSequence((root, row, episode)).generate_state(1, np.uint64)[0] >> np.uint64(1))


class CAVFTCVectorEnv:
    """B scenarios stepped together; see the module docstring for the specification."""

    render_mode = None  # no rendering: render a scenario with parallel_env(render_mode=...) instead

    def __init__(self, num_envs: int, config: CAVConfig | dict | str | None = None, seed: int | None = None,
                 scenario_pool: int | None = None, normalize_actions: bool = False, max_cycles: int | None = None,
                 scenario_hook: Callable[[Scenario, np.random.Generator], Scenario] | None = None,
                 normalize_observations: bool = False, **overrides: Any):
        self.num_envs = check_int("num_envs", num_envs, 1)
        self.scenario_pool = check_int("scenario_pool", scenario_pool, 1, optional=True)
        self.max_cycles = check_int("max_cycles", max_cycles, 1, optional=True)
        self._root = check_int("seed", seed, 0, optional=True)
        self.config = make_config(config, **overrides)
        self.params = SimParams.from_config(self.config)
        self._weights = reward_weights(self.config)
        self.n_agents = self.config.max_vehicles
        self.obs_dim = obs_dim(self.config)
        self._lanes = route_geometry(self.config)  # the route geometry of observation version 1
        longest = float(self.params.inter.table[:, C_LTOT].max())
        self.obs_low, self.obs_high = obs_bounds(self.config, longest)
        if not isinstance(normalize_observations, (bool, np.bool_)):
            raise ValueError(f"normalize_observations: expected True or False, got {normalize_observations!r}")
        self._obs_scale = None
        if normalize_observations:  # cavenv.observations: every entry O(1)
            self._obs_scale = observation_scale(self.config, longest).astype(np.float32)
            self.obs_low, self.obs_high = self.obs_low / self._obs_scale, self.obs_high / self._obs_scale
        self.normalize_actions = bool(normalize_actions)
        self.action_bound = 1.0 if self.normalize_actions else float(self.config.max_delta_r)
        if scenario_hook is not None and not callable(scenario_hook):
            raise ValueError(f"scenario_hook: expected None or a callable (Scenario, Generator) -> Scenario, "
                             f"got {type(scenario_hook).__name__}")
        self.scenario_hook = scenario_hook
        self._pool: list[Scenario] | None = None
        self._state: SimState | None = None
        self._batch: BatchScenario | None = None
        B, N = self.num_envs, self.n_agents
        self._episode = np.zeros(B, dtype=np.int64)
        self.episode_seeds = np.zeros(B, dtype=np.int64)
        self._cycles = np.zeros(B, dtype=np.int64)
        self._carry = empty_carry((B, N))
        self._carrying = np.zeros((), dtype=np.bool_)  # _carry holds a partial step (episode.advance_env_step)
        self._obs = np.zeros((B, N, self.obs_dim), np.float32)
        self._pose = np.zeros((B, N, 3))
        self._all_rows = np.ones(B, dtype=np.bool_)

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Start a new episode in every row; ``seed`` replaces the root seed (None: keep it, or
        draw one from the OS if there is none)."""
        if seed is not None:
            self._root, self._pool = check_int("seed", seed, 0), None
        if self._root is None:
            self._root = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> np.uint64(1))
        B = self.num_envs
        self._episode[:] = 0
        rows = np.arange(B)
        scenarios = self._draw(rows)
        self._batch = BatchScenario.stack(scenarios)
        state = SimState.initial(self.params, self._batch)
        self._state = replace(state, k=np.zeros(B, dtype=np.int64))
        self._cycles[:] = 0
        self._carry = empty_carry((B, self.n_agents))
        self._carrying[...] = False
        obs = self._observe(self._all_rows)
        alive = self._state.status == DRIVING
        obs[~alive] = 0.0
        return obs, {"alive": alive, "episode_seed": self.episode_seeds.copy()}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """One env step of every scenario (module docstring)."""
        if self._state is None:
            raise RuntimeError("step() before reset(): call venv.reset(seed=...) first")
        cfg, st = self.config, self._state
        alive = st.status == DRIVING
        dr = self._actions(actions, alive)
        st, acc, rewards, terminated, carrying = advance_env_step(self.params, self._batch, st, dr, cfg.substeps,
                                                                  self._carry, bool(self._carrying), self._weights)
        self._state = st
        self._carrying[...] = carrying
        self._cycles += 1
        rewards = np.where(alive, rewards, 0.0).astype(np.float32)
        terminated &= alive
        row_trunc = horizon_reached(cfg, st.k)
        if self.max_cycles is not None:
            row_trunc |= self._cycles >= self.max_cycles
        truncated = alive & ~terminated & row_trunc[:, None]
        info = step_info_arrays(acc, st)
        info = {key: np.where(alive, value, 0) if value.dtype != np.bool_ else value & alive
                for key, value in info.items()}
        self._obs = np.empty_like(self._obs)  # a new buffer each step: the one returned is the caller's
        obs = self._observe(self._all_rows)
        ended = terminated | truncated
        final = np.zeros_like(obs)
        final[ended] = obs[ended]
        reset = row_trunc | episode_over(self._batch, st)
        if reset.any():
            rows = np.flatnonzero(reset)
            self._episode[rows] += 1
            reset_rows(self.params, self._batch, st, rows, self._draw(rows))
            self._cycles[rows] = 0
            self._carry[rows] = empty_carry((len(rows), self.n_agents))
            self._observe(reset)
        alive_now = st.status == DRIVING
        obs[~alive_now] = 0.0
        info.update(alive=alive_now, reset=reset, final_observation=final, episode_seed=self.episode_seeds.copy())
        return obs, rewards, terminated, truncated, info

    def close(self) -> None:
        """Nothing to release (kept for the vector-env protocol)."""

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything :meth:`step` depends on, as named arrays (copies, ``np.savez``-ready): the root
        seed, the batch's scenarios (``batch.<field>``), the simulator state (``state.<field>``), each row's
        episode counter and seed, its cycle count, the accumulators carried over a partial step and the
        observation buffer.  :meth:`set_state` on an env of the same config and size continues
        bit for bit (a scenario pool is rebuilt from the root seed)."""
        if self._state is None:
            raise RuntimeError("get_state() before reset(): there is no state yet")
        out = {"root": np.array(self._root, dtype=np.int64)}
        out.update({f"batch.{f.name}": getattr(self._batch, f.name).copy() for f in fields(BatchScenario)})
        out.update({f"state.{f.name}": np.array(getattr(self._state, f.name), copy=True) for f in fields(SimState)})
        out.update({name: getattr(self, attr).copy() for name, attr in _STATE_ARRAYS.items()})
        return out

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Continue from a :meth:`get_state` snapshot (arrays copied in).

        :raises ValueError: a missing or unknown entry, or an array whose shape is not this env's (named)."""
        want = {"root", *(f"batch.{f.name}" for f in fields(BatchScenario)),
                *(f"state.{f.name}" for f in fields(SimState)), *_STATE_ARRAYS}
        missing, unknown = sorted(want - set(state)), sorted(set(state) - want)
        if missing or unknown:
            raise ValueError(f"state: missing {missing}, unknown {unknown}; expected the keys of get_state()")
        for name, attr in _STATE_ARRAYS.items():
            if np.shape(state[name]) != getattr(self, attr).shape:
                raise ValueError(f"state[{name!r}]: shape {np.shape(state[name])}, expected "
                                 f"{getattr(self, attr).shape} (num_envs = {self.num_envs}, "
                                 f"max_vehicles = {self.n_agents})")
        self._root, self._pool = int(state["root"]), None
        self._batch = BatchScenario(*(np.array(state[f"batch.{f.name}"], copy=True) for f in fields(BatchScenario)))
        self._state = SimState(*(np.array(state[f"state.{f.name}"], copy=True) for f in fields(SimState)))
        for name, attr in _STATE_ARRAYS.items():
            getattr(self, attr)[...] = state[name]

    # ------------------------------------------------------------------ internals
    def _draw(self, rows: np.ndarray) -> list[Scenario]:
        """New scenarios for ``rows`` (their episode counters already advanced)."""
        out = []
        for b in rows:
            s = episode_seed(self._root, int(b), int(self._episode[b]))
            self.episode_seeds[b] = s
            rng = np.random.default_rng(s)
            if self.scenario_pool is None:
                sc = build_scenario(self.config, self.params.inter, rng)
            else:
                if self._pool is None:
                    self._pool = [build_scenario(self.config, self.params.inter, np.random.default_rng(
                        np.random.SeedSequence((self._root, 0x706F6F6C, p)))) for p in range(self.scenario_pool)]
                sc = self._pool[int(rng.integers(self.scenario_pool))]
                sc = replace(sc, key=np.array(draw_key(rng), dtype=np.uint64))
            if self.scenario_hook is not None:
                sc = self.scenario_hook(sc, rng)
            out.append(sc)
        return out

    def _observe(self, rows: np.ndarray) -> np.ndarray:
        """Observations of ``rows`` (B,) bool into the buffer, which is returned."""
        cfg, st, b = self.config, self._state, self._batch
        v = cfg.vehicle
        build_observations_batch(st.Y, st.status, b.route, self.params.inter.table, b.phases, b.pred, st.f_hat,
                                 st.detected, st.k, cfg.dt, v.kp, v.kd, v.kc, cfg.n_neighbors, cfg.v2v_range,
                                 st.rx_s, st.rx_y, cfg.channel.max_age, *self._lanes, rows, self._obs, self._pose)
        if self._obs_scale is not None:
            self._obs[rows] /= self._obs_scale
        return self._obs

    def _actions(self, actions: Any, alive: np.ndarray) -> np.ndarray:
        B, N = self.num_envs, self.n_agents
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"actions: expected real numbers of shape ({B}, {N}, 2), got "
                             f"{type(actions).__name__}") from None
        if a.shape != (B, N, 2):
            raise ValueError(f"actions: expected shape ({B}, {N}, 2) (num_envs, n_max, Delta r), got {a.shape}")
        a = np.where(alive[..., None], a, 0.0)
        if not np.isfinite(a).all():
            b, i = np.argwhere(~np.isfinite(a).all(axis=-1))[0]
            raise ValueError(f"actions[{b}, {i}]: NaN or infinite; expected finite values in "
                             f"[-{self.action_bound}, {self.action_bound}]")
        np.clip(a, -self.action_bound, self.action_bound, out=a)
        if self.normalize_actions:
            a *= self.config.max_delta_r
        return a
