"""``cavftc eval``: every controller on every scenario over common seeds, with intervals.

An **eval config** (YAML, ``configs/eval/*.yaml``; :class:`EvalConfig`) names a base plant, a
list of scenarios (each a set of config overrides), the controllers, the seeds and the table
columns.  Every (scenario, controller, seed) is a cell of :mod:`cavftc.eval.sweep_engine`, which keys,
stores, resumes and parallelises them (``local`` process pool or ``ray``) and writes every
episode to ``<out>/episodes.parquet``.  Keys (unknown keys and bad values fail naming the field):

===============  =====================================================================  ============
key              meaning                                                                default
===============  =====================================================================  ============
``description``  one line for the summary's heading                                     ``""``
``base``         YAML config file(s), relative to the eval config's folder; later       the defaults
                 files change the keys they give (nested groups key by key)              (paper)
``overrides``    config changes applied on top of ``base`` (same keys as a config       ``{}``
                 file, nested groups partial)
``scenarios``    list (at least one) of scenarios, each with the keys below             required
``controllers``  names of :mod:`cavftc.controllers.registry` (``nominal``, ``ftc``,        required
                 ``ftc_paper``, ``local``, ``fixed_theta``, ``oracle_ftc``, ...)
``baseline``     controller the paired differences are taken against                    ``nominal``
``seeds``        episodes per (scenario, controller): seeds i = 0 .. seeds - 1, or an    required
                 explicit list of scenario seeds (e.g. ``[688]``, the paper's example)
``root_seed``    seed i is ``default_rng([root_seed, i]).integers(2**31)``, the same     required with
                 for every scenario and controller (common random numbers); not given    a count
                 with an explicit list
``metrics``      table columns after the collision rate: per-episode metrics of         :data:`DEFAULT_METRICS`
                 :func:`cavftc.eval.sweep_engine.cell_metrics` or of :data:`DERIVED`
``confidence``   level of every interval                                                0.95
``plants``       the plants every scenario runs on                                      ``[kernel]``
                 (:data:`~cavftc.eval.sweep_engine.PLANTS`): ``kernel`` (ours),
                 ``highway`` (highway-env's vehicles, extra ``highway``) and ``sumo``
                 (Eclipse SUMO's drivers on the same arrivals, extra ``sumo``: fault-free Poisson scenarios only, run by
                 the ``nominal`` row alone, which must be the baseline); on a plant
                 other than the first a scenario is named ``<name>@<plant>`` (and a
                 family ``<family>@<plant>``)
``curves``       trade-off plots, each ``{name, x, y, families, controllers}``: mean    ``[]``
                 metric y against mean metric x along each family (e.g. ``x:
                 throughput_veh_per_min, y: delay_s_per_veh`` over demand-rate
                 families, one per scheduler); ``controllers`` default all; with
                 ``webster: <family>`` (a fixed-time light's family, on such axes)
                 also Webster's delay formula against the arrival flow of each
                 member's demand (:func:`cavenv.signal_plan.webster_delay`)
===============  =====================================================================  ============

A scenario: ``name`` (letters, digits, ``_ . + -``; unique), ``fault`` (one fault entry as in a
config's ``faults`` list, a list of them, or ``none``), ``overrides`` (any config changes:
``demand: {mode: poisson, rate: 0.1}``, ``channel: {drop_model: bernoulli, drop_rate: 0.2,
delay: 0.05}``, ``noise``, ``diagnosis: {estimator: kalman}``, ``scheduler: {kind: fixed_time}``,
...), and ``vary: {parameter: P, values: [...]}``, which makes a **family**: one scenario
per value, named ``name[P=value]``, with the dotted config field ``P`` (``demand.rate``,
``channel.drop_rate``, ``horizon``, ...) or ``fault.F`` (a field of the scenario's one fault:
``fault.magnitude``, ``fault.onset``, ...) set to the value.  Fault ``onset`` is the absolute
time [s]; ``vehicle`` the index in the scenario's vehicle order.  ``controllers`` (optional) runs
only that subset of the eval's controllers on the scenario (it must hold the ``baseline``), e.g.
the scheduler families of the quick preset with the nominal controller alone.

Outputs in ``--out`` (besides ``cells/`` and ``episodes.parquet``):

* ``summary.md`` / ``summary.csv``: per scenario and controller, the episodes n, the collision
  rate (episodes in which any footprint touched another, k/n with its Wilson interval) and, for
  every metric, the mean with its bootstrap (BCa) interval over the episodes where the metric is
  finite (``min_distance_m`` is inf when no two cars were ever on the road together, a
  ``detection_delay_s`` NaN when the fault was not declared): the CSV also has ``<m>_lo``,
  ``<m>_hi`` and ``<m>_n`` (episodes counted).  Where a scenario also runs ``oracle_brake``
  (:mod:`cavftc.controllers.oracle_brake`), every row of it shows how many of the seeds no controller of
  the scenario got through without a collision, the oracle included ("k/n ...; unavoidable u/n",
  CSV column ``unavoidable``; empty where the oracle did not run): an upper bound of the collisions
  physics makes unavoidable on those draws (the oracle alone is no bound: braking everyone can cause
  collisions a milder law avoids);
* ``paired.md`` / ``paired.csv``: per scenario and controller other than the baseline, the mean
  paired difference controller - baseline over the common seeds (the collision indicator and
  every metric; a seed counts for a metric when both values are finite) with its bootstrap interval;
* ``bars.png``: collision rate and every metric, bars per controller, grouped by scenario, with
  the intervals; ``family_<name>.png``: the same against the varied parameter, one line per
  controller with its interval as a band; ``curve_<name>.png``: each curve of ``curves``;
* ``capacity.md`` / ``capacity.csv`` (where scenarios vary a Poisson ``demand.rate``): per family, plant
  and controller, the estimated capacity [veh/min], the largest mean throughput among its *saturated*
  points (those whose throughput falls short of the offered demand, rate x 4 approaches, by more than
  :data:`SATURATED_SHORTFALL`), with its interval, the demand it was measured at and the saturated
  points' count; "not reached" where no point is saturated (the largest throughput is then a lower
  bound);
* ``eval_config.json``: what ran (the base config, every scenario's overrides and config hash,
  the seeds).

Deviation from a per-seed-draw design: the scenario seeds are shared by all scenarios, so the
traffic of seed i is the same in every scenario whose demand is the same (paired comparisons
across scenarios too).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from cavenv.atomic_io import write_json, write_text
from cavenv.config import CAVConfig, _yaml_loader
from cavenv.geometry import APPROACHES, Intersection
from cavenv.reporting import csv_text, markdown_table, pyplot
from cavenv.signal_plan import approach_flow, webster_delay
from cavftc.controllers.registry import controller_names

from . import sweep_engine
from .statistics import bootstrap_mean_ci, paired_difference_ci, wilson_interval
from .sumo_reference import require_sumo
from .sweep_engine import BACKENDS, HIGHWAY_METRICS, PLANTS, Cell, run_cells

KEYS = ("description", "base", "overrides", "scenarios", "controllers", "baseline", "seeds", "root_seed", "metrics",
        "confidence", "curves", "plants")
SCENARIO_KEYS = ("name", "fault", "overrides", "vary", "controllers")
VARY_KEYS = ("parameter", "values")
CURVE_KEYS = ("name", "x", "y", "families", "controllers", "webster")
NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")
ORACLE = "oracle_brake"  # the controller whose collisions a scenario's rows show as unavoidable
DEFAULT_METRICS = ("delta_violation_s", "min_distance_m", "mean_speed_ratio", "J", "energy_per_vehicle_kJ")


def _energy_per_vehicle(m: dict) -> float:
    return m["energy_kJ"] / m["vehicles"] if m.get("vehicles") and "energy_kJ" in m else math.nan


# metric name -> per-episode value computed from the cell's metrics; energy_per_vehicle_kJ [kJ]: the episode's battery
# energy over the vehicles present
DERIVED: dict[str, Callable[[dict], float]] = {
    "energy_per_vehicle_kJ": _energy_per_vehicle,
}
# column headings (a metric without one is headed by its name)
LABELS = {
    "collision_rate": "collision rate", "delta_violation_s": "δ-violation time [s]",
    "min_distance_m": "min distance [m]", "mean_speed_ratio": "mean speed / M", "J": "J of (12)",
    "energy_per_vehicle_kJ": "energy per vehicle [kJ]", "energy_kJ": "energy [kJ]", "speeding_s": "speeding [veh·s]",
    "false_alarms": "false alarms", "detection_delay_s": "detection delay [s]", "diag_rmse": "RMS f̂ error [m/s²]",
    "collisions": "crashed vehicles", "max_decel_mps2": "max deceleration [m/s²]",
    "limit_s": "at a limit [veh·s]", "governor_s": "at the governor [veh·s]",
    "throughput_veh_per_min": "throughput [veh/min]", "delay_s_per_veh": "control delay [s/veh]",
    "insertion_wait_s_per_veh": "insertion wait [s/veh]", "queue_veh": "queue [veh]",
    "backlog_veh": "waiting off the map [veh]",
    "stops_per_veh": "stops per vehicle", "stopped_s_per_veh": "stopped time [s/veh]", "ttc_min_s": "min TTC [s]",
    "collisions_highway_env": "crashed by highway-env's flag", "collisions_footprint": "crashed by footprint",
    "max_lateral_m": "max |q| [m]",
}


@cache
def known_metrics() -> tuple[str, ...]:
    """Names a table column may take: the numeric metrics of one (tiny) cell, those of a highway cell
    only (:data:`cavftc.eval.sweep_engine.HIGHWAY_METRICS`; missing, not counted, on the kernel) and :data:`DERIVED`."""
    from cavenv import rollout

    cfg = CAVConfig(horizon=0.2, demand={"n_min": 1, "n_max": 1}, faults=[{"vehicle": 0, "onset": 0.1}])
    metrics = sweep_engine.cell_metrics(rollout(cfg, None, seed=0))
    numeric = [k for k, v in metrics.items() if k not in sweep_engine.CELL_COLUMNS
               and (v is None or isinstance(v, (bool, int, float, np.number)))]
    return tuple(numeric) + HIGHWAY_METRICS + tuple(DERIVED)


@dataclass(frozen=True)
class Scenario:
    """One scenario: its ``config`` (the base with ``overrides``, JSON text, applied); for a
    family member the ``family`` name, the varied ``parameter`` and its ``value``; the ``plant`` it runs on."""

    name: str
    config: CAVConfig
    overrides: str
    family: str | None = None
    parameter: str | None = None
    value: Any = None
    controllers: tuple[str, ...] = ()  # a subset of the eval's controllers run on it (empty: all)
    plant: str = "kernel"


@dataclass(frozen=True)
class Curve:
    """A trade-off plot: mean ``y`` against mean ``x`` along each family in ``families``, one line
    per family and controller (e.g. delay against throughput over demand rates, per scheduler)."""

    name: str
    x: str
    y: str
    families: tuple[str, ...]
    controllers: tuple[str, ...]
    webster: str | None = None


@dataclass(frozen=True)
class EvalConfig:
    """A validated eval config (module docstring); build with :meth:`from_yaml` or :meth:`from_dict`."""

    base: CAVConfig
    scenarios: tuple[Scenario, ...]
    controllers: tuple[str, ...]
    seeds: int
    root_seed: int | None
    baseline: str = "nominal"
    metrics: tuple[str, ...] = DEFAULT_METRICS
    confidence: float = 0.95
    description: str = ""
    curves: tuple[Curve, ...] = ()
    plants: tuple[str, ...] = ("kernel",)
    seed_list: tuple[int, ...] = ()  # explicit scenario seeds (root_seed None), or () for seeds from root_seed
    source: dict = field(default_factory=dict, compare=False)

    @property
    def row_metrics(self) -> tuple[str, ...]:
        """The metrics the summary rows carry: the table's, then those only the curves need."""
        extra = [m for c in self.curves for m in (c.x, c.y) if m not in self.metrics]
        return self.metrics + tuple(dict.fromkeys(extra))

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> EvalConfig:
        """Load and validate ``path``; base files are relative to its folder.  Errors name the file and field."""
        import yaml

        path = Path(path)
        try:
            data = yaml.load(path.read_bytes(), Loader=_yaml_loader())
        except OSError as exc:
            raise ValueError(f"{path}: {exc.strerror}; expected an eval config YAML file") from None
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML: {exc}") from None
        try:
            return cls.from_dict(data, folder=path.parent)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @classmethod
    def from_dict(cls, data: Any, folder: str | os.PathLike = ".") -> EvalConfig:
        """Validate a mapping of the module docstring's keys (``base`` files relative to ``folder``)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"eval config: expected a mapping of keys, got {type(data).__name__}")
        unknown = sorted(set(data) - set(KEYS))
        if unknown:
            raise ValueError(f"eval config: unknown key(s) {unknown}; allowed keys are {sorted(KEYS)}")
        explicit = isinstance(data.get("seeds"), list)
        for key in ("scenarios", "controllers", "seeds") + (() if explicit else ("root_seed",)):
            if key not in data:
                raise ValueError(f"{key}: missing; it is required")
        description = data.get("description", "")
        if not isinstance(description, str):
            raise ValueError(f"description: expected a string, got {type(description).__name__}")
        base = _base_config(data.get("base"), Path(folder), data.get("overrides"))
        controllers = _names(data["controllers"], "controllers", controller_names())
        baseline = data.get("baseline", "nominal")
        if baseline not in controllers:
            raise ValueError(f"baseline: {baseline!r} is not one of the controllers {list(controllers)}")
        if explicit:
            seed_list = data["seeds"]
            if not seed_list:
                raise ValueError("seeds: an empty list; expected a count >= 1 or a non-empty list of seeds")
            for k, value in enumerate(seed_list):
                _integer(value, f"seeds[{k}]", 0)
                if value in seed_list[:k]:
                    raise ValueError(f"seeds[{k}]: {value} is listed twice")
            if "root_seed" in data:
                raise ValueError("root_seed: not used with an explicit list of seeds; give one or the other")
            seeds, root_seed, listed = len(seed_list), None, tuple(seed_list)
        else:
            seeds, listed = _integer(data["seeds"], "seeds", 1), ()
            root_seed = _integer(data["root_seed"], "root_seed", 0)
        metrics = _names(data.get("metrics", list(DEFAULT_METRICS)), "metrics", known_metrics())
        confidence = data.get("confidence", 0.95)
        if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.5 <= confidence < 1.0:
            raise ValueError(f"confidence: {confidence!r}; expected a number in [0.5, 1)")
        plants = _names(data.get("plants", ["kernel"]), "plants", PLANTS)
        specs = data["scenarios"]
        if not isinstance(specs, list) or not specs:
            raise ValueError("scenarios: expected a non-empty list of scenarios")
        scenarios: list[Scenario] = []
        for plant in plants:
            for i, spec in enumerate(specs):
                scenarios.extend(_scenarios(spec, f"scenarios[{i}]", base, controllers, baseline,
                                            plant, named=plant != plants[0]))
        seen: set[str] = set()
        for sc in scenarios:
            if sc.name in seen:
                raise ValueError(f"scenarios: the name {sc.name!r} is used twice; names must be unique")
            seen.add(sc.name)
        families = {sc.family for sc in scenarios if sc.family}
        clash = families & {sc.name for sc in scenarios if not sc.family}
        if clash:
            raise ValueError(f"scenarios: {sorted(clash)} name both a family and a scenario")
        curves = _curves(data.get("curves", []), families, controllers, scenarios)
        source = json.loads(json.dumps(dict(data), default=str))
        return cls(base=base, scenarios=tuple(scenarios), controllers=controllers, seeds=seeds, root_seed=root_seed,
                   baseline=baseline, metrics=metrics, confidence=float(confidence), description=description,
                   curves=curves, plants=plants, seed_list=listed, source=source)

    @property
    def episode_seeds(self) -> list[int]:
        """The scenario seeds: the explicit list, or seed i from ``default_rng([root_seed, i])`` (the first
        seeds do not depend on ``seeds``)."""
        if self.seed_list:
            return list(self.seed_list)
        return [int(np.random.default_rng([self.root_seed, i]).integers(2 ** 31)) for i in range(self.seeds)]

    def controllers_of(self, sc: Scenario) -> tuple[str, ...]:
        """The controllers run on scenario ``sc`` (its own subset, or all)."""
        return sc.controllers or self.controllers

    def cells(self) -> list[Cell]:
        """Every cell, scenario by scenario, then controller, then seed."""
        return [Cell(sc.config, ctrl, seed, scenario=sc.name, overrides=json.loads(sc.overrides), plant=sc.plant)
                for sc in self.scenarios for ctrl in self.controllers_of(sc) for seed in self.episode_seeds]


def _integer(value: Any, name: str, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ValueError(f"{name}: {value!r}; expected an integer >= {lo}")
    return value


def _names(value: Any, name: str, allowed: Sequence[str]) -> tuple[str, ...]:
    """A non-empty list of distinct names from ``allowed``."""
    if isinstance(value, str) or not isinstance(value, list) or not value:
        raise ValueError(f"{name}: expected a non-empty list of names from {list(allowed)}, got {value!r}")
    for k, item in enumerate(value):
        if item not in allowed:
            raise ValueError(f"{name}[{k}]: {item!r} is not one of {list(allowed)}")
        if item in value[:k]:
            raise ValueError(f"{name}[{k}]: {item!r} is listed twice")
    return tuple(value)


def _curves(specs: Any, families: set[str], controllers: tuple[str, ...],
            scenarios: Sequence[Scenario] = ()) -> tuple[Curve, ...]:
    """The validated ``curves`` entries."""
    if not isinstance(specs, list):
        raise ValueError(f"curves: expected a list of curves, got {type(specs).__name__}")
    out: list[Curve] = []
    for i, spec in enumerate(specs):
        where = f"curves[{i}]"
        if not isinstance(spec, Mapping):
            raise ValueError(f"{where}: expected a mapping with keys {list(CURVE_KEYS)}, got {type(spec).__name__}")
        unknown = sorted(set(spec) - set(CURVE_KEYS))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(CURVE_KEYS)}")
        for key in ("name", "x", "y", "families"):
            if key not in spec:
                raise ValueError(f"{where}.{key}: missing; it is required")
        name = spec["name"]
        if not isinstance(name, str) or not NAME.match(name) or any(c.name == name for c in out):
            raise ValueError(f"{where}.name: {name!r}; expected a new name of letters, digits and _ . + -")
        for axis in ("x", "y"):
            if spec[axis] not in known_metrics():
                raise ValueError(f"{where}.{axis}: {spec[axis]!r} is not one of {list(known_metrics())}")
        fams = _names(spec["families"], f"{where}.families", sorted(families))
        ctrls = _names(spec.get("controllers", list(controllers)), f"{where}.controllers", controllers)
        webster = spec.get("webster")
        if webster is not None:
            if (spec["x"], spec["y"]) != ("throughput_veh_per_min", "delay_s_per_veh"):
                raise ValueError(f"{where}.webster: Webster's delay is drawn on x: throughput_veh_per_min, "
                                 f"y: delay_s_per_veh, not {spec['x']}, {spec['y']}")
            webster = _names([webster], f"{where}.webster", sorted(families))[0]
            if any(sc.config.scheduler.kind != "fixed_time" for sc in scenarios if sc.family == webster):
                raise ValueError(f"{where}.webster: family {webster!r} is not a fixed-time light's "
                                 "(scheduler.kind: fixed_time)")
        out.append(Curve(name, spec["x"], spec["y"], fams, ctrls, webster))
    return tuple(out)


def _base_config(base: Any, folder: Path, overrides: Any) -> CAVConfig:
    """The defaults, then each base file's keys in turn, then ``overrides``."""
    import yaml

    files = [] if base is None else [base] if isinstance(base, str) else base
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise ValueError(f"base: expected a YAML file name or a list of them, got {base!r}")
    cfg = CAVConfig()
    for k, name in enumerate(files):
        path = folder / name
        where = "base" if isinstance(base, str) else f"base[{k}]"
        try:
            CAVConfig.from_yaml(path)  # the file alone is a valid config (errors name the file and field)
            changes = yaml.load(path.read_bytes(), Loader=_yaml_loader()) or {}
            cfg = cfg.replace(**changes)
        except OSError as exc:
            raise ValueError(f"{where}: {path}: {exc.strerror}; expected a config YAML file") from None
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    if overrides is not None:
        if not isinstance(overrides, Mapping):
            raise ValueError(f"overrides: expected a mapping of config keys, got {type(overrides).__name__}")
        try:
            cfg = cfg.replace(**overrides)
        except ValueError as exc:
            raise ValueError(f"overrides: {exc}") from None
    return cfg


