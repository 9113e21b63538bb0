"""``cavftc_v0``: connected autonomous vehicles crossing a non-signalized intersection.

A PettingZoo **parallel** environment of the CAV group of the paper (eqs. (2)-(5)): each
agent ``cav_i`` is one CAV whose low-level loop tracks a position set-point; the agent
chooses the increment Delta r_i of (16) on top of the nominal set-point r*_i that a
first-come-first-served reservation of the crossing box planned for it.  A fault schedule
(config ``faults``) injects f_i of (2).  The uncertainty of Sec. VII is part of ``step()``:
the V2V channel of (20) (config ``channel``: packet drops, delays, range, beacons), process and
sensor noise (``noise``), air drag (``vehicle.air_drag``), and fault diagnosis from the
messages received (``diagnosis.estimator``: adaptive observer or Kalman filter); all off by
default.  The env is a thin view over the batched simulator (:mod:`cavenv.simulator`, batch of
one); its noise and channel draws come from the reset seed.

>>> from cavenv import cavftc_v0
>>> env = cavftc_v0.parallel_env()
>>> obs, infos = env.reset(seed=0)
>>> len(env.possible_agents), len(env.agents) > 0
(10, True)
>>> actions = {a: env.action_space(a).sample() * 0 for a in env.agents}
>>> obs, rewards, terminations, truncations, infos = env.step(actions)
>>> sorted(infos["cav_0"])[:3]
['collided', 'delta_violation_s', 'energy_J']

Agents
    ``possible_agents`` = ``cav_0 .. cav_{n_max-1}``, numbered in the order they reach the
    crossing box.  An agent joins when its vehicle enters the map (at reset in ``batch``
    demand, except vehicles for which the approach has no room at t = 0: they enter behind the
    others a little later; on arrival in ``poisson`` demand) and leaves when it passes the end of its exit
    road (terminated) or collides (terminated; the wreck stays on the road as an obstacle).
    If no agent is on the road while vehicles are still due, the env runs on until one enters.

Fixed agents (``fixed_agents=True``)
    For RL libraries that expect the same agents at every step (SuperSuit's vector envs,
    TorchRL's ``PettingZooWrapper``, RLlib's ``ParallelPettingZooEnv``): ``agents`` is
    ``possible_agents`` from ``reset()`` until the episode ends.  The observation gets one more
    element, a presence flag (1 while the agent's vehicle drives); an agent whose vehicle has not
    entered yet, has left or never takes part (``n_min < n_max``) gets a zero observation with
    flag 0, reward 0 and no termination, and its action is ignored.  All agents end together:
    they terminate when no vehicle is waiting or driving any more and truncate at the horizon or
    after ``max_cycles`` steps (RLlib ends an episode only when every agent terminates or every
    agent truncates).  There is no run-on: steps with nobody on the road are returned like the
    others.

Action space
    ``Box(-max_delta_r, max_delta_r, (2,), float32)``: Delta r = (Delta r_p, Delta r_q) [m],
    held for ``decision_dt``; with ``normalize_actions=True`` ``Box(-1, 1, (2,))``, scaled to
    +-``max_delta_r``.  Finite values outside the box are clipped to it; NaN or
    infinite values, wrong shapes, values that are not real numbers (strings, complex, None),
    unknown agents and agents that have left raise ``ValueError`` naming the agent and leave the
    env unchanged.  A live agent without an action gets 0.  The AEC view (``env()``)
    checks each agent's action when that agent steps.

Observation space
    ``Box(low, high, (11 + 8 K,), float32)``, see :mod:`cavenv.observations` for the table
    (own measured state, nominal set-point offset, distances to box and exit, time, own fault
    estimate and detection flag, and the K nearest received vehicles in the ego frame with
    their fault estimates, detection flags, message ages and a mask); with
    ``normalize_observations=True`` every entry is divided by a fixed scale of the config, so all
    are O(1) (:func:`cavenv.observations.observation_scale`: positions by the longest route, speeds
    by M, r*_p - p by the loop's steady lead, fault estimates by the brake limit, ...), and so are
    the bounds.  :mod:`cavenv.cavftc_v1` is this env with the observation of version 1 (stopped
    flags and route features of the virtual lanes).

Rewards
    Per agent and env step, from the objective (12) and the constraints (6), (8)
    (:mod:`cavenv.episode`): ``-(w_J / M^2 * int [(M - p_dot)^2 + vartheta |Delta r|^2] dt
    + c_delta * (seconds closer than delta) + c_speed * (seconds above M + tol)
    + c_collision * ([caused] + s_v * [hit]) + w_E * E)``, weights in config ``reward``: the
    collision penalty is paid in full by the vehicle that caused the collision (the one of the pair
    later in the reservation order: the follower into its leader, the car that enters a conflict
    before the one reserved ahead has cleared it, a car into a wreck) and in the share s_v
    (``reward.victim_share``, 0.5) by the one it hit; the integral is J of
    (12) with the controllers' vartheta (:mod:`cavenv.objective`), scaled by one factor
    ``w_J / M^2``; E [kJ] is the battery energy of (23)-(24) over the step, so
    ``reward.energy_weight`` > 0 gives the objective (26) (default 0: (12) alone).  A vehicle that
    enters between two decision instants drives part of a step before its first observation;
    that partial step is added to its first reward, so the rewards and ``info["objective"]`` /
    ``info["energy_J"]`` of an episode sum to J and the energy of :func:`cavenv.metrics.summarize`.

Starting state
    Drawn from the seed: the number of vehicles (``demand.n_min .. n_max``), their routes and
    positions or arrival times; every vehicle enters at the speed limit M on its lane centre.

Episode end
    Termination per agent: exit reached or collision.  Truncation: all live agents at
    ``horizon`` (default 100 s) or after ``max_cycles`` env steps (PettingZoo's keyword; None:
    no limit).  Once no agent is left, ``step()`` raises ``RuntimeError``
    until ``reset()``.

Arguments
    ``parallel_env(config=None, render_mode=None, fixed_agents=False, normalize_actions=False,
    normalize_observations=False, max_cycles=None, **overrides)``: ``config`` a
    :class:`~cavenv.config.CAVConfig`, a mapping or a YAML path; keyword overrides of
    fields (e.g. ``decision_dt=0.01``, or ``channel={"drop_rate": 0.2, "drop_model": "bernoulli"}``:
    a partial group merges into the defaults).  ``reset(seed, options)`` accepts
    ``options={"scenario": Scenario}`` to replay a fixed scenario.

Info
    ``info[agent]``: ``nearest_distance`` [m] now, ``min_distance`` [m] over the step,
    ``delta_violation_s`` [s], ``speeding_s`` [s], ``limit_s`` [s] at an acceleration or braking
    limit, ``governor_s`` [s] at the speed governor, ``max_decel`` [m/s^2] the hardest applied
    braking over the step (:mod:`cavenv.vehicle_limits`), ``collided``, ``exited``, ``speed`` [m/s],
    ``true_fault`` [m/s^2], ``energy_J`` [J] battery energy over the step, ``objective``
    [m^2/s] the step's part of J of (12), ``x``, ``y`` [m] (the measured position: offset by a
    ``sensor_bias`` fault and by sensor noise); with ``fixed_agents``, ``present``.

Vectorised views
    ``vector_env(num_scenarios, seed)``: a :class:`gymnasium.vector.VectorEnv` with one
    sub-environment per vehicle slot of B scenarios (:mod:`cavenv.gymnasium_vector_env`);
    ``batched_env(num_envs, seed)``: the same B scenarios as arrays (B, n_max, ...)
    (:mod:`cavenv.vector_env`).  Both step all scenarios in one kernel call.

Version History
    * v0: initial release.  Within v0: the reward's Delta r term is now (12)'s vartheta scaled
      by 1 / M^2 like the speed term (it was vartheta alone, 180 times heavier than in J), the
      partial first step of a joining vehicle is counted, ``fixed_agents``,
      ``normalize_actions`` and ``max_cycles`` were added.  Within v0 (2026-12): the plant has
      physical limits by default (bounded acceleration and braking, a speed governor at M:
      :mod:`cavenv.vehicle_limits`); ``vehicle={"limits": False}`` gives the earlier dynamics bit
      for bit; infos gained ``limit_s``, ``governor_s`` and ``max_decel``.  Within v0 (2026-12):
      ``vector_env`` is a Gymnasium ``VectorEnv`` of vehicle slots (``vector_env(num_scenarios)``);
      the (B, n_max, ...) arrays it returned before are ``batched_env(num_envs)``;
      ``normalize_observations`` was added to every view (off by default: the observation is unchanged);
      the collision penalty is the cause's, the vehicle hit pays ``reward.victim_share`` of it (it
      paid all of it; ``victim_share=1`` gives that reward back).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from numba import njit
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from .config import CAVConfig, check_int, make_config
from .controller import ControllerInput
from .episode import (
    INFO_COLUMNS,
    SingleScenarioStep,
    controller_input,
    empty_carry,
    episode_over,
    horizon_reached,
    info_table,
    reward_weights,
)
from .geometry import C_LTOT
from .observations import obs_bounds, observation_scale
from .schedule import Scenario, build_scenario
from .simulator import (
    A_MIN_DIST,
    A_NEAREST,
    DRIVING,
    N_ACC,
    WAITING,
    BatchScenario,
    SimParams,
    SimState,
)


@njit(cache=True)
def _scatter_within(actions, rows, bound, scale, dr):
    """``dr[rows[j]] = scale * actions[j]`` if every entry is within [-bound, bound] (not NaN);
    False at the first that is not."""
    for j in range(actions.shape[0]):
        for c in range(2):
            x = actions[j, c]
            if not abs(x) <= bound:
                return False
            dr[rows[j], c] = x * scale
    return True


__all__ = ["env", "parallel_env", "raw_env", "vector_env", "batched_env", "CAVFTCEnv"]


class CAVFTCEnv(ParallelEnv):
    """The parallel environment; see the module docstring for the specification."""

    metadata = {"name": "cavftc_v0", "render_modes": ["rgb_array", "human"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
                 fixed_agents: bool = False, normalize_actions: bool = False, max_cycles: int | None = None,
                 normalize_observations: bool = False, **overrides: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']} or None")
        for name, flag in (("fixed_agents", fixed_agents), ("normalize_actions", normalize_actions),
                           ("normalize_observations", normalize_observations)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"{name}: expected True or False, got {flag!r}")
        self.max_cycles = check_int("max_cycles", max_cycles, 1, optional=True)  # env steps
        self.config = make_config(config, **overrides)
        self.render_mode = render_mode
        self.fixed_agents = bool(fixed_agents)
        self.normalize_actions = bool(normalize_actions)
        self.params = SimParams.from_config(self.config)
        self._weights = reward_weights(self.config)
        n = self.config.max_vehicles
        self.possible_agents = [f"cav_{i}" for i in range(n)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        longest = float(self.params.inter.table[:, C_LTOT].max())
        lo, hi = obs_bounds(self.config, longest)
        self._obs_scale = None
        if normalize_observations:
            self._obs_scale = observation_scale(self.config, longest).astype(np.float32)
            lo, hi = lo / self._obs_scale, hi / self._obs_scale
        if self.fixed_agents:  # the presence flag
            lo, hi = np.append(lo, np.float32(0.0)), np.append(hi, np.float32(1.0))
        self._obs_space = {a: gymnasium.spaces.Box(lo, hi, (len(lo),), np.float32) for a in self.possible_agents}
        m = np.float32(1.0 if self.normalize_actions else self.config.max_delta_r)
        self._act_space = {a: gymnasium.spaces.Box(-m, m, (2,), np.float32) for a in self.possible_agents}
        self._bound = float(m)  # every action's bound (the spaces' high)
        big = np.float32(1e6)
        self.state_space = gymnasium.spaces.Box(-big, big, (5 * n + 1,), np.float32)
        self.agents: list[str] = []
        self._live: set[str] = set()
        self._agent_rows = np.zeros(0, dtype=np.int64)  # the slots of ``agents``
        self._agent_slots: list[int] = []  # the same, as a list
        self._rng: np.random.Generator | None = None
        self._state: SimState | None = None
        self._batch: BatchScenario | None = None
        self.scenario: Scenario | None = None
        self._step_core: SingleScenarioStep | None = None  # the compiled env step, one per episode
        self._no_step = np.zeros((n, N_ACC))  # the accumulators of agents that have not stepped yet:
        self._no_step[:, [A_NEAREST, A_MIN_DIST]] = np.inf  # nobody near, zero integrals
        self._no_step_info = np.zeros((n, len(INFO_COLUMNS)))
        self._finished: set[str] = set()
        self._carry = empty_carry((1, n))
        self._carrying = False
        self._cycles = 0
        self._viewer = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The same Box object on every call, as PettingZoo asks."""
        return self._obs_space[self._check_name(agent)]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """The same Box object on every call, as PettingZoo asks."""
        return self._act_space[self._check_name(agent)]

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        if seed is not None:  # every possible agent's, also those that join later (own streams)
            for k, agent in enumerate(self.possible_agents):
                self._act_space[agent].seed(int(np.random.SeedSequence([seed, k]).generate_state(1)[0]))
        options = dict(options or {})
        scenario = options.pop("scenario", None)
        if options:  # PettingZoo's API test passes arbitrary options: warn, do not fail
            gymnasium.logger.warn(f"reset options {sorted(options)} ignored; the only option is 'scenario'")
        if scenario is None:
            scenario = build_scenario(self.config, self.params.inter, self._rng)
        elif not isinstance(scenario, Scenario) or scenario.present.shape[0] != self.config.max_vehicles:
            raise ValueError(f"options['scenario']: expected a Scenario with {self.config.max_vehicles} "
                             "vehicle slots (from cavenv.schedule.build_scenario with this config)")
        self.scenario = scenario
        self._batch = BatchScenario.stack([scenario])
        self._state = SimState.initial(self.params, self._batch)
        self._step_core = SingleScenarioStep(self.params, self._batch, self._state, self.config.substeps,
                                             self._weights, self._obs_scale, self.fixed_agents)
        self._finished = set()
        self._cycles = 0
        self._carry = empty_carry((1, self.config.max_vehicles))
        self._carrying = False  # whether _carry holds a partial step
        if self.fixed_agents:
            self._set_agents(list(self.possible_agents), self._driving())
        else:
            self._run_until_someone_drives()
            self._set_agents([a for a, i in self._index.items() if self._state.status[0, i] == DRIVING])
        obs = self._observations(self.agents)
        return obs, self._infos(self.agents, self._no_step_table())

    def step(self, actions: dict):
        if self._state is None:
            raise RuntimeError("step() before reset(): call env.reset(seed=...) first")
        if not self.agents:
            raise RuntimeError("step(): the episode is over (every agent is done); call env.reset() "
                               "to start a new one")
        dr = self._actions_to_array(actions)
        rew, term, entered, step_obs = self._advance(dr)
        self._cycles += 1
        truncate = bool(horizon_reached(self.config, self._state.k)) or (self.max_cycles is not None
                                                                          and self._cycles >= self.max_cycles)
        if self.fixed_agents:
            return self._step_fixed(rew, step_obs, truncate)
        agents = self.agents
        slots = self._agent_slots
        rew, term = rew.tolist(), term.tolist()
        rewards = {a: rew[i] for a, i in zip(agents, slots, strict=True)}
        ended = [term[i] for i in slots]
        terms = dict(zip(agents, ended, strict=True))
        if truncate:
            truncs = {a: not t for a, t in terms.items()}
            staying = []
        else:
            truncs = dict.fromkeys(agents, False)
            staying = [a for a, t in zip(agents, ended, strict=True) if not t] if any(ended) else agents
        obs = {a: step_obs[i] for a, i in zip(agents, slots, strict=True)}  # now, also of those leaving
        infos = self._infos(agents, self._step_core.info.tolist())
        if len(staying) < len(agents):
            kept = set(staying)
            self._finished.update(a for a in agents if a not in kept)
        if not truncate and not staying:
            entered |= self._run_until_someone_drives()
        # a vehicle can only join when one entered, during this step or the run-on after it
        joined = self._joined() if entered and not truncate else []
        if joined:  # after a run-on, their first observations are of the later time they enter
            obs.update(self._observations(joined))
            infos.update(self._infos(joined, self._no_step_table()))
            for a in joined:  # their partial first step is carried into their first full one
                rewards[a], terms[a], truncs[a] = 0.0, False, False
            staying = sorted(staying + joined, key=self._index.__getitem__)
        if staying is not agents:
            self._set_agents(staying)
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def controller_input(self) -> ControllerInput:
        """What a set-point controller (:class:`cavenv.controller.Controller`) would see now: the states
        the coordinator has received over V2V, the plan r*, the diagnosis (:func:`cavenv.episode.controller_input`);
        slots in the order of ``possible_agents``."""
        if self._state is None:
            raise RuntimeError("controller_input() before reset()")
        return controller_input(self.params, self._batch, self._state)

    def state(self) -> np.ndarray:
        """Global state: all X (N*4), the driving mask (N) and t [s], float32."""
        if self._state is None:
            raise RuntimeError("state() before reset()")
        X = self._state.X[0]
        driving = (self._state.status[0] == DRIVING).astype(np.float64)
        t = self._state.k * self.config.dt
        return np.concatenate([X.ravel(), driving, [t]]).astype(np.float32)

    def render(self, mode: str | None = None):
        """The frame of ``render_mode``; ``mode`` (older callers, e.g. RLlib) is accepted and ignored."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without render_mode: pass render_mode='rgb_array' or 'human'")
            return None
        if self._state is None:
            raise RuntimeError("render() before reset(): call env.reset(seed=...) first")
        from .rendering import render_frame

        frame = render_frame(self.params.inter, self._poses(), self._state.status[0], self._faulty(),
                             t=self._state.k * self.config.dt, vehicle_length=self.config.vehicle.length,
                             vehicle_width=self.config.vehicle.width)
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def close(self):
        if self._viewer is not None:
            import matplotlib.pyplot as plt

            plt.close(self._viewer[0])
            self._viewer = None

    # ------------------------------------------------------------------ internals
    def _check_name(self, agent: str) -> str:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}; agents are cav_0 .. cav_{len(self.possible_agents) - 1}")
        return agent

    def _actions_to_array(self, actions: dict) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions: expected a dict agent -> Box(2,) action, got {type(actions).__name__}")
        if actions and actions.keys() == self._live:  # the common case: one action per live agent
            dr = self._actions_fast(actions)
            if dr is not None:
                return dr
        extra = [a for a in actions if a not in self._live]
        if extra:
            unknown = [a for a in extra if a not in self._index]
            if unknown:
                raise ValueError(f"actions: unknown agent(s) {unknown}; agents are "
                                 f"cav_0 .. cav_{len(self.possible_agents) - 1}")
            if not self.fixed_agents:
                raise ValueError(f"actions: agent(s) {extra} are not on the road (they have left or not "
                                 f"entered yet); live agents are {self.agents}")
            actions = {a: v for a, v in actions.items() if a in self._live}  # absent agents: ignored
        dr = np.zeros((self.config.max_vehicles, 2))
        if not actions:
            return dr
        try:  # one call in the common case: every action already a length-2 sequence of numbers
            stacked = np.array(list(actions.values()))
        except (ValueError, TypeError):  # ragged: some action has another shape
            stacked = None
        if stacked is None or stacked.dtype.kind not in "biuf" or stacked.shape != (len(actions), 2):
            stacked = np.array([self._action_row(a, v) for a, v in actions.items()])
        m = self._bound
        if not np.abs(stacked).max() <= m:  # one check in the common case; NaN fails it too
            if not np.isfinite(stacked).all():
                bad = ", ".join(f"actions[{a!r}]" for a, row in zip(actions, stacked, strict=True)
                                if not np.isfinite(row).all())
                raise ValueError(f"{bad}: NaN or infinite set-point increment; expected finite values in "
                                 f"[-{m}, {m}]{' (normalised)' if self.normalize_actions else ' m'}")
            stacked = np.clip(stacked, -m, m)
        if self.normalize_actions:
            stacked = stacked * self.config.max_delta_r
        dr[[self._index[a] for a in actions]] = stacked
        return dr

    def _actions_fast(self, actions: dict) -> np.ndarray | None:
        """``dr`` for an action per live agent, each a pair of numbers within the bound; None for
        anything else (the checks of :meth:`_actions_to_array` then clip or name what is wrong)."""
        try:
            stacked = np.array(list(actions.values()))
        except (ValueError, TypeError):
            return None
        if stacked.dtype.kind not in "biuf" or stacked.shape != (len(actions), 2):
            return None
        # rows[j]: the slot of action j, one per action (_scatter_within does not check indices)
        rows = (self._agent_rows if list(actions) == self.agents
                else np.array([self._index[a] for a in actions], dtype=np.int64))
        dr = np.zeros((self.config.max_vehicles, 2))
        ok = _scatter_within(stacked.astype(np.float64, copy=False), rows, self._bound,
                             self.config.max_delta_r if self.normalize_actions else 1.0, dr)
        return dr if ok else None

    def _action_row(self, agent: str, action: Any) -> np.ndarray:
        """``action`` as a float row of shape (2,); ``ValueError`` naming ``agent`` if it is not one."""
        m = float(self._act_space[agent].high[0])
        unit = " (normalised, times max_delta_r)" if self.normalize_actions else " m"
        expected = f"expected real numbers (Delta r_p, Delta r_q) in [-{m}, {m}]{unit}, shape (2,)"
        if action is None:
            raise ValueError(f"actions[{agent!r}]: got None; {expected}")
        try:
            row = np.asarray(action)
        except (ValueError, TypeError):
            raise ValueError(f"actions[{agent!r}]: {action!r} is not an array; {expected}") from None
        if row.dtype.kind not in "biuf":
            raise ValueError(f"actions[{agent!r}]: got {type(action).__name__} of dtype {row.dtype}; {expected}")
        if row.shape != (2,):
            raise ValueError(f"actions[{agent!r}]: got shape {row.shape}; {expected}")
        return row.astype(np.float64)

    def _advance(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
        """One env step with the increments ``dr`` (N, 2) [m] (:class:`cavenv.episode.SingleScenarioStep`,
        which also fills its info table): the rewards (N,) and terminated slots (N,) (with the carried partial
        step of vehicles that entered during the step before), whether a vehicle entered, and the new
        observations (N, D) float32."""
        core = self._step_core
        self._state, self._carrying, obs = core.step(self._state, dr[None], self._carry, self._carrying)
        return core.rewards[0], core.terminated[0], self._carrying, obs

    def _set_agents(self, agents: list[str], live: set[str] | None = None) -> None:
        """``agents`` (in the order of ``possible_agents``), their slots, and the agents on the road
        (``live``; None: ``agents``, as without ``fixed_agents``)."""
        self.agents = agents
        self._live = set(agents) if live is None else live
        self._agent_slots = [self._index[a] for a in agents]
        self._agent_rows = np.array(self._agent_slots, dtype=np.int64)

    def _joined(self) -> list[str]:
        """The agents driving now that are neither live nor finished (they entered since the last step)."""
        status = self._state.status[0]
        return [a for a, i in self._index.items() if status[i] == DRIVING
                and a not in self._finished and a not in self._live]

    def _step_fixed(self, rew: np.ndarray, step_obs: np.ndarray, truncate: bool):
        """The rest of :meth:`step` with ``fixed_agents``: every agent stays until the episode ends."""
        finished = bool(episode_over(self._batch, self._state)[0])
        over = truncate or finished
        rew = rew.tolist()
        live = self._live
        rewards = {a: rew[i] if a in live else 0.0 for a, i in self._index.items()}
        # all agents end together (RLlib ends an episode only when all terminate or all truncate)
        terms = dict.fromkeys(self.possible_agents, finished)
        truncs = dict.fromkeys(self.possible_agents, truncate and not finished)
        obs = dict(zip(self.possible_agents, step_obs, strict=True))
        infos = self._infos(self.possible_agents, self._step_core.info.tolist(), live)
        self._set_agents([] if over else list(self.possible_agents), self._driving())
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def _driving(self) -> set[str]:
        status = self._state.status[0]
        return {a for a, i in self._index.items() if status[i] == DRIVING}

    def _run_until_someone_drives(self) -> bool:
        """With nobody driving but vehicles still due, advance until one enters (or the horizon);
        returns whether a vehicle entered."""
        cfg = self.config
        zero = np.zeros((cfg.max_vehicles, 2))
        entered = False
        while self._state.k < cfg.n_steps:
            status = self._state.status[0]
            if (status == DRIVING).any() or not ((status == WAITING) & self.scenario.present).any():
                break
            entered |= self._advance(zero)[2]
        return entered

    def _observations(self, agents: list[str]) -> dict:
        """Observations of ``agents`` at the current state (fills the pose buffer for infos)."""
        buf = self._step_core.observe(self._state)
        return {a: buf[self._index[a]] for a in agents}

    def _no_step_table(self) -> list:
        """The info table (:func:`cavenv.episode.info_table`) of agents that have not stepped: their state,
        zero integrals.  Call after :meth:`_observations`, which fills the pose buffer."""
        st = self._state
        return info_table(self._no_step, st.X[0], st.status[0], self._step_core.pose, self._no_step_info).tolist()

    def _infos(self, agents: list[str], table: list, stepped: set[str] | None = None) -> dict:
        """Per-agent info dicts (module docstring) from an info ``table`` (:func:`cavenv.episode.info_table`,
        as lists) for the agents in ``stepped`` (None: all of them); the others have not stepped (with
        ``fixed_agents``, an agent not on the road): inf distances, zero integrals."""
        out = {}
        index = self._index
        for a in agents:
            near, closest, dv, sp, lim, gov, dec, col, ex, v, f, e, j, x, y, present = table[index[a]]
            if stepped is not None and a not in stepped:
                near = closest = float("inf")
                dv = sp = lim = gov = dec = ex = f = e = j = 0.0
            out[a] = {"nearest_distance": near, "min_distance": closest, "delta_violation_s": dv, "speeding_s": sp,
                      "limit_s": lim, "governor_s": gov, "max_decel": dec, "collided": col > 0.0, "exited": ex > 0.0,
                      "speed": v, "true_fault": f, "energy_J": e, "objective": j, "x": x, "y": y}
            if self.fixed_agents:
                out[a]["present"] = present > 0.0
        return out

    def _poses(self) -> np.ndarray:
        X = self._state.X[0]
        return self.params.inter.poses(self.scenario.route, X[:, 0], X[:, 1])

    def _faulty(self) -> np.ndarray:
        fault = self.scenario.fault
        return (fault[:, 0] >= 0) & (self._state.k * self.config.dt >= fault[:, 1])

    def _show(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if self._viewer is None:
            fig, ax = plt.subplots(figsize=(6, 6))
            ax.axis("off")
            self._viewer = (fig, ax.imshow(frame))
            plt.ion()
            plt.show(block=False)
        else:
            self._viewer[1].set_data(frame)
        self._viewer[0].canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])


class _AECView(parallel_to_aec_wrapper):
    """PettingZoo's AEC view of the parallel env, checking each agent's action when it is given.

    The wrapper collects the actions and steps the parallel env at the last agent of a cycle: a
    bad action would raise only there, at another agent's turn, and again at every later step
    until reset()."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            if action is not None:
                raise ValueError(f"actions[{agent!r}]: the agent is done; step it with None")
        else:
            self.env._actions_to_array({agent: action})  # raises ValueError naming the agent
        super().step(action)


