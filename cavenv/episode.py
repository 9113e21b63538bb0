r"""The batched episode layer: what one env step makes of the kernel's output, for a batch.

The kernel (:func:`cavenv.simulator.advance`) moves B scenarios of N vehicle slots by one env
step and returns per-slot accumulators ``acc`` (B, N, N_ACC).  Everything an env needs on top of
it lives here, as pure functions of (B, N) arrays, so that the PettingZoo views
(:mod:`cavenv.cavftc_v0`, a batch of one), the vectorised training view
(:mod:`cavenv.vector_env`) and :func:`cavenv.rollout.rollout` share one definition:

* :func:`advance_env_step`: the kernel call of an env step, then :func:`settle_step`, which makes in
  one pass over the slots (a compiled loop: the env views' step is otherwise dict and array overhead)
  the reward of every slot over the step,

  .. math::

      R_i = -\Big(\frac{w_J}{M^2}\int \big[(M - \dot p_i)^2 + \vartheta |\Delta r_i|^2\big] dt
      + c_\delta\, t_{\delta,i} + c_v\, t_{v,i}
      + c_c\big([\text{caused}_i] + s_v\,[\text{collided}_i \wedge \neg\text{caused}_i]\big) + w_E E_i\Big),

  the integrand of J of (12) (:mod:`cavenv.objective`, the same :math:`\vartheta` the controllers
  use) scaled by :math:`w_J / M^2` (``reward.objective_weight``), plus the penalties of the
  constraints: :math:`t_\delta` [s] closer than delta to another vehicle (6), :math:`t_v` [s]
  above M + tolerance (8), a one-off collision penalty c_c (``reward.collision_penalty``) paid in
  full by the vehicle that caused the collision and in the share s_v (``reward.victim_share``) by
  the one it hit (the cause: the one of the pair later in the reservation order, i.e. the follower
  that runs into its leader, the car that enters a conflict before the car reserved ahead of it
  has cleared it, a car that runs into a wreck; :func:`cavenv.simulator.advance`, phase 3), and
  the battery energy E [kJ] of (23)-(24) weighted by ``reward.energy_weight`` (the objective (26));
  a slot's end (its vehicle passed the end of its route or collided) and the partial-step carry: a
  vehicle that enters between two decision instants drives part of the step before it has an
  observation.  That partial step (its objective, time closer than delta, speeding time, energy and
  closest distance) is carried into its first full step, so no part of an episode is lost from the
  rewards and infos (before it, the vector view skipped the carry of a vehicle that entered an empty
  road);
* :class:`SingleScenarioStep`: the same env step for a batch of one (the PettingZoo view), with the
  scenario's observations and info table (:func:`observe_one`, :func:`info_table`), in two compiled
  calls with arguments held over the episode: at N = 10 a step is otherwise mostly dispatch (five
  compiled calls of 1-4 µs each, their argument tuples rebuilt every step);
* :func:`horizon_reached` and :func:`episode_over`: truncation at the horizon, and the end of
  a scenario once no vehicle is waiting or driving;
* :func:`step_info_arrays`: the per-slot info of the step as (B, N) arrays;
* :func:`controller_input`: what a :class:`~cavenv.controller.Controller` sees of one scenario;
* :func:`reset_rows`: new scenarios in some rows of a batch (per-scenario resets).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from .config import CAVConfig
from .controller import ControllerInput
from .estimator_layout import E_DETECTED, E_FHAT
from .objective import reward_scale
from .observations import build_observations, obs_dim, route_geometry
from .schedule import Scenario
from .simulator import (
    A_CAUSED_NOW,
    A_CRASHED_NOW,
    A_DELTA_TIME,
    A_DR2,
    A_ENERGY,
    A_EXITED_NOW,
    A_FAULT,
    A_GOVERNOR_TIME,
    A_LIMIT_TIME,
    A_MAX_DECEL,
    A_MIN_DIST,
    A_NEAREST,
    A_OBJECTIVE,
    A_SPEEDING_TIME,
    CRASHED,
    DRIVING,
    EMPTY_RECORD,
    N_ACC,
    P_DT,
    P_KC,
    P_KD,
    P_KP,
    WAITING,
    BatchScenario,
    SimParams,
    SimState,
    advance,
    advance_serial,
    current_setpoints,
    received_states,
)
from .v2v_channel import C_MAX_AGE, C_RANGE

#: accumulator columns that are integrals over the step (summed when a partial step is carried)
ADDITIVE = np.array([A_OBJECTIVE, A_DR2, A_DELTA_TIME, A_SPEEDING_TIME, A_ENERGY, A_LIMIT_TIME, A_GOVERNOR_TIME])


#: the accumulator columns a reward is made of (the weights of :func:`reward_weights`, in this order)
REWARD_COLUMNS = np.array([A_OBJECTIVE, A_DELTA_TIME, A_SPEEDING_TIME, A_CAUSED_NOW, A_CRASHED_NOW, A_ENERGY])


@functools.lru_cache(maxsize=64)
def reward_weights(cfg: CAVConfig) -> np.ndarray:
    """The reward of the module docstring as weights of the accumulator columns :data:`REWARD_COLUMNS`:
    it is linear in them (the collision term c_c ([caused] + s_v ([collided] - [caused])) is
    c_c (1 - s_v) [caused] + c_c s_v [collided]), so one product gives every slot's reward."""
    w = cfg.reward
    weights = np.array([reward_scale(w.objective_weight, cfg.speed_limit), w.delta_penalty, w.speeding_penalty,
                        w.collision_penalty * (1.0 - w.victim_share), w.collision_penalty * w.victim_share,
                        w.energy_weight * 1e-3])
    weights.flags.writeable = False
    return -weights