def _changes(spec: Mapping, where: str) -> dict:
    """The config changes of one scenario spec (its ``fault`` folded into ``faults``)."""
    changes = spec.get("overrides") or {}
    if not isinstance(changes, Mapping):
        raise ValueError(f"{where}.overrides: expected a mapping of config keys, got {type(changes).__name__}")
    changes = json.loads(json.dumps(changes))
    if "fault" in spec:
        if "faults" in changes:
            raise ValueError(f"{where}.fault: give the faults either as fault or as overrides.faults, not both")
        fault = spec["fault"]
        if fault is None or fault == "none":
            changes["faults"] = []
        elif isinstance(fault, Mapping):
            changes["faults"] = [dict(fault)]
        elif isinstance(fault, list) and all(isinstance(f, Mapping) for f in fault):
            changes["faults"] = [dict(f) for f in fault]
        else:
            raise ValueError(f"{where}.fault: expected a fault entry (vehicle, onset, kind, magnitude, duration), "
                             f"a list of them or none, got {fault!r}")
    return changes


def _set(changes: dict, parameter: str, value: Any, where: str) -> dict:
    """``changes`` with the dotted ``parameter`` set to ``value`` (``fault.F``: field F of the one fault)."""
    out = json.loads(json.dumps(changes))
    parts = parameter.split(".")
    if parts[0] == "fault":
        faults = out.get("faults")
        if len(parts) != 2 or not isinstance(faults, list) or len(faults) != 1:
            raise ValueError(f"{where}.vary.parameter: {parameter!r} needs exactly one fault in the scenario and "
                             "the form fault.<field>")
        faults[0][parts[1]] = value
        return out
    if not all(parts):
        raise ValueError(f"{where}.vary.parameter: {parameter!r} is not a dotted config field such as demand.rate")
    node = out
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"{where}.vary.parameter: {parameter!r}: {part} is not a group of the config")
        node = child
    node[parts[-1]] = value
    return out


