"""One sweep engine for the evaluation commands: keyed, cached, resumable, parallel cells.

A **cell** is one closed-loop episode, ``rollout(config, CONTROLLERS[controller](), seed)``
(:func:`cavenv.rollout`), given by a :class:`Cell` (a :class:`~cavenv.config.CAVConfig`, a
controller name and a scenario seed).  A cell may instead fix the traffic and vary only the
noise and the channel: with ``scenario_seed`` set, the scenario is drawn from ``scenario_seed``
and ``seed`` gives only the key of its noise and channel draws (:attr:`Cell.scenario_seed`).
Its **key** is the SHA-256 of the canonical JSON of the full config dict
(:meth:`CAVConfig.to_dict`), the controller name, the seed, the scenario seed and
:data:`RESULTS_VERSION`, so two cells share a result exactly when they are the same episode.

:func:`run_cells` stores each finished cell as ``<out>/cells/<key>.json`` (written atomically
by :func:`cavenv.atomic_io.write_json`: the cell, its config and its metrics), so a rerun skips
every finished cell: a sweep killed part-way resumes and loses none.  A cell file that cannot
be read is warned about (with its name) and recomputed.  Cells run in this process
(``workers=1``) or over a pool of ``workers`` processes started with ``spawn`` (numba's threads
and ``fork`` do not mix); every process, this one included while it runs cells, is limited to
one BLAS thread and one numba thread (the FTC's small dense solves only lose from more).
Everything is seeded by the cell, and cells are independent, so the results do not depend on
the worker count.  A tqdm bar shows the progress and the ETA.

Per cell (:func:`cell_metrics`): every metric of :func:`cavenv.summarize`, plus

* ``false_alarms``: healthy vehicles of the episode declared faulty (``Trajectory.detected_at``
  finite), plus faulty vehicles declared before their fault's onset;
* ``detected`` (bool) and ``detection_delay_s`` [s] (declaration minus onset; NaN when not
  declared after the onset) of the first fault of the schedule (None and NaN without a fault);
* ``diag_rmse`` [m/s^2]: RMS of f_hat - f of the first fault's vehicle over the steps it drives
  from the onset on (NaN without a fault, or when it never drives after the onset);
* ``speeding_healthy_s`` [vehicle-s]: ``speeding_s`` counted over healthy vehicles only (a
  positive fault drives its own car above M whatever the other cars do).

Statistics for the tables: :func:`wilson_interval` (rates) and :func:`bootstrap_mean_ci` (means).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from cavenv import rollout, summarize
from cavenv.atomic_io import write_json
from cavenv.config import CAVConfig
from cavenv.controller import Controller
from cavenv.counter_rng import draw_key
from cavenv.geometry import Intersection
from cavenv.rollout import Trajectory
from cavenv.schedule import build_scenario
from controllers.collaborative_ftc import CollaborativeFTC

# part of every cell key: bump it when the simulator, a controller or the metrics change what a cell gives
RESULTS_VERSION = 3  # 3: J also integrates the step of a crash or an exit (metrics.driven_rows)

# controller name -> zero-argument factory (None: Delta r = 0).  Register new controllers here, at
# import time: the worker processes look controllers up by name in their own import of this module.
CONTROLLERS: dict[str, Callable[[], Controller | None]] = {
    "nominal": lambda: None,
    "ftc": CollaborativeFTC,
}

_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass(frozen=True)
class Cell:
    """One episode of a sweep: ``config`` run by the controller named ``controller`` on the
    scenario drawn from ``seed`` (a non-negative integer).

    With ``scenario_seed`` (a non-negative integer) the traffic is the scenario drawn from
    ``scenario_seed`` (the controller is reset with it too), and ``seed`` draws only the key of
    its noise and channel draws, ``draw_key(np.random.default_rng([scenario_seed, seed]))``:
    the same traffic under different noise and channel realisations.
    """

    config: CAVConfig
    controller: str
    seed: int
    scenario_seed: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.config, CAVConfig):
            raise ValueError(f"config: expected a CAVConfig, got {type(self.config).__name__}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller: {self.controller!r} is not one of {sorted(CONTROLLERS)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: {self.seed!r}; expected a non-negative integer")
        object.__setattr__(self, "seed", int(self.seed))
        if self.scenario_seed is not None:
            if (isinstance(self.scenario_seed, bool) or not isinstance(self.scenario_seed, (int, np.integer))
                    or self.scenario_seed < 0):
                raise ValueError(f"scenario_seed: {self.scenario_seed!r}; expected None or a non-negative integer")
            object.__setattr__(self, "scenario_seed", int(self.scenario_seed))

    @property
    def key(self) -> str:
        """SHA-256 (64 hex digits) of the full config, the controller, the seeds and RESULTS_VERSION."""
        blob = json.dumps({"config": self.config.to_dict(), "controller": self.controller, "seed": self.seed,
                           "scenario_seed": self.scenario_seed, "results_version": RESULTS_VERSION},
                          sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()


def cell_metrics(traj: Trajectory) -> dict:
    """The per-cell measurements of the module docstring, as a flat JSON-ready dict."""
    cfg = traj.config
    out = summarize(traj)
    onsets = {fc.vehicle: fc.onset for fc in cfg.faults}
    healthy = traj.present.copy()
    healthy[list(onsets)] = False
    declared = np.isfinite(traj.detected_at)
    early = sum(bool(traj.detected_at[v] < onset) for v, onset in onsets.items())
    out["false_alarms"] = int(np.sum(declared & healthy)) + early
    if cfg.faults:
        fc = cfg.faults[0]
        at = float(traj.detected_at[fc.vehicle])
        out["detected"] = bool(fc.onset <= at < math.inf)
        out["detection_delay_s"] = at - fc.onset if out["detected"] else math.nan
        after = traj.active[:, fc.vehicle] & (traj.t >= fc.onset)
        err = traj.f_hat[after, fc.vehicle] - traj.f[after, fc.vehicle]
        out["diag_rmse"] = float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan
    else:
        out["detected"], out["detection_delay_s"], out["diag_rmse"] = None, math.nan, math.nan
    speeding = traj.active & (traj.X[..., 2] > cfg.speed_limit + cfg.speed_tolerance)
    out["speeding_healthy_s"] = float(np.sum(speeding[:, healthy]) * cfg.dt)
    return out


def simulate_cell(cell: Cell) -> dict:
    """Run one cell and measure it (no caching)."""
    controller = CONTROLLERS[cell.controller]()
    if cell.scenario_seed is None:
        return cell_metrics(rollout(cell.config, controller, seed=cell.seed))
    cfg = cell.config
    sc = build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(cell.scenario_seed))
    key = draw_key(np.random.default_rng([cell.scenario_seed, cell.seed]))
    sc = replace(sc, key=np.array(key, dtype=np.uint64))
    return cell_metrics(rollout(cfg, controller, seed=cell.scenario_seed, scenario=sc))


def _compute(cell: Cell, path: Path) -> dict:
    """Simulate ``cell`` and store it at ``path``; returns its metrics."""
    metrics = simulate_cell(cell)
    write_json(path, {"key": cell.key, "results_version": RESULTS_VERSION, "controller": cell.controller,
                      "seed": cell.seed, "scenario_seed": cell.scenario_seed, "config": cell.config.to_dict(),
                      "metrics": metrics})
    return metrics


def _load(path: Path, key: str) -> dict | None:
    """The metrics stored at ``path`` (None when absent; a warning and None when unreadable)."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or data.get("key") != key or not isinstance(data.get("metrics"), dict):
            raise ValueError("not a cell result of this key")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        warnings.warn(f"{path}: unreadable cell file ({exc}); recomputing it", stacklevel=3)
        return None
    return data["metrics"]


