"""One sweep engine for the evaluation commands: keyed, cached, resumable, parallel cells.

A **cell** is one closed-loop episode, ``rollout(config, make_controller(controller, **params), seed)``
(:func:`cavenv.rollout`, :func:`cavftc.controllers.registry.make_controller`), given by a :class:`Cell`
(a :class:`~cavenv.config.CAVConfig`, a controller name, its parameters and a scenario seed).  A cell
may instead fix the traffic and vary only the noise and the channel: with ``scenario_seed`` set, the
scenario is drawn from ``scenario_seed`` and ``seed`` gives only the key of its noise and channel draws
(:attr:`Cell.scenario_seed`).
Its **key** is the SHA-256 of the canonical JSON of the full config dict
(:meth:`CAVConfig.to_dict`), the controller name and parameters, the seed, the scenario seed and
the fingerprint of the code that runs it (:func:`cavftc.eval.code_fingerprint.code_fingerprint`: the
source of ``cavenv`` and ``cavftc`` without comments and docstrings, the policy files, the numerical
libraries' versions), so two cells share a result exactly when they are the same episode of the same
code: change a default, a model line or a policy and every cell recomputes.
A cell may carry a ``scenario`` label and the ``overrides`` that made its config (for the
tables); they are not part of the key.

A cell runs on our plant (``plant="kernel"``, the default: :func:`cavenv.rollout`), on
highway-env's vehicles (``plant="highway"``: :func:`cavenv.highway_bridge.run_highway`, the
optional extra ``highway``; the same scenario, controller and diagnosis on highway-env's kinematic
bicycles), or in Eclipse SUMO (``plant="sumo"``: :func:`cavftc.eval.sumo_reference.run_sumo`, the extra
``sumo``; the scenario's arrivals and routes driven by SUMO's own drivers through the SUMO junction
standing for the cell's ``scheduler.kind``, :data:`cavftc.eval.sumo_reference.JUNCTION_OF_SCHEDULER`: no
set-point controller acts, so a SUMO cell's controller is ``nominal``, and it measures the traffic
columns and SUMO's collisions only).  The plant is part of the key of a highway or SUMO cell (a SUMO
cell's also holds the vehicle type's tau).

Storage.  :func:`run_cells` stores each finished cell as ``<out>/cells/<key>.json`` (written
atomically by :func:`cavenv.atomic_io.write_json`, by this process as each result arrives: the
cell, its config and its metrics), so a rerun skips every finished cell: a sweep killed
part-way resumes and loses none but the cells that were running.  A cell file that cannot be
read is warned about (with its name) and recomputed.  When the sweep is complete, every
episode is also written as one Parquet table, ``<out>/episodes.parquet`` (pyarrow; a temporary
file moved into place; one row per cell asked for, in order: :func:`episode_rows` has the
columns), which :func:`read_episodes` reads back.

Backends (``backend``):

* ``local``: cells run in this process (``workers=1``) or over a pool of ``workers`` processes
  started with ``spawn`` (numba's threads and ``fork`` do not mix);
* ``ray``: every cell is a Ray task (``num_cpus=1``), on the Ray runtime this process is already
  connected to, or on the cluster at ``address`` (``ray.init(address=...)``), or else on a local
  Ray started here with ``num_cpus=workers`` (and shut down at the end).  Ray is the optional
  extra ``ray``, imported only here.  Results are collected as they finish; this process
  writes the cell files, so the workers need no shared file system.

Every process, this one included while it runs cells, is limited to one BLAS thread and one
numba thread (the FTC's small dense solves only lose from more).  Everything is seeded by the
cell, and cells are independent, so the results do not depend on the backend or the worker
count.  A tqdm bar shows the progress and the ETA.

Per cell (:func:`cell_metrics`): every metric of :func:`cavenv.summarize` and of
:func:`cavenv.metrics.traffic_metrics` (throughput [veh/min], delay [s/veh], stops, time to
collision [s], vehicle counts), plus

* ``false_alarms``: healthy vehicles of the episode declared faulty (``Trajectory.detected_at``
  finite), plus faulty vehicles declared before their fault's onset;
* ``detected`` (bool) and ``detection_delay_s`` [s] (declaration minus onset; NaN when not
  declared after the onset) of the first fault of the schedule (None and NaN without a fault);
* ``diag_rmse`` [m/s^2]: RMS of f_hat - f of the first fault's vehicle over the steps it drives
  from the onset on (NaN without a fault, or when it never drives after the onset);
* ``speeding_healthy_s`` [vehicle-s]: ``speeding_s`` counted over healthy vehicles only (a
  positive fault drives its own car above M whatever the other cars do);
* on the highway plant also ``collisions_footprint`` and ``collisions_highway_env`` (vehicles our
  footprint check and highway-env's ``crashed`` flag saw in a collision; ``collisions`` counts
  either) and ``max_lateral_m`` [m] (largest |q| of a driving vehicle);
* on the SUMO plant only the traffic columns of :func:`cavftc.eval.sumo_reference.sumo_traffic_metrics`
  (the same definitions on SUMO's tripinfo), ``collisions`` (vehicles SUMO saw collide) and the
  vehicle counts; every other metric is missing (NaN in the tables).

Controllers: every name of :mod:`cavftc.controllers.registry` (``nominal``, ``ftc``, ``ftc_paper``,
``local``, ``fixed_theta``, ``oracle_ftc``, ``cbf_qp``, ``oracle_brake``, ``learned``, ``learned_ppo``,
``learned_shielded``).

Statistics for the tables are in :mod:`cavftc.eval.statistics`.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from cavenv import rollout, summarize
from cavenv.atomic_io import atomic_write, write_json
from cavenv.config import CAVConfig
from cavenv.counter_rng import draw_key
from cavenv.geometry import Intersection
from cavenv.metrics import traffic_metrics
from cavenv.rollout import Trajectory
from cavenv.schedule import build_scenario
from cavftc.controllers.registry import FACTORIES, controller_parameters, make_controller
from cavftc.eval.code_fingerprint import code_fingerprint
from cavftc.eval.sumo_reference import DEFAULT_TAU, JUNCTION_OF_SCHEDULER, run_sumo, sumo_traffic_metrics

BACKENDS = ("local", "ray")
EPISODES_FILE = "episodes.parquet"
# the columns of episodes.parquet that describe the cell (then come the metrics, metric_ prefixed on a clash)
CELL_COLUMNS = ("key", "scenario", "controller", "seed", "scenario_seed", "overrides", "plant")
# the plants a cell runs on: ours (cavenv.rollout), highway-env's vehicles (cavenv.highway_bridge), SUMO
PLANTS = ("kernel", "highway", "sumo")
# largest recording of one kernel cell [B] (a steady-state traffic cell of ~1,700 vehicle slots over 1,440 s at
# dt = 0.1 s takes 3 GB; with one cell per worker)
CELL_MAX_RECORD_BYTES = 4 * 1024 ** 3
# metrics only a highway cell has (cell_metrics plus these)
HIGHWAY_METRICS = ("collisions_footprint", "collisions_highway_env", "max_lateral_m")

_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def _check_seed(name: str, value, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        kind = "None or a non-negative integer" if optional else "a non-negative integer"
        raise ValueError(f"{name}: {value!r}; expected {kind}")
    return int(value)


@dataclass(frozen=True)
class Cell:
    """One episode of a sweep: ``config`` run by the controller named ``controller`` on the
    scenario drawn from ``seed`` (a non-negative integer).

    With ``scenario_seed`` (a non-negative integer) the traffic is the scenario drawn from
    ``scenario_seed`` (the controller is reset with it too), and ``seed`` draws only the key of
    its noise and channel draws, ``draw_key(np.random.default_rng([scenario_seed, seed]))``:
    the same traffic under different noise and channel realisations.

    ``params`` (a mapping, stored as its canonical JSON text) are the controller's constructor
    parameters (:func:`~cavftc.controllers.registry.make_controller`); part of the key.

    ``plant`` is one of :data:`PLANTS` (module docstring).

    ``scenario`` (a label) and ``overrides`` (a mapping, stored as its canonical JSON text: the
    changes that made ``config`` from a base) describe the cell in the episode table; they are
    not part of the key nor of equality.
    """

    config: CAVConfig
    controller: str
    seed: int
    scenario_seed: int | None = None
    scenario: str = field(default="", compare=False)
    overrides: str = field(default="{}", compare=False)
    plant: str = "kernel"
    params: str = "{}"

    def __post_init__(self) -> None:
        if not isinstance(self.config, CAVConfig):
            raise ValueError(f"config: expected a CAVConfig, got {type(self.config).__name__}")
        if self.controller not in FACTORIES:
            raise ValueError(f"controller: {self.controller!r} is not one of {sorted(FACTORIES)}")
        if isinstance(self.params, Mapping):
            unknown = sorted(set(self.params) - set(controller_parameters(self.controller)))
            if unknown:
                raise ValueError(f"params: controller {self.controller!r} takes no parameter(s) "
                                 f"{', '.join(unknown)}; it takes {controller_parameters(self.controller)}")
            object.__setattr__(self, "params", json.dumps(dict(self.params), sort_keys=True))
        elif not isinstance(self.params, str):
            raise ValueError(f"params: expected a mapping of the controller's parameters, got "
                             f"{type(self.params).__name__}")
        object.__setattr__(self, "seed", _check_seed("seed", self.seed))
        object.__setattr__(self, "scenario_seed", _check_seed("scenario_seed", self.scenario_seed, optional=True))
        if self.plant not in PLANTS:
            raise ValueError(f"plant: {self.plant!r} is not one of {list(PLANTS)}")
        if not isinstance(self.scenario, str):
            raise ValueError(f"scenario: {self.scenario!r}; expected a label (str)")
        if isinstance(self.overrides, Mapping):
            object.__setattr__(self, "overrides", json.dumps(self.overrides, sort_keys=True))
        elif not isinstance(self.overrides, str):
            raise ValueError(f"overrides: expected a mapping or its JSON text, got {type(self.overrides).__name__}")

    @property
    def key(self) -> str:
        """SHA-256 (64 hex digits) of the full config, the controller and its parameters, the seeds, the
        code fingerprint and (a highway or SUMO cell) the plant."""
        fields = {"config": self.config.to_dict(), "controller": self.controller, "params": json.loads(self.params),
                  "seed": self.seed, "scenario_seed": self.scenario_seed, "code": code_fingerprint()}
        if self.plant != "kernel":
            fields["plant"] = self.plant
        if self.plant == "sumo":
            fields["sumo_tau"] = DEFAULT_TAU
        blob = json.dumps(fields, sort_keys=True)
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
    out.update({k: v for k, v in traffic_metrics(traj).items() if k not in out})
    return out


def simulate_cell(cell: Cell) -> dict:
    """Run one cell on its plant and measure it (no caching)."""
    controller = make_controller(cell.controller, **json.loads(cell.params))
    cfg, seed, sc = cell.config, cell.seed, None
    if cell.scenario_seed is not None:
        seed = cell.scenario_seed
        sc = build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(cell.scenario_seed))
        key = draw_key(np.random.default_rng([cell.scenario_seed, cell.seed]))
        sc = replace(sc, key=np.array(key, dtype=np.uint64))
    if cell.plant == "kernel":
        return cell_metrics(rollout(cfg, controller, seed=seed, scenario=sc, max_record_bytes=CELL_MAX_RECORD_BYTES))
    if cell.plant == "sumo":
        if sc is None:
            sc = build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(seed))
        return sumo_traffic_metrics(run_sumo(cfg, sc, JUNCTION_OF_SCHEDULER[cfg.scheduler.kind]), cfg)
    from cavenv.highway_bridge import run_highway, summarize_highway

    run = run_highway(cfg, controller, seed=seed, scenario=sc)
    out = cell_metrics(run.trajectory)
    extra = summarize_highway(run)
    out.update({k: extra[k] for k in HIGHWAY_METRICS})
    return out


def _store(cell: Cell, path: Path, metrics: dict) -> None:
    """Write the cell file of ``cell`` (atomically)."""
    write_json(path, {"key": cell.key, "code": code_fingerprint(), "controller": cell.controller,
                      "params": json.loads(cell.params),
                      "seed": cell.seed, "scenario_seed": cell.scenario_seed, "plant": cell.plant,
                      "config": cell.config.to_dict(), "metrics": metrics})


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


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_cells`: ``done`` of ``total`` cells are stored, a rerun resumes from them."""

    def __init__(self, done: int, total: int):
        super().__init__(f"interrupted; {done} of {total} cells done, rerun to resume")
        self.done, self.total = done, total