def raw_env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
            **overrides: Any) -> CAVFTCEnv:
    """The unwrapped parallel environment."""
    return CAVFTCEnv(config, render_mode=render_mode, **overrides)


def parallel_env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None,
                 **overrides: Any) -> CAVFTCEnv:
    """The parallel environment (this env is parallel by nature: no wrappers needed)."""
    return raw_env(config, render_mode=render_mode, **overrides)


def env(config: CAVConfig | dict | str | None = None, render_mode: str | None = None, **overrides: Any):
    """The AEC (agent-by-agent) view of the same environment."""
    return OrderEnforcingWrapper(_AECView(parallel_env(config, render_mode=render_mode, **overrides)))


def vector_env(num_scenarios: int, seed: int | None = None, config: CAVConfig | dict | str | None = None,
               **overrides: Any):
    """The Gymnasium vector view: a :class:`gymnasium.vector.VectorEnv` whose sub-environments are
    the n_max vehicle slots of ``num_scenarios`` scenarios, stepped in one kernel call
    (:class:`cavenv.gymnasium_vector_env.SlotVectorEnv`; keywords ``scenario_pool``,
    ``normalize_actions``, ``normalize_observations``, ``max_cycles``, ``scenario_hook`` and config overrides)."""
    from .gymnasium_vector_env import SlotVectorEnv

    return SlotVectorEnv(num_scenarios, config, seed=seed, **overrides)


def batched_env(num_envs: int, seed: int | None = None, config: CAVConfig | dict | str | None = None,
                **overrides: Any):
    """The batched view: ``num_envs`` scenarios in one kernel call, arrays (num_envs, n_max, ...)
    (:class:`cavenv.vector_env.CAVFTCVectorEnv`; keywords ``scenario_pool``,
    ``normalize_actions``, ``normalize_observations``, ``max_cycles``, ``scenario_hook`` and config overrides)."""
    from .vector_env import CAVFTCVectorEnv

    return CAVFTCVectorEnv(num_envs, config, seed=seed, **overrides)
