r"""A learned set-point law Delta r_j = h(X_j) of (18), run with numpy alone.

The paper leaves the nonlinear law (18) to future work for large faults; here h is a
multilayer perceptron trained by PPO or by behaviour cloning of the CBF-QP (:mod:`training`) and
evaluated without torch:

.. math::

    z_0 = o_j / s,\qquad z_{l+1} = \tanh(W_l z_l + b_l),\qquad
    a_j = \mathrm{clip}(W_L z_L + b_L, -1, 1),

    \Delta r_{j,p} = -\beta(a_j)\,\max(r^*_{j,p} - p_j - \ell_j + m, 0) + \max(a_j, 0)\,d_+ \quad [m],\qquad
    \beta(a) = \mathrm{clip}\Big(\frac{-a - d_0}{1 - d_0}, 0, 1\Big),\qquad \Delta r_{j,q} = 0,

    \ell_j = \max\big((k_d \dot p_j - b)/k_p,\ 0\big) \text{ with a braking limit } b \text{ (else } \ell_j = 0),

    m = M\,\Delta t + \big(2 a_c + k_c M + (k_d + 2 k_c)\,a_c\,\Delta t\big)/k_p \quad [m]\ \ (\text{``hold\_margin``}),

with :math:`o_j` the vehicle's observation (the layout of :mod:`cavenv.observations`: its own
state and what V2V delivers about its K nearest neighbours, their fault estimates, detection
flags and message ages; with ``meta["observation_version"] = 1`` the layout of ``cavftc_v1``, which
adds stopped flags and the route features of the virtual lanes, so that a policy trained in that env
runs here on the same inputs) followed by the presence flag 1 and, for a policy trained with them
(``meta["route_features"]``, the behaviour-cloned policy of :mod:`cavftc.training.behaviour_cloning`),
the 14 route features of :mod:`cavftc.controllers.route_features` (the most urgent braking-distance
barrier of the vehicle in the CBF-QP's virtual lanes, on its own route and on crossing ones);
:math:`s` are fixed scales stored with the policy (:func:`observation_scale` from the config, so
nothing has to be learned about units); for a policy with ``meta["ahead_scale"] = "lead"`` (the
cloned one since its training drives several loop gains) the set-point offset r*_p - p is divided
instead by the steady lead (k_d/k_p) M of the config it runs on (:func:`cavenv.observations.steady_lead`): the loop's
own lead differs by the gains (26.8 m with the paper's k_p = 1, k_d = 2; 53.6 m with the
reproduction's k_p = 0.25, k_d = 1), and a policy that read it in the trained loop's scale took a
cruising car of the slow loop for one far behind its plan.  At evaluation the policy is deterministic (for PPO: the
mean of its Gaussian).

**The action map** (:class:`ActionMap`) is a design choice of this library, not the paper's: the
network's output a in [-1, 1] gives a *braking fraction* beta below -d_0 (``deadzone``) and a
bounded advance of at most d_+ = ``speedup`` [m] above 0.  Between -d_0 and 0 the car keeps its
nominal set-point, so PPO's exploration noise around a = 0 does not brake cars at random (which
drives the cars behind into them).  a = -1 moves the set-point to l_j ahead of the car: with
``brake_decel`` = b the loop's command k_p l_j - k_d p_dot is then -b (to -b - k_p m, below) while
the car is faster than b / k_d, so a full brake decelerates at b rather than at the plant's brake
limit, which the cars behind could not follow; without a limit (l_j = 0) a = -1 moves the
set-point m behind the car, so the PD loop of (2) brakes it to a standstill (at the plant's brake
limit, :mod:`cavenv.vehicle_limits`) and **holds it there for as long as the output stays -1**,
however far r* runs ahead: what a car must do behind a wreck (a ``stop`` fault), which no bounded
offset of +-30 m can do once r* is more than 30 m ahead (at M the loop's own lead (k_d/k_p) M is
already 27 m with the default loop, 54 m with the reproduction's).  The hold margin m
(:func:`hold_margin`) bounds how far r*_p can move over one decision step :math:`\Delta t`
(``decision_dt``) from the plan r* = s + (s'' + k_d s' - k_c (s'_j - s'))/k_p
(:func:`cavenv.schedule.setpoint_p`): the plan's speed at most M, a switch of its acceleration
(at most 2 a_c, a_c = ``vehicle.comfort_accel``) and of the coupling (k_c M) in one jump, and the
drift of the acceleration terms.  Without it, the set-point put onto the car at the decision
instant runs ahead with r* within the step and a standing car creeps (measured before: 0.27 m/s,
into the wreck 17 s after stopping 9 m behind it).  a = 0 is the nominal controller.  Delta r_q = 0
(no lane changes), as the paper's FTC.  The env still clips Delta r to +-``max_delta_r``, so a config
for this policy needs ``max_delta_r`` above the largest r*_p - p (``configs/train``: 1000 m).

As a :class:`~cavenv.controller.Controller` it builds every driving vehicle's observation from
the :class:`~cavenv.controller.ControllerInput` (the coordinator's view: the newest received
states and their ages).  With the ideal channel that is exactly the env's observation (tested);
with a lossy channel a vehicle's own state and its neighbours are then the coordinator's copies,
not its own measurement and its own receptions (a stated deviation).  Wrecks (crashed cars left
on the road) are neighbours at their last received state, as in the env
(:attr:`~cavenv.controller.ControllerInput.wrecks`).

Files are ``.npz`` archives without pickle: ``W0, b0, ..., W{L}, b{L}``, the scales ``scale``
and a JSON string ``meta`` (obs_dim, n_neighbors, ``action_map``, training provenance).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cavenv.atomic_io import atomic_write
from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput
from cavenv.geometry import Intersection
from cavenv.observations import (
    F_HAT,
    F_HAT_NEIGHBOUR,
    OWN_DIM,
    build_observations,
    neighbour_dim,
    obs_dim,
    route_geometry,
    steady_lead,
)
from cavenv.observations import observation_scale as env_observation_scale
from cavenv.status import CRASHED, DRIVING, WAITING

from .route_features import N_FEATURES, RouteFeatures

# README, "Learned baseline": the shipped policy (behaviour cloning of the CBF-QP, controller-side route features)
# and the PPO one (configs/train/default.yaml: PPO from a clone, on the observation of cavftc_v1)
SHIPPED_POLICY = Path(__file__).resolve().parent / "policies" / "cloned_default.npz"
PPO_POLICY = Path(__file__).resolve().parent / "policies" / "ppo_default.npz"
FORMAT = "cavftc-mlp-policy-v2"  # v2: one output, the braking-fraction action map
AHEAD = 4  # index of r*_p - p [m] in an observation (cavenv.observations)
SPEED = 2  # index of p_dot [m/s]


@dataclass(frozen=True)
class ActionMap:
    """The map from the network's output a to Delta r_p (module docstring).

    :param speedup: d_+ [m], the most the set-point moves ahead of r* (a = 1).
    :param deadzone: d_0 in [0, 1): outputs in [-d_0, 0] keep the nominal set-point.
    :param brake_decel: b [m/s^2], the deceleration of a full brake (None: the set-point onto the car).
    """

    speedup: float = 5.0
    deadzone: float = 0.5
    brake_decel: float | None = None

    def __post_init__(self) -> None:
        checks = [("speedup", self.speedup, 0.0, 1000.0), ("deadzone", self.deadzone, 0.0, 0.999)]
        if self.brake_decel is not None:
            checks.append(("brake_decel", self.brake_decel, 0.01, 100.0))
        for name, value, lo, hi in checks:
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not lo <= value <= hi:
                raise ValueError(f"action map: {name} must be a number in {lo} .. {hi}, got {value!r}")

    def __call__(self, a: np.ndarray, ahead: np.ndarray, speed: np.ndarray, kp: float, kd: float,
                 hold: float) -> np.ndarray:
        """Delta r_p [m] for outputs ``a`` (clipped to [-1, 1]), ``ahead`` = r*_p - p [m], the
        speeds p_dot [m/s], the loop's gains k_p [1/s^2], k_d [1/s] and the hold margin m [m]
        (:func:`hold_margin`)."""
        a = np.clip(a, -1.0, 1.0)
        brake = np.clip((-a - self.deadzone) / (1.0 - self.deadzone), 0.0, 1.0)
        lead = 0.0 if self.brake_decel is None else np.maximum((kd * speed - self.brake_decel) / kp, 0.0)
        return -brake * np.maximum(ahead - lead + hold, 0.0) + np.maximum(a, 0.0) * self.speedup


def hold_margin(cfg: CAVConfig) -> float:
    """m [m] of the module docstring: a bound on how far r*_p moves over one decision step, so
    that a full brake keeps the set-point behind a standing car for the whole step."""
    v, M, dt = cfg.vehicle, cfg.speed_limit, cfg.decision_dt
    return M * dt + (2.0 * v.comfort_accel + v.kc * M + (v.kd + 2.0 * v.kc) * v.comfort_accel * dt) / v.kp


def observation_scale(cfg: CAVConfig, route_length: float, version: int = 0) -> np.ndarray:
    """(obs_dim + 1,) the fixed scales s dividing an observation of ``version`` (and its presence flag): those of the
    env's normalised observation (:func:`cavenv.observations.observation_scale`: positions by the
    longest route ``route_length`` [m], the set-point offset by the loop's steady lead at M, speeds by
    M, time by the horizon, neighbour offsets by the V2V range, ages by ``channel.max_age``) except the
    fault estimates, divided by ``diagnosis.threshold`` [m/s^2] as the PPO policy was trained; flags by 1."""
    s = env_observation_scale(cfg, route_length, version)
    nd = neighbour_dim(version)
    s[F_HAT] = cfg.diagnosis.threshold
    s[OWN_DIM + F_HAT_NEIGHBOUR:OWN_DIM + nd * cfg.n_neighbors:nd] = cfg.diagnosis.threshold
    return np.append(s, 1.0)


class LearnedPolicy:
    """The MLP h of (18) as a controller (module docstring); build with :meth:`load`."""

    name = "learned"

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], scale: np.ndarray, meta: dict):
        self.weights = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in weights]
        self.scale = np.asarray(scale, np.float64)
        self.meta = dict(meta)
        d = self.weights[0][0].shape[1]
        if d != len(self.scale) or self.weights[-1][0].shape[0] != 1:
            raise ValueError(f"LearnedPolicy: the first layer takes {d} inputs and the scales have {len(self.scale)}; "
                             f"the last layer gives {self.weights[-1][0].shape[0]} outputs (expected 1, the action a "
                             "of the action map)")
        am = self.meta.get("action_map")
        if not isinstance(am, dict) or not {"speedup", "deadzone"} <= set(am) <= {"speedup", "deadzone",
                                                                                  "brake_decel"}:
            raise ValueError(f"LearnedPolicy: meta['action_map'] must be {{'speedup': d_+ [m], 'deadzone': d_0, "
                             f"'brake_decel': b [m/s^2] or null}}, got {am!r}")
        try:
            self.action_map = ActionMap(**am)
        except ValueError as exc:
            raise ValueError(f"LearnedPolicy: meta['action_map']: {exc}") from None
        self.ahead_scale = self.meta.get("ahead_scale", "fixed")
        if self.ahead_scale not in ("fixed", "lead"):
            raise ValueError(f"LearnedPolicy: meta['ahead_scale'] must be 'fixed' or 'lead', got {self.ahead_scale!r}")
        self._scale = self.scale
        self.observation_version = self.meta.get("observation_version", 0)
        if self.observation_version not in (0, 1) or isinstance(self.observation_version, bool):
            raise ValueError(f"LearnedPolicy: meta['observation_version'] must be 0 or 1 (cavenv.observations), got "
                             f"{self.observation_version!r}")
        self.route_features = self.meta.get("route_features", False)
        if not isinstance(self.route_features, bool):
            raise ValueError(f"LearnedPolicy: meta['route_features'] must be true or false, got "
                             f"{self.route_features!r}")
        for (W, b), (W2, _) in zip(self.weights, self.weights[1:], strict=False):
            if W.shape[0] != b.shape[0] or W2.shape[1] != W.shape[0]:
                raise ValueError("LearnedPolicy: the layer shapes do not chain")
        self.cfg: CAVConfig | None = None

    # ------------------------------------------------------------------ the network
    def forward(self, obs: np.ndarray) -> np.ndarray:
        """(n, 1) actions a in [-1, 1] for observations (n, obs_dim + 1) (unscaled; divided by the scales of
        the config of the last :meth:`reset`)."""
        z = np.asarray(obs, np.float64) / self._scale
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

    @classmethod
    def shipped(cls) -> LearnedPolicy:
        """The policy shipped with the library (:data:`SHIPPED_POLICY`, trained by ``cavftc train
        --config configs/train/cloning.yaml``)."""
        return cls.load(SHIPPED_POLICY)

    # ------------------------------------------------------------------ the Controller interface
    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        """Check the policy fits ``config`` (observation size) and prepare the geometry."""
        extra = N_FEATURES if self.route_features else 0
        version = self.observation_version
        if obs_dim(config, version) + 1 + extra != len(self.scale):
            raise ValueError(f"LearnedPolicy: trained for observations of {len(self.scale) - 1 - extra} values, but "
                             f"this config gives {obs_dim(config, version)} (observation version {version}, "
                             f"n_neighbors = {config.n_neighbors})")
        self._features = None
        if self.route_features:
            self._features = RouteFeatures()
            self._features.reset(config, seed)
        self.cfg = config
        self._scale = self.scale
        if self.ahead_scale == "lead":  # r*_p - p relative to this loop's steady lead at M
            self._scale = self.scale.copy()
            self._scale[AHEAD] = steady_lead(config)
        self._table = Intersection(config.intersection).table
        n = config.max_vehicles
        self._obs = np.zeros((n, obs_dim(config, version)))  # the layout it was trained on, whatever the config's
        self._geometry = route_geometry(config, version)
        self._pose = np.zeros((n, 3))
        self._hold = hold_margin(config)

    def observations(self, obs: ControllerInput) -> np.ndarray:
        """(N, obs_dim + 1) the vehicles' observations from the coordinator's view (module docstring),
        followed by the route features of :mod:`cavftc.controllers.route_features` (N, obs_dim + 1 + 14) for a
        policy trained with them (``meta["route_features"]``)."""
        cfg = self.cfg
        if cfg is None:
            raise RuntimeError("LearnedPolicy: call reset(config) before act()")
        n = obs.X.shape[0]
        k = int(round(obs.t / cfg.dt))
        wrecked = np.zeros(n, bool) if obs.wrecks is None else np.isfinite(obs.wrecks[:, 0])
        X = np.where(wrecked[:, None], np.nan_to_num(obs.wrecks if obs.wrecks is not None else 0.0), obs.X)
        status = np.where(obs.active, DRIVING, np.where(wrecked, CRASHED, WAITING)).astype(np.int8)
        age = np.zeros(n) if obs.age is None else np.asarray(obs.age, np.float64)
        sent = np.where(np.isfinite(age), k - np.round(np.where(np.isfinite(age), age, 0.0) / cfg.dt), -1)
        rx_s = np.broadcast_to(sent.astype(np.int64), (n, n)).copy()
        rx_y = np.broadcast_to(X, (n, n, 4)).copy()
        v = cfg.vehicle
        build_observations(X, status, obs.route, self._table, obs.plan, obs.pred, obs.f_hat, obs.detected, k,
                           cfg.dt, v.kp, v.kd, v.kc, cfg.n_neighbors, cfg.v2v_range, rx_s, rx_y, cfg.channel.max_age,
                           *self._geometry, self._obs, self._pose)
        parts = [self._obs, obs.active[:, None].astype(np.float64)]
        if self._features is not None:
            parts.append(self._features(obs))
        return np.concatenate(parts, axis=1)

    def act(self, obs: ControllerInput) -> np.ndarray:
        """Delta r (N, 2) [m]; 0 for vehicles that are not driving."""
        o = self.observations(obs)
        out = np.zeros((o.shape[0], 2))
        if obs.active.any():
            on = o[obs.active]
            v = self.cfg.vehicle
            out[obs.active, 0] = self.action_map(self.forward(on)[:, 0], on[:, AHEAD], on[:, SPEED], v.kp, v.kd,
                                                 self._hold)
        return out
