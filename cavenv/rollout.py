"""Closed-loop rollouts of one scenario for research code and evaluation.

``rollout(config, controller, seed)`` draws the scenario from ``seed``, runs the batched
simulator with a batch of one, calls the controller every ``decision_dt`` and records every
physics step in a :class:`Trajectory`.  The recording is dense, (T, n_max) per array at
:data:`RECORD_BYTES_PER_VEHICLE_STEP` bytes per vehicle slot and physics step, so ``rollout``
refuses a configuration whose full-horizon recording (:func:`record_bytes`) exceeds its
``max_record_bytes``; it grows the arrays as the episode runs, so one that ends early holds only
the steps it ran.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .atomic_io import atomic_write
from .config import CAVConfig, make_config
from .controller import Controller
from .episode import controller_input, episode_over
from .schedule import Scenario, build_scenario
from .simulator import DRIVING, BatchScenario, SimParams, SimState, advance

DEFAULT_MAX_RECORD_BYTES = 2 * 1024 ** 3  # [B] largest recording rollout makes unless told otherwise
CHUNK_BYTES = 64 * 1024 ** 2  # [B] the recording grows by chunks of whole decision steps of about this size

# what rollout records per vehicle slot and physics step, in its loop's order: trailing shape, dtype
_RECORDED = (((4,), np.float64), ((2,), np.float64), ((2,), np.float64), ((), np.float64), ((), np.float64),
             ((3,), np.float64), ((), np.int8), ((), np.float64), ((), np.float64), ((), np.int8))
RECORD_BYTES_PER_VEHICLE_STEP = 1 + sum(int(np.prod(shape)) * np.dtype(dtype).itemsize  # 1: ``active``
                                        for shape, dtype in _RECORDED)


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
    vehicle declared a fault (inf: never); ``limit`` which physical limit bound the step
    (:mod:`cavenv.vehicle_limits`: 0 none, 1 the acceleration limit, 2 the braking limit, 3 the
    speed governor, 8 held standing on its brakes).  ``arrival`` (N,) [s] when each demanded
    vehicle reached the map edge (:class:`~cavenv.schedule.Scenario`; NaN: no demand in the slot),
    also for the slots the schedule could not let enter (``present`` False).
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
    limit: np.ndarray
    detected_at: np.ndarray
    route: np.ndarray
    present: np.ndarray
    arrival: np.ndarray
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
        """Read a trajectory written by :meth:`save`.

        :raises ValueError: naming ``path`` when the file is not a readable .npz (corrupt,
            truncated, another format), lacks a field, or a field has the wrong kind of values
            or the wrong shape: the (T, N, ...) fields must agree with T = len(t) and
            N = len(present), and N and T with the saved config.
        """
        names = [f.name for f in fields(cls)]
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            with z:
                missing = set(names) - set(z.files)
                kw = {} if missing else {name: z[name] for name in names}
        except (EOFError, ValueError, OSError, zipfile.BadZipFile, zlib.error) as exc:
            if isinstance(exc, (FileNotFoundError, IsADirectoryError, PermissionError)):
                raise
            raise ValueError(f"{path}: not a readable cavftc trajectory (.npz): {type(exc).__name__}: {exc}") from exc
        if missing:
            raise ValueError(f"{path}: not a cavftc trajectory (missing {sorted(missing)})")
        _check_fields(path, kw)
        for name in ("config_json", "controller"):
            kw[name] = str(kw[name])
        kw["seed"] = int(kw["seed"])
        return cls(**kw)


# per field of a saved Trajectory: dtype kinds allowed and its shape, with T and N standing for
# the number of physics steps and of vehicle slots
_SAVED_LAYOUT = {"t": ("f", ("T",)), "X": ("f", ("T", "N", 4)), "r": ("f", ("T", "N", 2)),
                 "r_nominal": ("f", ("T", "N", 2)), "f": ("f", ("T", "N")), "f_hat": ("f", ("T", "N")),
                 "xy": ("f", ("T", "N", 2)), "heading": ("f", ("T", "N")), "active": ("b", ("T", "N")),
                 "status": ("iu", ("T", "N")), "nearest": ("f", ("T", "N")), "power": ("f", ("T", "N")),
                 "limit": ("iu", ("T", "N")), "detected_at": ("f", ("N",)), "route": ("iu", ("N",)),
                 "present": ("b", ("N",)), "arrival": ("f", ("N",)),
                 "config_json": ("U", ()), "seed": ("iu", ()), "controller": ("U", ())}


def _check_fields(path: str | Path, kw: dict[str, np.ndarray]) -> None:
    """Raise ``ValueError`` naming ``path`` unless the loaded arrays ``kw`` form a Trajectory."""
    kinds = {"f": "floating-point", "b": "boolean", "iu": "integer", "U": "string"}
    for name, (kind, _) in _SAVED_LAYOUT.items():
        if kw[name].dtype.kind not in kind:
            raise ValueError(f"{path}: field {name} holds {kw[name].dtype} values, expected {kinds[kind]} ones")
    if kw["t"].ndim != 1 or kw["present"].ndim != 1:
        bad = "t" if kw["t"].ndim != 1 else "present"
        raise ValueError(f"{path}: field {bad} has shape {kw[bad].shape}, expected one axis")
    T, N = kw["t"].shape[0], kw["present"].shape[0]
    for name, (_, shape) in _SAVED_LAYOUT.items():
        expected = tuple({"T": T, "N": N}.get(n, n) for n in shape)
        if kw[name].shape != expected:
            raise ValueError(f"{path}: field {name} has shape {kw[name].shape}, expected {expected} "
                             f"(T = {T} physics steps from t, N = {N} vehicle slots from present)")
    try:
        cfg = CAVConfig.from_dict(json.loads(str(kw["config_json"])))
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path}: field config_json is not a valid configuration: {exc}") from exc
    if N != cfg.max_vehicles or T > cfg.n_steps:
        raise ValueError(f"{path}: the arrays hold {T} physics steps of {N} vehicle slots, but the saved config "
                         f"has demand.n_max = {cfg.max_vehicles} and {cfg.n_steps} physics steps")


def record_bytes(config: CAVConfig) -> int:
    """Bytes [B] of the :class:`Trajectory` of a full-horizon rollout of ``config``.

    T = horizon / dt physics steps of n_max vehicle slots at :data:`RECORD_BYTES_PER_VEHICLE_STEP`
    bytes each, and 8 bytes a step for the times.
    """
    return config.n_steps * (config.max_vehicles * RECORD_BYTES_PER_VEHICLE_STEP + 8)


def _new_chunk(rows: int, n: int) -> list[np.ndarray]:
    """Zeroed arrays (rows, n, ...) of the recorded fields, in :data:`_RECORDED` order."""
    return [np.zeros((rows, n, *shape), dtype=dtype) for shape, dtype in _RECORDED]


def _join(chunks: list[list[np.ndarray]], end: int) -> list[np.ndarray]:
    """The first ``end`` rows of each recorded field over the chunks (views of a lone chunk); the
    chunks are emptied field by field, so the join needs at most one field more than its result."""
    used = end - sum(c[0].shape[0] for c in chunks[:-1])
    out = []
    for q in range(len(_RECORDED)):
        parts = [c[q] for c in chunks]
        for c in chunks:
            c[q] = None
        parts[-1] = parts[-1][:used]
        out.append(parts[0] if len(parts) == 1 else np.concatenate(parts))
    return out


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
            seed: int = 0, scenario: Scenario | None = None, stop_when_done: bool = True,
            max_record_bytes: int | None = DEFAULT_MAX_RECORD_BYTES) -> Trajectory:
    """Run one episode closed loop and record it.

    :param config: a :class:`CAVConfig`, a mapping, a YAML path, or None for the defaults.
    :param controller: a :class:`~cavenv.controller.Controller`; None means Delta r = 0.
    :param seed: seeds the scenario draw (demand, routes) reproducibly.
    :param scenario: use this scenario instead of drawing one.
    :param stop_when_done: end when no vehicle is waiting or driving any more.
    :param max_record_bytes: largest recording [B] allowed, checked against the full horizon
        (:func:`record_bytes`) before anything runs; None: no limit.
    :raises ValueError: when the recording would exceed ``max_record_bytes``.
    """
    cfg = make_config(config)
    need = record_bytes(cfg)
    if max_record_bytes is not None and need > max_record_bytes:
        raise ValueError(
            f"rollout: recording {cfg.n_steps:,} physics steps (horizon = {cfg.horizon:g} s at dt = {cfg.dt:g} s) "
            f"of {cfg.max_vehicles} vehicle slots (demand.n_max) takes {need / 1e9:.3g} GB at "
            f"{RECORD_BYTES_PER_VEHICLE_STEP} bytes per vehicle-step, more than max_record_bytes = "
            f"{max_record_bytes / 1e9:.3g} GB; shorten horizon, lower demand.n_max, or pass a larger "
            f"max_record_bytes")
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
    rows = n_sub * max(1, CHUNK_BYTES // (n_sub * N * RECORD_BYTES_PER_VEHICLE_STEP))  # physics steps a chunk
    chunks: list[list[np.ndarray]] = []
    zero = np.zeros((N, 2))
    privileged = bool(getattr(controller, "privileged", False))
    f_now = np.zeros(N)  # true fault of the last physics step, for privileged controllers
    end = T
    for d in range(n_dec):
        if controller is None:
            dr = zero
        else:
            view = controller_input(params, batch, state, 0, f_now.copy() if privileged else None)
            dr = check_delta_r(controller.act(view), N, f"{name}.act", cfg.max_delta_r)
        state, _, rec = advance(params, batch, state, dr[None], n_sub, record=True, inplace=True)
        k = d * n_sub % rows
        if k == 0:
            chunks.append(_new_chunk(min(rows, T - d * n_sub), N))
            X, r, rn, f, fh, pose, status, nearest, power, limit = chunks[-1]
        sl = slice(k, k + n_sub)
        X[sl], f[sl], status[sl], nearest[sl], pose[sl] = rec.X[:, 0], rec.f[:, 0], rec.status[:, 0], \
            rec.nearest[:, 0], rec.pose[:, 0]
        rn[sl, :, 0] = rec.r_nominal_p[:, 0]
        fh[sl] = rec.f_hat[:, 0]
        power[sl] = rec.power[:, 0]
        limit[sl] = rec.limit[:, 0]
        f_now = rec.f[-1, 0]
        moved = rec.r_nominal_p[:, 0] != 0.0  # r*_p > 0 on the road (it leads p), 0 off it
        r[sl] = rn[sl] + np.where(moved[..., None], dr[None], 0.0)
        if stop_when_done and episode_over(batch, state)[0]:
            end = (d + 1) * n_sub
            break
    X, r, rn, f, fh, pose, status, nearest, power, limit = _join(chunks, end)
    t = (np.arange(end) + 1) * cfg.dt
    return Trajectory(t=t, X=X, r=r, r_nominal=rn, f=f, f_hat=fh,
                      xy=pose[:, :, :2], heading=pose[:, :, 2], active=status == DRIVING,
                      status=status, nearest=nearest, power=power, limit=limit,
                      detected_at=state.detected_at[0].copy(),
                      route=sc.route.copy(),
                      present=sc.present.copy(), arrival=sc.arrival.copy(),
                      config_json=json.dumps(cfg.to_dict()), seed=int(seed),
                      controller=name)

