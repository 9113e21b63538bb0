r"""A learned set-point law Delta r_j = h(X_j) of (18), run with numpy alone.

The paper leaves the nonlinear law (18) to future work for large faults; here h is a
multilayer perceptron trained by PPO (:mod:`training`) and evaluated without torch:

.. math::

    z_0 = o_j / s,\qquad z_{l+1} = \tanh(W_l z_l + b_l),\qquad
    \Delta r_j = \mathrm{max\_delta\_r}\cdot\mathrm{clip}(W_L z_L + b_L, -1, 1) \quad [m]
    \quad (\Delta r_p \text{ alone, } \Delta r_q = 0, \text{ when } W_L \text{ has one row}),

with :math:`o_j` the vehicle's observation (the layout of :mod:`cavenv.observations`: its own
state and what V2V delivers about its K nearest neighbours, their fault estimates, detection
flags and message ages) followed by the presence flag 1, and :math:`s` the fixed scales of
:func:`observation_scale` (from the config, so nothing has to be learned about units).  At
evaluation the policy is deterministic: the mean of PPO's Gaussian.

As a :class:`~cavenv.controller.Controller` it builds every driving vehicle's observation from
the :class:`~cavenv.controller.ControllerInput` (the coordinator's view: the newest received
states and their ages).  With the ideal channel that is exactly the env's observation (tested);
with a lossy channel a vehicle's own state and its neighbours are then the coordinator's copies,
not its own measurement and its own receptions (a stated deviation), and wrecks are not in
the input, so they are not among the neighbours.

Files are ``.npz`` archives without pickle: ``W0, b0, ..., W{L}, b{L}``, the scales ``scale``
and a JSON string ``meta`` (obs_dim, n_neighbors, max_delta_r, training provenance).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from cavenv.atomic_io import atomic_write
from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput
from cavenv.geometry import Intersection
from cavenv.observations import NEIGHBOUR_DIM, OWN_DIM, build_observations, obs_dim
from cavenv.simulator import DRIVING

FORMAT = "cavftc-mlp-policy-v1"


def observation_scale(cfg: CAVConfig, route_length: float) -> np.ndarray:
    """(obs_dim + 1,) the fixed scales s dividing an observation (and its presence flag):
    positions and distances by the longest route ``route_length`` [m], the set-point offset by
    ``max_delta_r`` [m] plus the loop's steady lead at M, speeds by M [m/s], time by the horizon
    [s], fault estimates by ``diagnosis.threshold`` [m/s^2], neighbour offsets by the V2V range
    and message ages by ``channel.max_age`` [s]; flags by 1."""
    M, v = cfg.speed_limit, cfg.vehicle
    lead = cfg.max_delta_r + v.kd * M / v.kp
    f = cfg.diagnosis.threshold
    own = [route_length, 1.0, M, 1.0, lead, 1.0, route_length, route_length, cfg.horizon, f, 1.0]
    rng = min(cfg.v2v_range, route_length)
    nb = [rng, rng, M, M, f, 1.0, max(cfg.channel.max_age, cfg.dt), 1.0]
    assert len(own) == OWN_DIM and len(nb) == NEIGHBOUR_DIM
    return np.array(own + nb * cfg.n_neighbors + [1.0])


class LearnedPolicy:
    """The MLP h of (18) as a controller (module docstring); build with :meth:`load`."""

    name = "learned"

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], scale: np.ndarray, meta: dict):
        self.weights = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in weights]
        self.scale = np.asarray(scale, np.float64)
        self.meta = dict(meta)
        d = self.weights[0][0].shape[1]
        if d != len(self.scale) or self.weights[-1][0].shape[0] not in (1, 2):
            raise ValueError(f"LearnedPolicy: the first layer takes {d} inputs and the scales have {len(self.scale)}; "
                             f"the last layer gives {self.weights[-1][0].shape[0]} outputs (expected 1: Delta r_p "
                             "alone, or 2: Delta r_p and Delta r_q)")
        for (W, b), (W2, _) in zip(self.weights, self.weights[1:], strict=False):
            if W.shape[0] != b.shape[0] or W2.shape[1] != W.shape[0]:
                raise ValueError("LearnedPolicy: the layer shapes do not chain")
        self.cfg: CAVConfig | None = None

    # ------------------------------------------------------------------ the network
    def forward(self, obs: np.ndarray) -> np.ndarray:
        """(n, 1 or 2) normalised actions in [-1, 1] for observations (n, obs_dim + 1) (unscaled)."""
        z = np.asarray(obs, np.float64) / self.scale
        for W, b in self.weights[:-1]:
            z = np.tanh(z @ W.T + b)
        W, b = self.weights[-1]
        return np.clip(z @ W.T + b, -1.0, 1.0)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the policy to ``path`` (.npz, no pickle), atomically."""
        path = Path(path)
        arrays = {"scale": self.scale, "meta": np.array(json.dumps({"format": FORMAT, **self.meta}))}
        for k, (W, b) in enumerate(self.weights):
            arrays[f"W{k}"], arrays[f"b{k}"] = W, b
        atomic_write(path, lambda fh: np.savez(fh, **arrays))
        return path

    @classmethod
    def load(cls, path: str | Path) -> LearnedPolicy:
        """Read a policy written by :meth:`save` (``ValueError`` naming ``path`` if it is not one)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                n = sum(1 for name in z.files if name.startswith("W"))
                weights = [(z[f"W{k}"], z[f"b{k}"]) for k in range(n)]
                scale = z["scale"]
        except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            if isinstance(exc, (FileNotFoundError, IsADirectoryError, PermissionError)):
                raise
            raise ValueError(f"{path}: not a cavftc learned policy (.npz of {FORMAT}): {exc}") from exc
        if meta.get("format") != FORMAT or not n:
            raise ValueError(f"{path}: not a cavftc learned policy (format {meta.get('format')!r}, {n} layers)")
        return cls(weights, scale, meta)

    # ------------------------------------------------------------------ the Controller interface
    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        """Check the policy fits ``config`` (observation size) and prepare the geometry."""
        if obs_dim(config) + 1 != len(self.scale):
            raise ValueError(f"LearnedPolicy: trained for observations of {len(self.scale) - 1} values, but this "
                             f"config gives {obs_dim(config)} (n_neighbors = {config.n_neighbors})")
        self.cfg = config
        self._table = Intersection(config.intersection).table
        n = config.max_vehicles
        self._obs = np.zeros((n, obs_dim(config)))
        self._pose = np.zeros((n, 3))

    def observations(self, obs: ControllerInput) -> np.ndarray:
        """(N, obs_dim + 1) the vehicles' observations from the coordinator's view (module docstring)."""
        cfg = self.cfg
        if cfg is None:
            raise RuntimeError("LearnedPolicy: call reset(config) before act()")
        n = obs.X.shape[0]
        k = int(round(obs.t / cfg.dt))
        status = np.where(obs.active, DRIVING, 0).astype(np.int8)
        age = np.zeros(n) if obs.age is None else np.asarray(obs.age, np.float64)
        sent = np.where(np.isfinite(age), k - np.round(np.where(np.isfinite(age), age, 0.0) / cfg.dt), -1)
        rx_s = np.broadcast_to(sent.astype(np.int64), (n, n)).copy()
        rx_y = np.broadcast_to(obs.X, (n, n, 4)).copy()
        v = cfg.vehicle
        build_observations(obs.X, status, obs.route, self._table, obs.plan, obs.pred, obs.f_hat, obs.detected, k,
                           cfg.dt, v.kp, v.kd, v.kc, cfg.n_neighbors, cfg.v2v_range, rx_s, rx_y, cfg.channel.max_age,
                           self._obs, self._pose)
        return np.concatenate([self._obs, obs.active[:, None].astype(np.float64)], axis=1)

    def act(self, obs: ControllerInput) -> np.ndarray:
        """Delta r (N, 2) [m]; 0 for vehicles that are not driving."""
        o = self.observations(obs)
        out = np.zeros((o.shape[0], 2))
        if obs.active.any():
            a = self.forward(o[obs.active]) * self.cfg.max_delta_r
            out[obs.active, :a.shape[1]] = a  # a one-output policy sets Delta r_p only (Delta r_q = 0)
        return out
