r"""A stable-baselines3 ``VecEnv`` over the vectorised view, with parameters shared across agents.

Every slot (b, i) of :class:`cavenv.vector_env.CAVFTCVectorEnv` (B scenarios x n_max vehicle
slots) is one sub-environment of SB3, an independent sample stream: a single policy drives
every vehicle (parameter sharing), and a vehicle's life on the road is one episode of its slot.

Samples from absent vehicles
    SB3 steps every sub-environment at every step, so a slot whose vehicle has not entered,
    has left or is not used gives a *padding* sample.  Each padding step is an episode of its
    own that ends at once (``done`` with no ``TimeLimit.truncated``): observation all zeros
    (the presence flag 0), reward 0, next value not bootstrapped.  Its advantage is then
    :math:`0 - V(o_{pad})`, which vanishes as soon as the value net has learnt V = 0 on the one
    padding observation, and it never enters the return of a real vehicle (the step before a
    vehicle's first observation is a finished episode).  Train with
    ``normalize_advantage=False`` so that padding samples keep advantage 0 instead of being
    shifted by the batch mean.  The share of padding samples is counted (:attr:`padded_share`)
    and logged by the trainer.  SuperSuit over ``parallel_env(fixed_agents=True)`` would give the
    same streams, but steps the scenarios one at a time in Python (the env's dict API per
    scenario), which is the bottleneck this adapter avoids by stepping all B scenarios in one
    kernel call.

Episodes
    A vehicle's episode ends when it exits or collides (``done``) or at the horizon / the
    scenario's step limit (``done`` with ``info["TimeLimit.truncated"] = True``, so SB3
    bootstraps the value of the last observation); the last observation is
    ``info["terminal_observation"]`` and ``info["episode"]`` holds its return ``r``, length ``l``
    and whether it collided, as SB3's Monitor would.  With ``horizon_terminal=True`` the end at
    the horizon is reported as a termination instead (no bootstrap): J of (12) is the integral
    over [T1, T2] and the time t is in the observation, so the horizon is part of the task, not a
    time limit of the simulation (Pardo et al., "Time limits in reinforcement learning", ICML 2018).

Closing-in penalty (training only)
    With ``ttc_weight`` > 0 the learner's reward is the env's reward (J of (12) and the safety
    penalties) minus a dense shaping term, so that braking for a car ahead is learnt before the
    collision it prevents: per step

    .. math:: w_\tau\,\Delta t \sum_k \max\big(0,\ 1 - \tau_k / \tau_0\big),

    over the received neighbours k *ahead* (x > 0 in the ego frame: the car behind is the one
    to brake, so a leader is not taught to run from its follower), with :math:`\tau_k` the
    time to collision of neighbour k at constant velocities
    (:func:`cavenv.metrics.pair_time_to_collision` with centre distance ``ttc_distance``; inf when
    not closing), :math:`\tau_0` = ``ttc_horizon`` [s] and
    :math:`\Delta t` = ``decision_dt``.  It is built from the observation the step's action was
    chosen on (what V2V delivered before the step), so a slot whose vehicle ends at this step is
    charged for the situation it acted in, never for the next episode's first observation.  The
    evaluations and the exported policy's tables report J and collisions without it.

Observations are scaled by the fixed scales of :func:`cavftc.controllers.learned.observation_scale`
(or those given, e.g. a cloned policy's that PPO starts from) and carry the presence flag last.  The
action is one number a in [-1, 1] per vehicle, turned into Delta r_p [m] by the action map of
:mod:`cavftc.controllers.learned` (a braking fraction of r*_p - p below -d_0, an advance of at most d_+
metres above 0), with Delta r_q = 0: the same :class:`~cavftc.controllers.learned.ActionMap` that the
exported policy runs.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from cavenv.geometry import C_LTOT
from cavenv.metrics import pair_time_to_collision
from cavenv.observations import OWN_DIM, neighbour_dim
from cavenv.vector_env import CAVFTCVectorEnv
from cavftc.controllers.learned import AHEAD, SPEED, ActionMap, hold_margin, observation_scale

__all__ = ["SlotVecEnv"]


class SlotVecEnv(VecEnv):
    """SB3's view of a :class:`CAVFTCVectorEnv` (module docstring); ``num_envs`` = B x n_max."""

    def __init__(self, venv: CAVFTCVectorEnv, action_map: ActionMap | None = None, ttc_weight: float = 0.0,
                 ttc_horizon: float = 3.0, ttc_distance: float = 3.0, horizon_terminal: bool = False,
                 scale: np.ndarray | None = None):
        if venv.normalize_actions:
            raise ValueError("SlotVecEnv: build the vector env with normalize_actions=False (the action map gives "
                             "Delta r in metres)")
        self.action_map = ActionMap() if action_map is None else action_map
        self._hold = hold_margin(venv.config)
        if self.action_map.speedup > venv.config.max_delta_r:
            raise ValueError(f"SlotVecEnv: the action map's speedup {self.action_map.speedup} m exceeds max_delta_r = "
                             f"{venv.config.max_delta_r} m")
        if not (ttc_weight >= 0.0 and ttc_horizon > 0.0 and ttc_distance > 0.0):
            raise ValueError(f"SlotVecEnv: expected ttc_weight >= 0, ttc_horizon > 0 [s], ttc_distance > 0 [m]; got "
                             f"{ttc_weight}, {ttc_horizon}, {ttc_distance}")
        self.ttc_weight, self.ttc_horizon = float(ttc_weight), float(ttc_horizon)
        self.ttc_distance = float(ttc_distance)
        self.horizon_terminal = bool(horizon_terminal)
        self.venv = venv
        self.B, self.N = venv.num_envs, venv.n_agents
        cfg = venv.config
        if scale is None:
            scale = observation_scale(cfg, float(venv.params.inter.table[:, C_LTOT].max()), cfg.observation_version)
        elif np.shape(scale) != (venv.obs_dim + 1,):
            raise ValueError(f"SlotVecEnv: scale: expected {venv.obs_dim + 1} scales (the observation and the presence "
                             f"flag), got {np.shape(scale)}")
        self.scale = np.asarray(scale, np.float32)
        lo = np.append(venv.obs_low, 0.0).astype(np.float32) / self.scale
        hi = np.append(venv.obs_high, 1.0).astype(np.float32) / self.scale
        obs_space = gymnasium.spaces.Box(lo, hi, (venv.obs_dim + 1,), np.float32)
        act_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        super().__init__(self.B * self.N, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._raw = np.zeros((self.B, self.N, venv.obs_dim), np.float32)  # the last observation, unscaled
        self._ahead = np.zeros((self.B, self.N))  # r*_p - p [m] of the last observation
        self._speed = np.zeros((self.B, self.N))  # p_dot [m/s] of the last observation
        self._alive = np.zeros((self.B, self.N), dtype=np.bool_)
        self._ret = np.zeros((self.B, self.N))
        self._len = np.zeros((self.B, self.N), dtype=np.int64)
        self._seed: int | None = None
        self.samples = 0
        self.padded = 0
        self.env_seconds = 0.0  # [s] wall time inside the vector env and this adapter
        self._empty: dict = {}

    def closing_in(self, obs: np.ndarray) -> np.ndarray:
        """(B, N) the sum over received neighbours ahead of max(0, 1 - tau_k / tau_0) (module docstring),
        from raw observations (B, N, obs_dim)."""
        cfg = self.venv.config
        K, nd = cfg.n_neighbors, neighbour_dim(cfg.observation_version)
        nb = obs[..., OWN_DIM:OWN_DIM + nd * K].reshape(self.B, self.N, K, nd).astype(np.float64)
        tau = pair_time_to_collision(nb[..., 0:2], nb[..., 2:4], self.ttc_distance)
        ahead = (nb[..., nd - 1] > 0.0) & (nb[..., 0] > 0.0)  # present (the mask, last) and ahead: the follower brakes
        near = np.maximum(0.0, 1.0 - tau / self.ttc_horizon) * ahead
        return near.sum(axis=-1)

    @property
    def padded_share(self) -> float:
        """Share of the samples so far that were padding (absent vehicles)."""
        return self.padded / max(self.samples, 1)

    def _scaled(self, obs: np.ndarray, alive: np.ndarray) -> np.ndarray:
        out = np.empty((self.B, self.N, obs.shape[-1] + 1), np.float32)
        out[..., :-1] = obs
        out[..., -1] = alive
        out /= self.scale
        return out.reshape(self.B * self.N, -1)

    # ------------------------------------------------------------------ VecEnv
    def reset(self) -> np.ndarray:
        seed, self._seed = self._seed, None
        obs, info = self.venv.reset(seed=seed)
        self._raw = obs
        self._alive = info["alive"]
        self._ahead = obs[..., AHEAD].astype(np.float64)
        self._speed = obs[..., SPEED].astype(np.float64)
        self._ret[:] = 0.0
        self._len[:] = 0
        return self._scaled(obs, self._alive)

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, np.float64).reshape(self.B, self.N)
        dr = np.zeros((self.B, self.N, 2), np.float32)
        v = self.venv.config.vehicle
        dr[..., 0] = self.action_map(a, self._ahead, self._speed, v.kp, v.kd, self._hold)
        self._actions = dr

    def step_wait(self):
        t0 = time.perf_counter()
        alive = self._alive
        closing = self.closing_in(self._raw) if self.ttc_weight > 0.0 else None  # on the action's observation
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        if closing is not None:
            rew = rew - self.ttc_weight * self.venv.config.decision_dt * np.where(alive, closing, 0.0)
        self._ret += rew
        self._len += alive
        ended = term | trunc
        dones = ended | ~alive  # padding samples are one-step episodes
        final = self._scaled(info["final_observation"], ended) if ended.any() else None
        infos = [self._empty] * self.num_envs
        collided = info["collided"]
        for b, i in np.argwhere(ended):
            k = b * self.N + i
            infos[k] = {"terminal_observation": final[k],
                        "TimeLimit.truncated": bool(trunc[b, i]) and not self.horizon_terminal,
                        "episode": {"r": float(self._ret[b, i]), "l": int(self._len[b, i]),
                                    "collided": bool(collided[b, i])}}
        self._ret[ended] = 0.0
        self._len[ended] = 0
        self._ret[~alive] = 0.0
        self.samples += alive.size
        self.padded += int(np.count_nonzero(~alive))
        self._alive = info["alive"]
        self._raw = obs
        self._ahead = obs[..., AHEAD].astype(np.float64)
        self._speed = obs[..., SPEED].astype(np.float64)
        out = self._scaled(obs, self._alive), rew.reshape(-1), dones.reshape(-1), infos
        self.env_seconds += time.perf_counter() - t0
        return out

    def close(self) -> None:
        self.venv.close()

    def seed(self, seed: int | None = None) -> list[int | None]:
        """The root seed of the next :meth:`reset` (SB3's convention)."""
        self._seed = None if seed is None else int(seed)
        return [seed] * self.num_envs

    def get_attr(self, attr_name: str, indices: Any = None) -> list:
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"SlotVecEnv: the {self.num_envs} slots share one vector env; "
                             f"set_attr({attr_name!r}) per slot is not supported")

    def env_method(self, method_name: str, *method_args, indices: Any = None, **method_kwargs) -> list:
        raise AttributeError(f"SlotVecEnv: the slots share one vector env; call venv.{method_name} directly")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)