def horizon_reached(cfg: CAVConfig, k: int | np.ndarray) -> bool | np.ndarray:
    """Whether the physics step ``k`` (a scalar or per scenario (B,)) is at the horizon."""
    return k >= cfg.n_steps


def episode_over(batch: BatchScenario, state: SimState) -> np.ndarray:
    """(B,) bool: no vehicle of the scenario is waiting to enter or driving any more."""
    return ~np.any((state.status <= DRIVING) & batch.present, axis=1)


def advance_env_step(params: SimParams, batch: BatchScenario, state: SimState, delta_r: np.ndarray, n_sub: int,
                     carry: np.ndarray, carrying: bool, weights: np.ndarray
                     ) -> tuple[SimState, np.ndarray, np.ndarray, np.ndarray, bool]:
    """One env step of the kernel for a batch, the one every env view takes (the PettingZoo view through
    :class:`SingleScenarioStep`, the same numbers): :func:`cavenv.simulator.advance` of ``n_sub`` physics
    steps with ``delta_r`` (B, N, 2) [m] held (in place: the caller owns ``state``), then :func:`settle_step`:
    the partial-step carry and the step's rewards and ends.

    :param carry: (B, N, N_ACC) the partial step carried from the step before (:func:`empty_carry`),
        updated in place; ``carrying``: it holds one (some slot entered during the step before).
    :param weights: the reward weights of :func:`reward_weights`.
    :returns: the new state, the accumulators (B, N, N_ACC), the rewards (B, N), the terminated slots
        (B, N) and whether ``carry`` now holds a partial step.  The flag, not the carry's contents, says
        so: a vehicle that enters an empty road has no distance to anyone, so its carried closest distance
        is inf like an empty carry's."""
    status_before = state.status.copy()
    state, acc, _ = advance(params, batch, state, delta_r, n_sub, inplace=True)
    rewards = np.empty(acc.shape[:2])
    terminated = np.empty(acc.shape[:2], dtype=np.bool_)
    now = settle_step(acc, status_before, state.status, carry, carrying, weights, rewards, terminated)
    return state, acc, rewards, terminated, now