def _scenarios(spec: Any, where: str, base: CAVConfig, controllers: tuple[str, ...], baseline: str,
               plant: str = "kernel", named: bool = False) -> list[Scenario]:
    """The scenario(s) of one entry of ``scenarios`` (a family gives one per value) on ``plant``, named
    ``<name>@<plant>`` when ``named`` (a plant other than the eval's first)."""
    if not isinstance(spec, Mapping):
        raise ValueError(f"{where}: expected a mapping with keys {list(SCENARIO_KEYS)}, got {type(spec).__name__}")
    unknown = sorted(set(spec) - set(SCENARIO_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(SCENARIO_KEYS)}")
    name = spec.get("name")
    if not isinstance(name, str) or not NAME.match(name):
        raise ValueError(f"{where}.name: {name!r}; expected a name of letters, digits and _ . + -")
    if named:
        name = f"{name}@{plant}"
    changes = _changes(spec, where)
    subset = _names(spec["controllers"], f"{where}.controllers", controllers) if "controllers" in spec else ()
    if plant == "sumo":  # SUMO's own drivers: no set-point controller acts
        if baseline != "nominal":
            raise ValueError(f"baseline: {baseline!r}; an eval on the sumo plant needs the baseline 'nominal' "
                             "(a SUMO scenario runs that row only)")
        subset = ("nominal",)
    if subset and baseline not in subset:
        raise ValueError(f"{where}.controllers: {list(subset)} leaves out the baseline {baseline!r}; the paired "
                         "differences need it")
    if "vary" not in spec:
        points = [(name, changes, None, None)]
        family = parameter = None
    else:
        vary = spec["vary"]
        if not isinstance(vary, Mapping) or set(vary) != set(VARY_KEYS):
            raise ValueError(f"{where}.vary: expected a mapping with exactly the keys {list(VARY_KEYS)}, got {vary!r}")
        parameter, values = vary["parameter"], vary["values"]
        if not isinstance(parameter, str) or not parameter:
            raise ValueError(f"{where}.vary.parameter: {parameter!r}; expected a dotted config field")
        if not isinstance(values, list) or len(values) < 2 or len({json.dumps(v) for v in values}) != len(values):
            raise ValueError(f"{where}.vary.values: expected a list of at least two distinct values, got {values!r}")
        family = name
        points = [(f"{name}[{parameter}={v}]", _set(changes, parameter, v, where), parameter, v) for v in values]
    out = []
    for label, ch, par, value in points:
        at = f" ({par} = {value!r})" if par else ""
        try:
            cfg = base.replace(**ch)
        except ValueError as exc:
            raise ValueError(f"{where}{at}: {exc}") from None
        if plant == "sumo" and (cfg.faults or cfg.demand.mode != "poisson"):
            raise ValueError(f"{where}{at}: the sumo plant runs fault-free Poisson demand only (SUMO models "
                             f"neither the faults nor batch vehicles standing on the approaches); this scenario has "
                             f"{len(cfg.faults)} fault(s) and demand.mode {cfg.demand.mode!r}")
        out.append(Scenario(label, cfg, json.dumps(ch, sort_keys=True), family, par, value, subset,
                            plant))
    return out


# ---------------------------------------------------------------------- statistics and tables
def _metric(m: dict, name: str) -> float:
    value = DERIVED[name](m) if name in DERIVED else m.get(name)
    return math.nan if value is None else float(value)


def _finite_or_nan(values: Sequence[float]) -> np.ndarray:
    """``values`` as floats, +-inf made NaN (not counted)."""
    x = np.asarray(values, dtype=float)
    return np.where(np.isfinite(x), x, np.nan)


def _ci(values: Sequence[float], confidence: float) -> tuple[float, float, float, int]:
    """(mean, lo, hi, n) over the finite values (NaN and n = 0 when there are none)."""
    x = _finite_or_nan(values)
    x = x[~np.isnan(x)]
    return (*bootstrap_mean_ci(x, confidence=confidence), int(x.size))


def _paired_ci(a: Sequence[float], b: Sequence[float], confidence: float) -> tuple[float, float, float, int]:
    """(mean, lo, hi, n) of a - b over the seeds where both are finite."""
    xa, xb = _finite_or_nan(a), _finite_or_nan(b)
    common = int(np.sum(~np.isnan(xa) & ~np.isnan(xb)))
    return (*paired_difference_ci(xa, xb, confidence=confidence), common)


def summary_rows(ecfg: EvalConfig, results: Sequence[dict]) -> list[dict]:
    """One row per scenario and controller (module docstring), ``results`` in :meth:`EvalConfig.cells` order."""
    rows, n, k = [], ecfg.seeds, 0
    for sc in ecfg.scenarios:
        names = ecfg.controllers_of(sc)
        hit = np.array([[r["collisions"] > 0 for r in results[k + n * c:k + n * (c + 1)]] for c in range(len(names))])
        unavoidable = int(hit.all(axis=0).sum()) if ORACLE in names else ""
        for ctrl in names:
            runs = results[k:k + n]
            k += n
            hits = sum(int(r["collisions"] > 0) for r in runs)
            lo, hi = wilson_interval(hits, n, ecfg.confidence)
            row = {"scenario": sc.name, "plant": sc.plant, "family": sc.family or "", "parameter": sc.parameter or "",
                   "value": "" if sc.value is None else sc.value, "controller": ctrl, "episodes": n,
                   "episodes_with_collision": hits, "collision_rate": hits / n, "collision_rate_lo": lo,
                   "collision_rate_hi": hi, "unavoidable": unavoidable}
            for name in ecfg.row_metrics:
                mean, mlo, mhi, count = _ci([_metric(r, name) for r in runs], ecfg.confidence)
                row.update({name: mean, f"{name}_lo": mlo, f"{name}_hi": mhi, f"{name}_n": count})
            rows.append(row)
    return rows


def paired_rows(ecfg: EvalConfig, results: Sequence[dict]) -> list[dict]:
    """Per scenario and controller other than the baseline: mean paired differences controller -
    baseline over the common seeds, with bootstrap intervals (module docstring)."""
    n = ecfg.seeds
    index = {(sc.name, ctrl): k * n for k, (sc, ctrl) in
             enumerate((sc, ctrl) for sc in ecfg.scenarios for ctrl in ecfg.controllers_of(sc))}
    rows = []
    for sc in ecfg.scenarios:
        base = results[index[sc.name, ecfg.baseline]:][:n]
        for ctrl in ecfg.controllers_of(sc):
            if ctrl == ecfg.baseline:
                continue
            runs = results[index[sc.name, ctrl]:][:n]
            row = {"scenario": sc.name, "plant": sc.plant, "family": sc.family or "", "parameter": sc.parameter or "",
                   "value": "" if sc.value is None else sc.value, "controller": ctrl, "baseline": ecfg.baseline,
                   "pairs": n}
            for name in ("collision_rate", *ecfg.metrics):
                if name == "collision_rate":
                    a, b = ([float(r["collisions"] > 0) for r in rs] for rs in (runs, base))
                else:
                    a, b = ([_metric(r, name) for r in rs] for rs in (runs, base))
                mean, lo, hi, count = _paired_ci(a, b, ecfg.confidence)
                row.update({f"{name}_diff": mean, f"{name}_diff_lo": lo, f"{name}_diff_hi": hi,
                            f"{name}_diff_n": count})
            rows.append(row)
    return rows


def format_interval(mean: float, lo: float, hi: float) -> str:
    """``"mean [lo, hi]"`` with 3 significant digits (``—`` for NaN; the mean alone for a point
    interval).  Not :func:`cavftc.eval.statistics.format_ci`, whose fixed decimal places do not fit
    columns from 1e-5 m to 1e3 (J)."""
    def g(v: float) -> str:
        return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3g}"
    return g(mean) if math.isnan(mean) or (lo == mean == hi) else f"{g(mean)} [{g(lo)}, {g(hi)}]"