def _init_worker(parent: int) -> None:
    """Pool initializer: one BLAS and one numba thread in the worker, Ctrl-C left to the parent (which stops
    the pool), a thread lock for tqdm's bars (its default is a multiprocessing lock, which a stopped
    worker would leave registered: "leaked semaphore objects" at exit), and a watch on the parent: a
    worker whose sweep was killed (``kill``, the OOM killer), so that nobody stops the pool, exits at once
    (Linux: :func:`_die_with_parent`) or within ORPHAN_POLL seconds instead of waiting for work forever.
    ``parent`` is the sweep's process id as the sweep gave it: a worker still importing when the sweep was
    killed has been handed to another parent before its first look."""
    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    tqdm.set_lock(threading.RLock())
    numba.set_num_threads(1)
    threadpool_limits(1)
    _die_with_parent(parent)
    threading.Thread(target=_exit_when_orphaned, args=(parent,), daemon=True, name="orphan-watch").start()


ORPHAN_POLL = 1.0  # [s] between a pool worker's checks that its sweep is alive


def _die_with_parent(parent: int) -> None:
    """On Linux, have the kernel kill this process when the thread that started it ends (``prctl``
    PR_SET_PDEATHSIG; the pool starts its workers from the thread that submits, which runs the sweep to its
    end).  The watch thread of :func:`_exit_when_orphaned` needs the GIL, which a long compiled call (a
    kernel run or a numba compilation) holds for seconds; the signal does not.  Elsewhere a no-op."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl in this C library: the watch thread alone
        return
    if os.getppid() != parent:  # the parent went before the request was made
        os._exit(1)


PR_SET_PDEATHSIG = 1  # <sys/prctl.h>


def _exit_when_orphaned(parent: int) -> None:
    """Exit this process (code 1, nothing to clean up: a cell is stored only by the parent) once its parent
    is gone: a killed process's children are handed to another, so the parent id changes."""
    while os.getppid() == parent:
        time.sleep(ORPHAN_POLL)
    os._exit(1)


