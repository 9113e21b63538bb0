"""Closed-loop rollouts of one scenario for research code and evaluation.

``rollout(config, controller, seed)`` draws the scenario from ``seed``, runs the batched
simulator with a batch of one, calls the controller every ``decision_dt`` and records every
physics step in a :class:`Trajectory`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .atomic_io import atomic_write
from .config import CAVConfig, make_config
from .controller import Controller, ControllerInput
from .schedule import Scenario, build_scenario
from .simulator import DRIVING, BatchScenario, SimParams, SimState, advance, current_setpoints, received_states


@dataclass(frozen=True)
class Trajectory:
    """Every physics step of one episode; arrays are (T, N, ...) over time and vehicles.

    Row k describes physics step k, from t_k = k dt to t_{k+1}: ``t[k]`` = t_{k+1} [s] and the
    states ``X``, ``xy``, ``heading``, ``status``, ``nearest``, ``f_hat`` are those at
    t_{k+1}; the inputs applied during the step, ``r`` and ``r_nominal`` (r* sampled at
    t_k + dt/2) and the fault ``f`` (evaluated at t_k), belong to the step itself.

    ``X`` states [m, m, m/s, m/s]; ``r`` applied set-points and ``r_nominal`` r* [m]; ``f``
    true fault and ``f_hat`` its estimate; ``power`` [W] the battery power of (24) over the step
    [m/s^2]; ``xy`` plane position [m] and ``heading`` [rad]; ``active`` driving;
    ``status`` (0 waiting, 1 driving, 2 exited, 3 crashed); ``nearest`` distance to the
    nearest other vehicle on the road [m] (inf when alone); ``detected_at`` (N,) [s] when each
    vehicle declared a fault (inf: never).
    """

    t: np.ndarray
    X: np.ndarray
    r: np.ndarray
    r_nominal: np.ndarray
    f: np.ndarray
    f_hat: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    active: np.ndarray
    status: np.ndarray
    nearest: np.ndarray
    power: np.ndarray
    detected_at: np.ndarray
    route: np.ndarray
    present: np.ndarray
    config_json: str
    seed: int
    controller: str

    @property
    def config(self) -> CAVConfig:
        return CAVConfig.from_dict(json.loads(self.config_json))

    def save(self, path: str | Path) -> Path:
        """Write all arrays to ``path`` (.npz), atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        data = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        atomic_write(path, lambda fh: np.savez_compressed(fh, **data))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            missing = {f.name for f in fields(cls)} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not a cavftc trajectory (missing {sorted(missing)})")
            kw = {f.name: z[f.name] for f in fields(cls)}
        for name in ("config_json", "controller"):
            kw[name] = str(kw[name])
        kw["seed"] = int(kw["seed"])
        return cls(**kw)


def check_delta_r(delta_r: np.ndarray, n: int, who: str, bound: float) -> np.ndarray:
    """Validate a (n, 2) set-point increment and clip it to +-bound [m] like the env does.

    NaN, infinities and wrong shapes raise ``ValueError``.
    """
    arr = np.asarray(delta_r, dtype=np.float64)
    if arr.shape != (n, 2):
        raise ValueError(f"{who}: expected set-point increments of shape ({n}, 2) [m], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{who}: set-point increments must be finite, got NaN or inf at rows "
                         f"{sorted(set(np.argwhere(~np.isfinite(arr))[:, 0].tolist()))}")
    return np.clip(arr, -bound, bound)


def rollout(config: CAVConfig | dict | str | None = None, controller: Controller | None = None,
            seed: int = 0, scenario: Scenario | None = None, stop_when_done: bool = True) -> Trajectory:
    """Run one episode closed loop and record it.

    :param config: a :class:`CAVConfig`, a mapping, a YAML path, or None for the defaults.
    :param controller: a :class:`~cavenv.controller.Controller`; None means Delta r = 0.
    :param seed: seeds the scenario draw (demand, routes) reproducibly.
    :param scenario: use this scenario instead of drawing one.
    :param stop_when_done: end when no vehicle is waiting or driving any more.
    """
    cfg = make_config(config)
    params = SimParams.from_config(cfg)
    rng = np.random.default_rng(seed)
    sc = scenario if scenario is not None else build_scenario(cfg, params.inter, rng)
    batch = BatchScenario.stack([sc])
    N, n_sub, n_dec = cfg.max_vehicles, cfg.substeps, cfg.n_steps // cfg.substeps
    if controller is not None:
        controller.reset(cfg, seed)
    name = getattr(controller, "name", "nominal") if controller is not None else "nominal"
    state = SimState.initial(params, batch)
    T = n_dec * n_sub
    X = np.zeros((T, N, 4))
    r = np.zeros((T, N, 2))
    rn = np.zeros((T, N, 2))
    f = np.zeros((T, N))
    pose = np.zeros((T, N, 3))
    status = np.zeros((T, N), dtype=np.int8)
    nearest = np.zeros((T, N))
    fh = np.zeros((T, N))
    power = np.zeros((T, N))
    zero = np.zeros((N, 2))
    privileged = bool(getattr(controller, "privileged", False))
    f_now = np.zeros(N)  # true fault of the last physics step, for privileged controllers
    end = T
    for d in range(n_dec):
        if controller is None:
            dr = zero
        else:
            Xr, age = received_states(state, cfg.dt)
            heard = (state.status[0] == DRIVING) & np.isfinite(age[0])
            view = ControllerInput(
                t=state.k * cfg.dt, X=np.where(heard[:, None], Xr[0], 0.0),
                active=state.status[0] == DRIVING, r_nominal=current_setpoints(params, batch, state)[0],
                f_hat=state.f_hat[0].copy(), detected=state.detected[0].copy(), route=sc.route, pred=sc.pred,
                plan=sc.phases, f_true=f_now.copy() if privileged else None, age=age[0])
            dr = check_delta_r(controller.act(view), N, f"{name}.act", cfg.max_delta_r)
        state, _, rec = advance(params, batch, state, dr[None], n_sub, record=True)
        sl = slice(d * n_sub, (d + 1) * n_sub)
        X[sl], f[sl], status[sl], nearest[sl], pose[sl] = rec.X[:, 0], rec.f[:, 0], rec.status[:, 0], \
            rec.nearest[:, 0], rec.pose[:, 0]
        rn[sl, :, 0] = rec.r_nominal_p[:, 0]
        fh[sl] = rec.f_hat[:, 0]
        power[sl] = rec.power[:, 0]
        f_now = rec.f[-1, 0]
        moved = rec.r_nominal_p[:, 0] != 0.0  # r*_p > 0 on the road (it leads p), 0 off it
        r[sl] = rn[sl] + np.where(moved[..., None], dr[None], 0.0)
        if stop_when_done and not np.any((state.status[0] <= DRIVING) & sc.present):
            end = (d + 1) * n_sub
            break
    t = (np.arange(end) + 1) * cfg.dt
    return Trajectory(t=t, X=X[:end], r=r[:end], r_nominal=rn[:end], f=f[:end], f_hat=fh[:end],
                      xy=pose[:end, :, :2], heading=pose[:end, :, 2], active=status[:end] == DRIVING,
                      status=status[:end], nearest=nearest[:end], power=power[:end],
                      detected_at=state.detected_at[0].copy(),
                      route=sc.route.copy(),
                      present=sc.present.copy(), config_json=json.dumps(cfg.to_dict()), seed=int(seed),
                      controller=name)