SATURATED_SHORTFALL = 0.05  # a demand point is saturated when its throughput is this share below the offered demand


def capacity_rows(ecfg: EvalConfig, rows: Sequence[Mapping]) -> list[dict]:
    """The estimated capacity of each family, plant and controller (module docstring, ``capacity.md``) from the
    :func:`summary_rows` ``rows`` (or the same read back from ``summary.csv``); empty when no scenario varies a
    Poisson ``demand.rate`` or throughput is not among the metrics."""
    metric = "throughput_veh_per_min"
    offered = {sc.name: sc.config.demand.rate * len(APPROACHES) * 60.0 for sc in ecfg.scenarios
               if sc.parameter == "demand.rate" and sc.config.demand.mode == "poisson"}
    groups: dict[tuple, list[tuple[float, Mapping]]] = {}
    for r in rows:
        if r["scenario"] in offered and metric in r:
            groups.setdefault((r["family"], r["plant"], r["controller"]), []).append((offered[r["scenario"]], r))
    out = []
    for (family, plant, ctrl), points in groups.items():
        saturated = [(q, r) for q, r in points if float(r[metric]) < (1.0 - SATURATED_SHORTFALL) * q]
        q, best = max(saturated or points, key=lambda p: float(p[1][metric]))
        out.append({"family": family, "plant": plant, "controller": ctrl, "reached": bool(saturated),
                    "capacity_veh_per_min": float(best[metric]), "capacity_lo": float(best[f"{metric}_lo"]),
                    "capacity_hi": float(best[f"{metric}_hi"]), "at_demand_rate": float(best["value"]),
                    "offered_veh_per_min": q, "saturated_points": len(saturated), "points": len(points)})
    return out