@njit(cache=True)
def settle_step(acc, status_before, status, carry, carrying, weights, rewards, terminated):
    """What a step's accumulators ``acc`` (B, N, N_ACC) make for an env, in one pass, in place.

    1. If ``carrying``, the partial step in ``carry`` is added to ``acc``: its :data:`ADDITIVE`
       columns summed, the closest distance the smaller, the hardest braking the larger.
    2. A slot *entered* during the step when its vehicle was waiting before (``status_before``) and is
       not after (``status``); the partial step of those slots is stored in ``carry`` (their additive
       columns, closest distance and hardest braking; an empty carry elsewhere: 0, inf, 0).
    3. ``rewards`` (B, N) = ``acc[..., REWARD_COLUMNS] @ weights`` (summed in the order of the
       columns), ``terminated`` (B, N): the vehicle passed the end of its route or collided during
       the step.

    :returns: whether some slot entered (``carry`` holds a partial step)."""
    B, N = acc.shape[0], acc.shape[1]
    entered_any = False
    for b in range(B):
        for i in range(N):
            a, c = acc[b, i], carry[b, i]
            if carrying:
                for col in ADDITIVE:
                    a[col] += c[col]
                a[A_MIN_DIST] = min(a[A_MIN_DIST], c[A_MIN_DIST])
                a[A_MAX_DECEL] = max(a[A_MAX_DECEL], c[A_MAX_DECEL])
            entered = status_before[b, i] == WAITING and status[b, i] != WAITING
            entered_any |= entered
            if entered or carrying:
                for col in ADDITIVE:
                    c[col] = a[col] if entered else 0.0
                c[A_MIN_DIST] = a[A_MIN_DIST] if entered else np.inf
                c[A_MAX_DECEL] = a[A_MAX_DECEL] if entered else 0.0
            r = 0.0
            for j in range(len(REWARD_COLUMNS)):
                r += a[REWARD_COLUMNS[j]] * weights[j]
            rewards[b, i] = r
            terminated[b, i] = a[A_EXITED_NOW] > 0.0 or a[A_CRASHED_NOW] > 0.0
    return entered_any


def empty_carry(shape: tuple[int, int]) -> np.ndarray:
    """A carry (B, N, N_ACC) holding nothing."""
    carry = np.zeros((*shape, N_ACC))
    carry[..., A_MIN_DIST] = np.inf
    return carry


#: the columns of :func:`info_table`, in order: the info keys of the PettingZoo view (:mod:`cavenv.cavftc_v0`,
#: "Info"; the last, ``driving``, gives ``present`` with ``fixed_agents``)
INFO_COLUMNS = ("nearest_distance", "min_distance", "delta_violation_s", "speeding_s", "limit_s", "governor_s",
                "max_decel", "collided", "exited", "speed", "true_fault", "energy_J", "objective", "x", "y",
                "driving")


@njit(cache=True)
def info_table(acc, X, status, pose, out):
    """``out`` (N, 16): per slot of one scenario the values of :data:`INFO_COLUMNS` from the step's
    accumulators ``acc`` (N, N_ACC), the true speed of ``X`` (N, 4) [m/s], the status and the measured
    position of ``pose`` (N, 3) [m] (flags as 0 / 1); returns ``out``."""
    for i in range(acc.shape[0]):
        a = acc[i]
        out[i, 0], out[i, 1], out[i, 2] = a[A_NEAREST], a[A_MIN_DIST], a[A_DELTA_TIME]
        out[i, 3], out[i, 4], out[i, 5] = a[A_SPEEDING_TIME], a[A_LIMIT_TIME], a[A_GOVERNOR_TIME]
        out[i, 6], out[i, 7], out[i, 8] = a[A_MAX_DECEL], status[i] == CRASHED, a[A_EXITED_NOW] > 0.0
        out[i, 9], out[i, 10], out[i, 11], out[i, 12] = X[i, 2], a[A_FAULT], a[A_ENERGY], a[A_OBJECTIVE]
        out[i, 13], out[i, 14], out[i, 15] = pose[i, 0], pose[i, 1], status[i] == DRIVING
    return out