@contextmanager
def _ctrl_c_ignored() -> Iterator[None]:
    """SIGINT ignored in this process meanwhile (in the main thread only), so that the workers started
    meanwhile inherit it ignored from their first instruction (a Ctrl-C reaches the whole process group)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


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


def _simulate_single_threaded(cell: Cell) -> dict:
    """A Ray task's body: :func:`simulate_cell` with one BLAS and one numba thread."""
    with _single_threaded_here():
        return simulate_cell(cell)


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


def _check_backend(backend: str, workers: int, address: str | None) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: {workers!r}; expected an integer >= 1")
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not one of {list(BACKENDS)}")
    if address is not None and (backend != "ray" or not isinstance(address, str) or not address):
        raise ValueError(f"address: {address!r}; a Ray cluster address (e.g. 'auto' or 'ray://host:10001') "
                         "is taken only with backend 'ray'")


def run_cells(cells: Sequence[Cell], out_dir: str | os.PathLike, workers: int = 1, desc: str = "sweep",
              backend: str = "local", address: str | None = None) -> list[dict]:
    """Run (or resume) ``cells``; return their metrics, in the order of ``cells``.

    :param cells: the episodes; repeated cells (same key) run once.
    :param out_dir: results go to ``out_dir/cells/<key>.json``; finished cells found there are reused.
        When all are done, ``out_dir/episodes.parquet`` gets one row per entry of ``cells``.
    :param workers: processes (``local``; 1: run in this process), or the CPUs of the local Ray
        started when ``backend`` is ``ray`` and no Ray runtime is connected nor ``address`` given.
    :param desc: label of the progress bar.
    :param backend: ``"local"`` or ``"ray"`` (module docstring).
    :param address: a Ray cluster to connect to (``ray.init(address=address)``; ``ray`` only).
    :raises ValueError: for ``workers`` < 1, an unknown backend, or an address without ``ray``.
        An exception raised by a cell stops the sweep (the cells finished so far stay stored) and
        is raised again here.
    :raises ImportError: for ``ray`` without the extra installed (with the install hint).
    :raises SweepInterrupted: on Ctrl-C (a ``KeyboardInterrupt``: the workers are stopped, the cells
        finished so far stay stored).
    """
    _check_backend(backend, workers, address)
    folder = Path(out_dir) / "cells"
    folder.mkdir(parents=True, exist_ok=True)
    unique = {cell.key: cell for cell in cells}
    done: dict[str, dict] = {}
    for key in unique:
        metrics = _load(folder / f"{key}.json", key)
        if metrics is not None:
            done[key] = metrics
    todo = [unique[key] for key in unique if key not in done]
    try:
        _run_todo(todo, done, folder, workers, desc, backend, address, len(unique))
    except KeyboardInterrupt:
        raise SweepInterrupted(len(done), len(unique)) from None
    results = [done[cell.key] for cell in cells]
    write_episodes(Path(out_dir) / EPISODES_FILE, cells, results)
    return results