def capacity_markdown(rows: Sequence[Mapping]) -> str:
    """The Markdown table of :func:`capacity_rows`."""
    header = ["family", "plant", "controller", "capacity [veh/min]", "at demand.rate [veh/s per approach]",
              "offered [veh/min]", "saturated points"]
    body = [[r["family"], r["plant"], r["controller"],
             format_interval(r["capacity_veh_per_min"], r["capacity_lo"], r["capacity_hi"])
             + ("" if r["reached"] else " (not reached: a lower bound)"),
             f"{r['at_demand_rate']:g}", f"{r['offered_veh_per_min']:.3g}", f"{r['saturated_points']} of {r['points']}"]
            for r in rows]
    return markdown_table(header, body)


def summary_markdown(ecfg: EvalConfig, rows: list[dict]) -> str:
    """The Markdown table of :func:`summary_rows`."""
    header = ["scenario", "controller", "n", "collision rate"] + [LABELS.get(m, m) for m in ecfg.metrics]
    body = []
    for r in rows:
        rate = (f"{r['episodes_with_collision']}/{r['episodes']} = {r['collision_rate']:.3g} "
                f"[{r['collision_rate_lo']:.3g}, {r['collision_rate_hi']:.3g}]")
        if r["unavoidable"] != "":
            rate += f"; unavoidable {r['unavoidable']}/{r['episodes']}"
        body.append([r["scenario"], r["controller"], str(r["episodes"]), rate]
                    + [format_interval(r[m], r[f"{m}_lo"], r[f"{m}_hi"]) for m in ecfg.metrics])
    return markdown_table(header, body)