@njit(cache=True)
def observe_one(Y, status, route, table, phases, pred, est, k, par, cpar, n_neighbors, rx_s, rx_y, lanes, consts,
                work, scale, obs, pose):
    """The observations of one scenario at physics step ``k`` into ``obs`` (N, D) float32, and the measured
    poses into ``pose`` (N, 3): :func:`cavenv.observations.build_observations` of the measured states
    ``Y`` (N, 4), the diagnosis in ``est`` (N, E) and the channel's ``rx_s`` / ``rx_y`` (the vehicles' own
    rows; empty: the ideal channel) and the route geometry ``lanes`` / ``consts`` of
    :func:`cavenv.observations.route_geometry` into ``work`` (N, obs_dim) float64, then each entry rounded to float32
    and divided by ``scale`` (obs_dim,) float32 (empty: not normalised).  With D = obs_dim + 1 (the
    fixed-agent view) the last column is the presence flag, 1 for a driving vehicle, and every other
    vehicle's row is zero.  ``par`` / ``cpar``: :class:`cavenv.simulator.SimParams`' scalars and channel."""
    N, n_obs = work.shape[0], work.shape[1]
    f_hat = np.empty(N)
    detected = np.empty(N, dtype=np.bool_)
    for i in range(N):
        f_hat[i] = est[i, E_FHAT]
        detected[i] = np.isfinite(est[i, E_DETECTED])
    build_observations(Y, status, route, table, phases, pred, f_hat, detected, k, par[P_DT], par[P_KP], par[P_KD],
                       par[P_KC], n_neighbors, cpar[C_RANGE], rx_s, rx_y, cpar[C_MAX_AGE], lanes, consts, work, pose)
    presence = obs.shape[1] > n_obs
    scaled = scale.shape[0] > 0
    for i in range(N):
        if presence and status[i] != DRIVING:
            obs[i, :] = 0.0
            continue
        for c in range(n_obs):
            x = np.float32(work[i, c])
            obs[i, c] = x / scale[c] if scaled else x
        if presence:
            obs[i, n_obs] = 1.0


@njit(cache=True)
def _settle_and_observe(acc, status_before, carry, carrying, weights, rewards, terminated, X, status, Y, est, k,
                        route, table, phases, pred, par, cpar, n_neighbors, lanes, consts, rx_s, rx_y, work, scale, obs,
                        pose, info):
    """What follows the kernel in an env step of a batch of one at physics step ``k`` (after the step):
    :func:`settle_step`, then :func:`observe_one` and :func:`info_table` of the new state; returns whether
    ``carry`` holds a partial step.  The kernel itself is called apart (:meth:`SingleScenarioStep.step`): a
    compiled function that calls it is compiled with it, which costs a fresh install 30 s more."""
    now = settle_step(acc, status_before, status, carry, carrying, weights, rewards, terminated)
    observe_one(Y[0], status[0], route[0], table, phases[0], pred[0], est[0], k, par, cpar, n_neighbors, rx_s, rx_y,
                lanes, consts, work, scale, obs, pose)
    info_table(acc[0], X[0], status[0], pose, info)
    return now