def _init_worker() -> None:
    """Pool initializer: one BLAS and one numba thread in the worker."""
    import numba

    numba.set_num_threads(1)
    threadpool_limits(1)


@contextmanager
def _single_threaded_here() -> Iterator[None]:
    """One BLAS and one numba thread in this process while cells run in it."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        numba.set_num_threads(before)


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Environment inherited by spawned workers: one thread for OpenMP, OpenBLAS, MKL and numba
    (read when their libraries load, before any initializer runs)."""
    saved = {name: os.environ.get(name) for name in _ONE_THREAD}
    os.environ.update(dict.fromkeys(_ONE_THREAD, "1"))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def run_cells(cells: Sequence[Cell], out_dir: str | os.PathLike, workers: int = 1, desc: str = "sweep") -> list[dict]:
    """Run (or resume) ``cells``; return their metrics, in the order of ``cells``.

    :param cells: the episodes; repeated cells (same key) run once.
    :param out_dir: results go to ``out_dir/cells/<key>.json``; finished cells found there are reused.
    :param workers: processes (1: run in this process).
    :param desc: label of the progress bar.
    :raises ValueError: for ``workers`` < 1.  An exception raised by a cell stops the sweep (the
        cells finished so far stay stored) and is raised again here.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: {workers!r}; expected an integer >= 1")
    folder = Path(out_dir) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    unique = {cell.key: cell for cell in cells}
    done: dict[str, dict] = {}
    for key in unique:
        metrics = _load(folder / f"{key}.json", key)
        if metrics is not None:
            done[key] = metrics
    todo = [key for key in unique if key not in done]
    with tqdm(total=len(unique), initial=len(done), desc=desc, unit="cell") as bar:
        if workers == 1 or len(todo) <= 1:
            with _single_threaded_here():
                for key in todo:
                    done[key] = _compute(unique[key], folder / f"{key}.json")
                    bar.update()
        else:
            with _single_threaded_children(), ProcessPoolExecutor(
                    max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker) as pool:
                futures = {pool.submit(_compute, unique[key], folder / f"{key}.json"): key for key in todo}
                pending = set(futures)
                while pending:
                    finished, pending = wait(pending, return_when=FIRST_EXCEPTION)
                    for fut in finished:
                        if fut.exception() is not None:
                            for other in pending:
                                other.cancel()
                            raise fut.exception()
                        done[futures[fut]] = fut.result()
                        bar.update()
    return [done[cell.key] for cell in cells]


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (NaN, NaN for n = 0).

    ``(c - h, c + h)`` with ``c = (k + z^2/2) / (n + z^2)``,
    ``h = z / (n + z^2) * sqrt(k (n - k) / n + z^2 / 4)`` and z the two-sided normal quantile;
    exactly 0 at k = 0 and 1 at k = n (where the formula is, up to rounding).
    """
    if n == 0:
        return math.nan, math.nan
    if not 0 <= k <= n:
        raise ValueError(f"k: {k}; expected 0 <= k <= n = {n}")
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    c = (k + z * z / 2.0) / (n + z * z)
    h = z / (n + z * z) * math.sqrt(k * (n - k) / n + z * z / 4.0)
    return (0.0 if k == 0 else c - h), (1.0 if k == n else c + h)


def bootstrap_mean_ci(x: Sequence[float], confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """Mean of ``x`` and its bootstrap interval (BCa, 9,999 resamples, generator seeded by ``seed``).

    NaN for no data; when every value is the same, every resample has that mean and the interval
    is the single point.
    """
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if np.ptp(x) == 0.0:
        return mean, mean, mean
    ci = stats.bootstrap((x,), np.mean, confidence_level=confidence,
                         random_state=np.random.default_rng(seed)).confidence_interval
    return mean, float(ci.low), float(ci.high)
