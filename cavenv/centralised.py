"""A single-agent (centralised) Gymnasium view of ``cavftc_v0``.

One agent controls every vehicle slot: the observation is the concatenation of all
``n_max`` per-agent observations (zeros for slots not on the road), the action the
concatenation of all Delta r_i, the reward the sum of the per-agent rewards.  The episode
terminates when no vehicle is waiting or driving, and is truncated (not terminated) when the
horizon ends it with vehicles still on the road or due; ``step()`` after the end raises
``RuntimeError`` until ``reset()``.  Useful for centralised baselines and for Gymnasium's
``check_env``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .cavftc_v0 import CAVFTCEnv
from .simulator import DRIVING, WAITING


class CentralisedEnv(gymnasium.Env):
    """``gymnasium.Env`` over all vehicles of one :class:`~cavenv.cavftc_v0.CAVFTCEnv`."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, config=None, render_mode: str | None = None, **overrides: Any):
        self.env = CAVFTCEnv(config, render_mode=render_mode, **overrides)
        self.render_mode = render_mode
        agents = self.env.possible_agents
        o, a = self.env.observation_space(agents[0]), self.env.action_space(agents[0])
        n = len(agents)
        self.observation_space = gymnasium.spaces.Box(np.tile(o.low, n), np.tile(o.high, n), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(np.tile(a.low, n), np.tile(a.high, n), dtype=np.float32)
        self._dim = o.shape[0]

    def _flat(self, obs: dict) -> np.ndarray:
        out = np.zeros((len(self.env.possible_agents), self._dim), dtype=np.float32)
        for a in self.env.agents:
            out[self.env._index[a]] = obs[a]
        return out.ravel()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._flat(obs), {"agents": infos}

    def step(self, action):
        action = np.asarray(action)
        if action.dtype.kind not in "biuf":
            raise ValueError(f"action: expected real numbers [m], got dtype {action.dtype}")
        if action.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape} (2 per vehicle slot) [m], "
                             f"got {action.shape}")
        per = action.reshape(-1, 2)
        obs, rew, _, _, infos = self.env.step({a: per[self.env._index[a]] for a in self.env.agents})
        terminated = truncated = False
        if not self.env.agents:  # the end: nobody left on the road or due, or the horizon
            status = self.env._state.status[0]
            truncated = bool(((status == DRIVING) | ((status == WAITING) & self.env.scenario.present)).any())
            terminated = not truncated
        return self._flat(obs), float(sum(rew.values())), terminated, truncated, {"agents": infos}

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()