class SingleScenarioStep:
    """The env step of a batch of one scenario (the PettingZoo view) in two compiled calls.

    :meth:`step` is :func:`advance_env_step` (the kernel, then :func:`settle_step`) followed by the new
    state's observations (:func:`observe_one`) and info table (:func:`info_table`), the same numbers
    as those calls made one by one (tested): the kernel (:func:`cavenv.simulator.advance_serial`) with the
    arguments held for the episode, then the rest in one call.  ``state`` is advanced in place; a state
    whose arrays are not the held ones is held first.

    :param scale: (obs_dim,) float32 observation scales, or None (not normalised).
    :param presence: append the presence flag (the fixed-agent view).
    """

    def __init__(self, params: SimParams, batch: BatchScenario, state: SimState, n_sub: int, weights: np.ndarray,
                 scale: np.ndarray | None = None, presence: bool = False):
        cfg = params.cfg
        N = batch.present.shape[1]
        if batch.present.shape[0] != 1:
            raise ValueError(f"SingleScenarioStep: a batch of one scenario, got {batch.present.shape[0]}")
        self.n_sub, self.weights = int(n_sub), weights
        self._obs_layout = (int(cfg.n_neighbors), *route_geometry(cfg))  # K, then the route geometry of version 1
        self.obs_width = obs_dim(cfg) + int(presence)
        self.scale = np.zeros(0, np.float32) if scale is None else np.ascontiguousarray(scale, dtype=np.float32)
        self.consts = (params.scalars, params.channel, params.matrices, params.inter.table, batch.route,
                       batch.phases, batch.start_step, batch.pred, batch.fault, batch.present, batch.key)
        self._obs_consts = (batch.route, params.inter.table, batch.phases, batch.pred, params.scalars, params.channel)
        self._hold(state)
        self.acc = np.zeros((1, N, N_ACC))
        self._k0 = np.zeros(1, dtype=np.int64)  # the kernel's per-scenario step
        self._status_before = np.zeros((1, N), dtype=np.int8)
        self.rewards = np.zeros((1, N))
        self.terminated = np.zeros((1, N), dtype=np.bool_)
        self.work = np.zeros((N, obs_dim(cfg)))
        self.pose = np.zeros((N, 3))
        self.info = np.zeros((N, len(INFO_COLUMNS)))

    def _hold(self, state: SimState) -> None:
        """Keep the kernel's arguments of ``state`` (its arrays, in the kernel's order, after the scenario's)
        and what its vehicles have received (the coordinator's row dropped; empty arrays on the ideal
        channel): the env advances one state in place, so this runs once per episode."""
        self._held, self._arrays = state.X, self.consts + state.arrays()
        self._state_arrays = (state.X, state.status, state.Y, state.est)
        if state.rx_s.shape[1]:
            self.channel = (state.rx_s[0, :-1], state.rx_y[0, :-1])
        else:
            self.channel = (np.zeros((0, 0), dtype=np.int64), np.zeros((0, 0, 4)))

    def step(self, state: SimState, delta_r: np.ndarray, carry: np.ndarray, carrying: bool
             ) -> tuple[SimState, bool, np.ndarray]:
        """Advance ``state`` one env step with ``delta_r`` (1, N, 2) [m] held (in place).

        :returns: the new state, whether ``carry`` (updated in place) holds a partial step, and the
            observations (N, D) float32, a new array.  :attr:`acc`, :attr:`rewards`, :attr:`terminated`
            (1, N) and :attr:`info` (N, 16) hold the step's accumulators, rewards, ends and info table
            until the next call."""
        obs = np.empty((delta_r.shape[1], self.obs_width), np.float32)
        if state.X is not self._held:
            self._hold(state)
        k, acc = state.k, self.acc
        self._k0[0] = k
        self._status_before[:] = state.status
        acc.fill(0.0)
        advance_serial(self.n_sub, False, delta_r, acc, EMPTY_RECORD, self._k0, *self._arrays)
        k += self.n_sub
        now = _settle_and_observe(acc, self._status_before, carry, carrying, self.weights, self.rewards,
                                  self.terminated, *self._state_arrays, k, *self._obs_consts, *self._obs_layout,
                                  *self.channel, self.work, self.scale, obs, self.pose, self.info)
        return state.at_step(k), now, obs

    def observe(self, state: SimState) -> np.ndarray:
        """The observations (N, D) float32 of ``state`` (a new array); fills :attr:`pose`."""
        obs = np.empty((state.X.shape[1], self.obs_width), np.float32)
        if state.X is not self._held:
            self._hold(state)
        route, table, phases, pred, par, cpar = self._obs_consts
        observe_one(state.Y[0], state.status[0], route[0], table, phases[0], pred[0], state.est[0], state.k, par, cpar,
                    self._obs_layout[0], *self.channel, *self._obs_layout[1:], self.work, self.scale, obs, self.pose)
        return obs