def _run_todo(todo: list[Cell], done: dict[str, dict], folder: Path, workers: int, desc: str, backend: str,
              address: str | None, total: int) -> None:
    """Run ``todo`` on ``backend``, storing each result in ``folder`` and ``done`` as it arrives."""
    with tqdm(total=total, initial=len(done), desc=desc, unit="cell") as bar:

        def finished(cell: Cell, metrics: dict) -> None:
            _store(cell, folder / f"{cell.key}.json", metrics)
            done[cell.key] = metrics
            bar.update()

        if backend == "ray" and todo:
            _run_ray(todo, workers, address, finished)
        elif workers == 1 or len(todo) <= 1:
            with _single_threaded_here():
                for cell in todo:
                    finished(cell, simulate_cell(cell))
        else:
            _run_pool(todo, workers, finished)


def _run_pool(todo: list[Cell], workers: int, finished: Callable[[Cell, dict], None]) -> None:
    """Run ``todo`` over a spawn process pool, calling ``finished`` as each result arrives.  On Ctrl-C the
    queued cells are cancelled and the workers (which ignore it) terminated."""
    before = set(multiprocessing.active_children())
    with _single_threaded_children(), ProcessPoolExecutor(
            max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker, initargs=(os.getpid(),)) as pool:
        try:
            with _ctrl_c_ignored():  # the workers start during the submits
                futures = {pool.submit(simulate_cell, cell): cell for cell in todo}
            pending = set(futures)
            while pending:
                ready, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in ready:
                    if fut.exception() is not None:
                        for other in pending:
                            other.cancel()
                        raise fut.exception()
                    finished(futures[fut], fut.result())
        except KeyboardInterrupt:
            # stop the workers first: the pool then fails what is left and cleans up as for a lost worker
            for child in set(multiprocessing.active_children()) - before:
                child.terminate()
                child.join()
            pool.shutdown(wait=True)
            raise


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"backend 'ray' needs the optional extra: pip install -e '.[ray]' ({exc})") from None
    return ray