def paired_markdown(ecfg: EvalConfig, rows: list[dict]) -> str:
    """The Markdown table of :func:`paired_rows`."""
    names = ("collision_rate", *ecfg.metrics)
    header = ["scenario", "controller", "pairs"] + [f"Δ {LABELS.get(m, m)}" for m in names]
    body = [[r["scenario"], f"{r['controller']} − {r['baseline']}", str(r["pairs"])]
            + [format_interval(r[f"{m}_diff"], r[f"{m}_diff_lo"], r[f"{m}_diff_hi"]) for m in names] for r in rows]
    return markdown_table(header, body)


# ---------------------------------------------------------------------- plots
def _panels(ecfg: EvalConfig) -> list[str]:
    return ["collision_rate", *ecfg.metrics]


def _grid(count: int, plt, width: float):
    cols = min(3, count)
    rows = math.ceil(count / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    return fig, axes.flat


def _err(row: dict, name: str) -> tuple[float, float, float]:
    mean, lo, hi = row[name], row[f"{name}_lo"], row[f"{name}_hi"]
    if not all(math.isfinite(v) for v in (mean, lo, hi)):
        return mean, 0.0, 0.0
    return mean, max(mean - lo, 0.0), max(hi - mean, 0.0)


def plot_bars(ecfg: EvalConfig, rows: list[dict], path: Path) -> None:
    """Collision rate and every metric: bars per controller, grouped by scenario, with intervals."""
    plt = pyplot()
    names = [sc.name for sc in ecfg.scenarios]
    panels = _panels(ecfg)
    fig, axes = _grid(len(panels), plt, max(4.5, 0.5 * len(names) * len(ecfg.controllers) / 2))
    width = 0.8 / len(ecfg.controllers)
    x = np.arange(len(names))
    by = {(r["scenario"], r["controller"]): r for r in rows}
    for ax, name in zip(axes, panels, strict=False):
        for c, ctrl in enumerate(ecfg.controllers):
            vals = [_err(by[s, ctrl], name) if (s, ctrl) in by else (np.nan, 0.0, 0.0) for s in names]
            ax.bar(x + (c - (len(ecfg.controllers) - 1) / 2) * width, [v[0] for v in vals], width,
                   yerr=np.array([[v[1] for v in vals], [v[2] for v in vals]]), capsize=2, label=ctrl)
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=7)
        ax.set_title(LABELS.get(name, name), fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{ecfg.description or 'cavftc eval'}: mean of {ecfg.seeds} seeds, "
                 f"{ecfg.confidence:.0%} intervals (Wilson for rates, bootstrap for means)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_family(ecfg: EvalConfig, rows: list[dict], family: str, path: Path) -> None:
    """Collision rate and every metric against the family's varied parameter, a line per controller."""
    plt = pyplot()
    members = [sc for sc in ecfg.scenarios if sc.family == family]
    numeric = all(isinstance(sc.value, (int, float)) and not isinstance(sc.value, bool) for sc in members)
    x = np.array([sc.value for sc in members], dtype=float) if numeric else np.arange(len(members))
    panels = _panels(ecfg)
    fig, axes = _grid(len(panels), plt, 4.5)
    by = {(r["scenario"], r["controller"]): r for r in rows}
    for ax, name in zip(axes, panels, strict=False):
        for ctrl in ecfg.controllers:
            if any((sc.name, ctrl) not in by for sc in members):
                continue  # not run on this family
            rs = [by[sc.name, ctrl] for sc in members]
            line, = ax.plot(x, [r[name] for r in rs], marker="o", label=ctrl)
            ax.fill_between(x, [r[f"{name}_lo"] for r in rs], [r[f"{name}_hi"] for r in rs], alpha=0.15,
                            color=line.get_color())
        if not numeric:
            ax.set_xticks(x, [str(sc.value) for sc in members])
        ax.set_xlabel(members[0].parameter, fontsize=8)
        ax.set_title(LABELS.get(name, name), fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{family}: against {members[0].parameter} (mean of {ecfg.seeds} seeds, "
                 f"{ecfg.confidence:.0%} intervals)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_curve(ecfg: EvalConfig, rows: list[dict], curve: Curve, path: Path) -> None:
    """Mean ``curve.y`` against mean ``curve.x`` along each family, one line per family and
    controller, with both intervals as error bars and each point labelled with its value."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    by = {(r["scenario"], r["controller"]): r for r in rows}
    for family in curve.families:
        members = [sc for sc in ecfg.scenarios if sc.family == family]
        for ctrl in curve.controllers:
            if any((sc.name, ctrl) not in by for sc in members):
                continue  # not run on this family
            rs = [by[sc.name, ctrl] for sc in members]
            xs, ys = [_err(r, curve.x) for r in rs], [_err(r, curve.y) for r in rs]
            ax.errorbar([v[0] for v in xs], [v[0] for v in ys], xerr=np.array([[v[1] for v in xs], [v[2] for v in xs]]),
                        yerr=np.array([[v[1] for v in ys], [v[2] for v in ys]]), marker="o", capsize=2,
                        label=family if len(curve.controllers) == 1 else f"{family}, {ctrl}")
            for sc, x, y in zip(members, xs, ys, strict=True):
                ax.annotate(f"{sc.value}", (x[0], y[0]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if curve.webster is not None:
        members = [sc for sc in ecfg.scenarios if sc.family == curve.webster]
        inter = Intersection(members[0].config.intersection)
        flow = [4.0 * approach_flow(sc.config) * 60.0 for sc in members]
        delay = [webster_delay(sc.config, inter) for sc in members]
        ax.plot(flow, delay, "k--", label=f"Webster's formula ({curve.webster}'s plans, "
                f"s = {members[0].config.scheduler.saturation_flow:g} veh/s)")
    ax.set_xlabel(LABELS.get(curve.x, curve.x))
    ax.set_ylabel(LABELS.get(curve.y, curve.y))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    controllers = ", ".join(curve.controllers)
    parameters = ", ".join(dict.fromkeys(sc.parameter for sc in ecfg.scenarios if sc.family in curve.families))
    ax.set_title(f"{curve.name}: {controllers}; points labelled by {parameters} (mean of {ecfg.seeds} seeds, "
                 f"{ecfg.confidence:.0%} intervals)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------- the command
def run_eval(ecfg: EvalConfig | str | os.PathLike, out_dir: str | os.PathLike, workers: int = 2,
             backend: str = "local", address: str | None = None) -> dict:
    """Run (or resume) the sweep of ``ecfg``; write the tables, plots and ``eval_config.json``.

    :param ecfg: an :class:`EvalConfig` or the path of its YAML file.
    :param out_dir: output folder; cells already in ``out_dir/cells`` are reused.
    :param workers: worker processes (``local``) or CPUs of a local Ray (``ray``).
    :param backend: ``"local"`` or ``"ray"`` (:mod:`cavftc.eval.sweep_engine`).
    :param address: a Ray cluster to run on (``ray`` only).
    :returns: ``{"rows", "paired", "cells", "seconds"}``.
    """
    if not isinstance(ecfg, EvalConfig):
        ecfg = EvalConfig.from_yaml(ecfg)
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not one of {list(BACKENDS)}")
    if "highway" in ecfg.plants:  # fail before any cell runs
        from cavenv.highway_bridge import require_highway_env

        require_highway_env()
    if "sumo" in ecfg.plants:
        require_sumo()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells = ecfg.cells()
    write_json(out / "eval_config.json", {
        "source": ecfg.source, "base": ecfg.base.to_dict(), "controllers": list(ecfg.controllers),
        "seeds": ecfg.episode_seeds, "root_seed": ecfg.root_seed, "metrics": list(ecfg.metrics),
        "scenarios": [{"name": sc.name, "family": sc.family, "parameter": sc.parameter, "value": sc.value,
                       "plant": sc.plant, "overrides": json.loads(sc.overrides),
                       "config_hash": sc.config.config_hash()}
                      for sc in ecfg.scenarios]})
    results = run_cells(cells, out, workers=workers, desc="cavftc eval", backend=backend, address=address)
    rows, paired = summary_rows(ecfg, results), paired_rows(ecfg, results)
    title = f"# {ecfg.description or 'cavftc eval'}\n\n"
    table = summary_markdown(ecfg, rows)
    pairs = paired_markdown(ecfg, paired)
    origin = f"root seed {ecfg.root_seed}" if ecfg.root_seed is not None else f"seeds {list(ecfg.seed_list)}"
    note = (f"{len(ecfg.scenarios)} scenarios x up to {len(ecfg.controllers)} controllers x {ecfg.seeds} seeds "
            f"({origin}) = {len(cells)} episodes; {ecfg.confidence:.0%} intervals: Wilson for the "
            "collision rate, bootstrap (BCa) for means over the episodes where the metric is finite.")
    write_text(out / "summary.md", f"{title}{note}\n\n{table}\n")
    write_text(out / "paired.md", f"{title}Paired differences against {ecfg.baseline} on common seeds.\n\n{pairs}\n")
    write_text(out / "summary.csv", csv_text(rows))
    write_text(out / "paired.csv", csv_text(paired))
    capacity = capacity_rows(ecfg, rows)
    if capacity:
        write_text(out / "capacity.md", f"{title}Estimated capacity: the largest mean throughput among the points "
                   f"whose throughput is more than {SATURATED_SHORTFALL:.0%} below the offered demand.\n\n"
                   f"{capacity_markdown(capacity)}\n")
        write_text(out / "capacity.csv", csv_text(capacity))
    plot_bars(ecfg, rows, out / "bars.png")
    families = dict.fromkeys(sc.family for sc in ecfg.scenarios if sc.family)
    for family in families:
        plot_family(ecfg, rows, family, out / f"family_{family}.png")
    for curve in ecfg.curves:
        plot_curve(ecfg, rows, curve, out / f"curve_{curve.name}.png")
    seconds = time.perf_counter() - t0
    print(f"{table}\n\n{pairs}\n")
    print(f"{note}\nwrote {out}/summary.md, summary.csv, paired.md, paired.csv, "
          + ("capacity.md, capacity.csv, " if capacity else "") + "bars.png"
          + "".join(f", family_{f}.png" for f in families) + "".join(f", curve_{c.name}.png" for c in ecfg.curves)
          + f", episodes.parquet ({seconds:.1f} s)")
    return {"rows": rows, "paired": paired, "cells": cells, "seconds": seconds}