def step_info_arrays(acc: np.ndarray, state: SimState) -> dict[str, np.ndarray]:
    """Per-slot info of the step as (B, N) arrays: ``nearest_distance`` [m] now, ``min_distance``
    [m] over the step, ``delta_violation_s`` [s], ``speeding_s`` [s], ``limit_s`` [s] at an
    acceleration or braking limit, ``governor_s`` [s] at the speed governor, ``max_decel`` [m/s^2]
    the hardest applied braking (:mod:`cavenv.vehicle_limits`), ``collided``, ``exited``,
    ``speed`` [m/s], ``true_fault`` [m/s^2], ``energy_J`` [J] battery energy, ``objective``
    [m^2/s] the step's part of J of (12)."""
    return {"nearest_distance": acc[..., A_NEAREST], "min_distance": acc[..., A_MIN_DIST],
            "delta_violation_s": acc[..., A_DELTA_TIME], "speeding_s": acc[..., A_SPEEDING_TIME],
            "limit_s": acc[..., A_LIMIT_TIME], "governor_s": acc[..., A_GOVERNOR_TIME],
            "max_decel": acc[..., A_MAX_DECEL],
            "collided": state.status == CRASHED, "exited": acc[..., A_EXITED_NOW] > 0.0,
            "speed": state.X[..., 2], "true_fault": acc[..., A_FAULT], "energy_J": acc[..., A_ENERGY],
            "objective": acc[..., A_OBJECTIVE]}


def controller_input(params: SimParams, batch: BatchScenario, state: SimState, b: int = 0,
                     f_true: np.ndarray | None = None) -> ControllerInput:
    """What a controller sees of scenario ``b`` at the state's time: the newest received states
    (zero rows for vehicles not heard from), the plan, the diagnosis; ``f_true`` only for
    privileged controllers."""
    cfg = params.cfg
    k = int(np.broadcast_to(state.k, batch.present.shape[:1])[b])
    Xr, age = received_states(state, cfg.dt)
    driving = state.status[b] == DRIVING
    heard = driving & np.isfinite(age[b])
    wrecked = (state.status[b] == CRASHED) & np.isfinite(age[b])
    return ControllerInput(t=k * cfg.dt, X=np.where(heard[:, None], Xr[b], 0.0), active=driving,
                           r_nominal=current_setpoints(params, batch, state)[b], f_hat=state.f_hat[b].copy(),
                           detected=state.detected[b].copy(), route=batch.route[b], pred=batch.pred[b],
                           plan=batch.phases[b], f_true=f_true, age=age[b],
                           wrecks=np.where(wrecked[:, None], Xr[b], np.nan))


def reset_rows(params: SimParams, batch: BatchScenario, state: SimState, rows: np.ndarray,
               scenarios: list[Scenario]) -> None:
    """Start ``scenarios`` in ``rows`` of ``batch`` and ``state``, in place (per-scenario resets).

    The rows get the initial state of their new scenario (:meth:`SimState.initial`: step 0,
    the vehicles due at t = 0 on the road) and their own step counter; the other rows are
    untouched.  ``state.k`` must be an array (B,) of per-scenario steps.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if len(rows) != len(scenarios):
        raise ValueError(f"reset_rows: {len(rows)} rows but {len(scenarios)} scenarios")
    if not len(rows):
        return
    fresh = BatchScenario.stack(scenarios)
    for name in ("present", "route", "phases", "start_step", "pred", "fault", "key"):
        getattr(batch, name)[rows] = getattr(fresh, name)
    start = SimState.initial(params, fresh)
    for mine, new in zip(state.arrays(), start.arrays(), strict=True):
        mine[rows] = new
    state.k[rows] = 0