def _run_ray(todo: list[Cell], workers: int, address: str | None, finished: Callable[[Cell, dict], None]) -> None:
    """Run ``todo`` as Ray tasks (one CPU each), calling ``finished`` as each result arrives.

    Uses the Ray runtime this process is connected to; else connects to ``address``, or starts a
    local Ray with ``workers`` CPUs, and shuts down what it started."""
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        one_thread = {"env_vars": dict.fromkeys(_ONE_THREAD, "1")}
        if address is not None:
            ray.init(address=address, runtime_env=one_thread, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, runtime_env=one_thread, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1)(_simulate_single_threaded)  # Ray's retries on a lost worker: cells are pure
        refs = {task.remote(cell): cell for cell in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    metrics = ray.get(ref)
                except BaseException:
                    for other in pending:
                        ray.cancel(other)
                    raise
                finished(refs[ref], metrics)
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------- the episode table
def episode_rows(cells: Sequence[Cell], results: Sequence[dict]) -> list[dict]:
    """One flat row per cell: :data:`CELL_COLUMNS` (``overrides`` as JSON text, ``scenario_seed``
    None when not set), then every metric (a metric whose name is a cell column, such as the
    ``controller`` and ``seed`` that :func:`cavenv.summarize` reports, gets the prefix ``metric_``)."""
    rows = []
    for cell, metrics in zip(cells, results, strict=True):
        row = {"key": cell.key, "scenario": cell.scenario, "controller": cell.controller, "seed": cell.seed,
               "scenario_seed": cell.scenario_seed, "overrides": cell.overrides, "plant": cell.plant}
        for name, value in metrics.items():
            row[f"metric_{name}" if name in CELL_COLUMNS else name] = value
        rows.append(row)
    return rows


def write_episodes(path: str | os.PathLike, cells: Sequence[Cell], results: Sequence[dict]) -> Path:
    """Write :func:`episode_rows` as a Parquet table at ``path`` (a temporary file moved into place).

    Columns are the union over the rows (a metric missing from a row is null there), in order of
    first appearance; each column's type is inferred (a float column with NaN and inf keeps them).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = episode_rows(cells, results)
    names = dict.fromkeys(CELL_COLUMNS)
    for row in rows:
        names.update(dict.fromkeys(row))
    columns = {}
    for name in names:
        values = [row.get(name) for row in rows]
        try:
            columns[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise ValueError(f"{name}: the episodes' values do not make one Parquet column ({exc})") from None
    if not rows:
        columns = {name: pa.array([], type=pa.string()) for name in CELL_COLUMNS}
    table = pa.table(columns)
    return atomic_write(path, lambda fh: pq.write_table(table, fh))


def read_episodes(path: str | os.PathLike) -> list[dict]:
    """The rows of an ``episodes.parquet`` file, as written by :func:`write_episodes`."""
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()
