"""``cavftc safety``: is the collaborative FTC safe on fresh random draws, and never worse than no FTC?

Draw ``i`` (``i = 0 .. draws - 1``) is sampled from its own generator,
``np.random.default_rng([root_seed, i])``, so it does not depend on how many draws are run.
The default root seed, :data:`ROOT_SEED` = 4242, was fixed before any tuning of the controller
or of this distribution; :data:`HELD_OUT_ROOT_SEED` = 20261218 was chosen before the physical
limits and the FTC's scope were built and before any draw of the present distribution was run,
for a second sweep nobody tuned on.  The distribution of one draw (every quantity independent):

===============  ==========================================================  ===================
quantity         value                                                       probability / law
===============  ==========================================================  ===================
plant            ``paper``: ``configs/paper.yaml`` without its fault (the     1/2
                 default loop k_p = 1 1/s^2, k_d = 2 1/s)
                 ``reproduce``: ``configs/reproduce.yaml`` without its        1/2
                 fault (k_p = 0.25 1/s^2, k_d = 1 1/s)
demand           ``batch``: N vehicles at t = 0 (``n_min = n_max = N``)       1/2
                 ``poisson``: ``{mode: poisson, rate, n_max: 256}``           1/2
N                vehicles of a batch (batch only)                             U{10, ..., 40}
rate             per approach [veh/s] (poisson only), up to the FCFS          U(0.05, 0.3)
                 reservation's capacity
horizon          batch 100 s, poisson 300 s
channel          ``ideal``: every message at once, no noise, threshold        1/2
                 0.1 m/s^2 (the defaults)
                 ``lossy``: ``{drop_model: bernoulli, drop_rate, delay,       1/2
                 beacon_period: 0.1}``, noise ``{process_accel: 0.02,
                 position: 0.01, speed: 0.01}``, ``diagnosis.threshold``
                 0.2 m/s^2 (as ``configs/uncertainty.yaml``)
drop_rate        (lossy only)                                                 U(0, 0.3)
delay [s]        (lossy only)                                                 {0, 0.02, 0.05, 0.1},
                                                                              1/4 each
fault kind       ``none`` (fault-free: false alarms)                          0.10
                 ``bias``, ``ramp``, ``loss_of_effectiveness``                0.20 each
                 ``stop`` (reported separately)                               0.15
                 ``sensor_bias`` (reported separately)                        0.15
vehicle          uniform over the vehicles that enter the scenario (built by  uniform
                 :func:`cavenv.schedule.build_scenario` from the scenario
                 seed, as :func:`cavenv.rollout` builds it)
onset [s]        the vehicle's entry time + U(2, 15) (batch: the vehicles     U(2, 15) after entry
                 are on the road at t = 0, unless their lane is full)
magnitude        bias, ramp [m/s^2]: U(-2, 1), redrawn while |m| < 0.05       U(-2, 1)
                 loss_of_effectiveness (lost share): U(0.2, 1.0)              U(0.2, 1.0)
                 sensor_bias [m]: U(-5, 5), redrawn while |m| < 0.5           U(-5, 5)
                 stop: none
ramp duration    time to full magnitude [s] (ramp only)                       U(1, 10)
scenario seed    integer in [0, 2^31) from the same generator                 uniform
===============  ==========================================================  ===================

Each draw runs three controllers, ``nominal`` (no FTC), ``ftc`` (the constraint-aware
:class:`~cavftc.controllers.collaborative_ftc.CollaborativeFTC`) and ``oracle_brake`` (the bound of
unavoidable collisions, :mod:`cavftc.controllers.oracle_brake`), on the same config and seed: cells of
:mod:`cavftc.eval.sweep_engine` (which stores, resumes and parallelises them; per-cell metrics there:
every metric of :func:`cavenv.summarize`, ``false_alarms``, ``detected``, ``detection_delay_s``,
``speeding_healthy_s``).  All on the limited plant (:mod:`cavenv.vehicle_limits`).

Tables (``summary.md``, ``summary.csv``; one row per draw in ``draws.csv``) for the groups
``ideal, no stop`` and ``lossy, no stop`` (fault kinds none, bias, ramp, loss_of_effectiveness),
``stop, ideal``, ``stop, lossy``, ``sensor bias`` (both channels), ``fault-free`` (kind none, both
channels: these draws are also in the first two groups), and, over the kinds of the first two
groups, ``batch N >= 25`` and ``poisson >= 0.2 veh/s`` (the dense end of the distribution).  Per
group: the draws n; runs where the FTC collides and nominal does not (count, rate, 95 % Wilson
interval); the collision rate of each controller (Wilson), the oracle's, and the draws on which
all three collide (unavoidable, an upper bound of what physics makes unavoidable; the oracle alone
is no bound, :mod:`cavftc.controllers.oracle_brake`); the
paired difference FTC - nominal of the collision rate (95 % BCa bootstrap over draws); the
vehicle-seconds at the speed governor of nominal and FTC (mean with bootstrap interval) and the
runs with any speeding above M + tolerance (0 by construction); runs with a false alarm for each
controller (Wilson); and the draws whose fault was declared in the FTC run (Wilson; a
``sensor_bias`` is not observable by the estimators, :mod:`cavenv.adaptive_observer`; the FTC
finds it in the messages instead, :mod:`cavftc.controllers.position_jump`, which this column does
not count).
``safety.png``: the collision rates with their intervals per group and controller.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import cache
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cavenv.atomic_io import write_text
from cavenv.config import CAVConfig
from cavenv.geometry import Intersection
from cavenv.reporting import csv_text, pyplot
from cavenv.schedule import build_scenario
from cavftc.presets import preset_path

from .run_example import rows_table
from .statistics import bootstrap_mean_ci, wilson_interval
from .sweep_engine import Cell, run_cells

ROOT_SEED = 4242  # fixed before any tuning
HELD_OUT_ROOT_SEED = 20261218  # chosen before the present distribution was ever run (module docstring)
PLANTS = {"paper": preset_path("paper.yaml"), "reproduce": preset_path("reproduce.yaml")}
HORIZON = 100.0  # [s], batch demand
POISSON_HORIZON = 300.0  # [s]
HOLD_ROOM = 10_000.0  # [m] max_delta_r: more than M * POISSON_HORIZON (4.0 km) plus the loop's lead
N_MAX_POISSON = 256
BATCH_RANGE = (10, 40)  # vehicles of a batch, both included
RATE_RANGE = (0.05, 0.3)  # [veh/s per approach]
DROP_RANGE = (0.0, 0.3)
DELAYS = (0.0, 0.02, 0.05, 0.1)  # [s]
LOSSY = {"channel": {"drop_model": "bernoulli", "beacon_period": 0.1},
         "noise": {"process_accel": 0.02, "position": 0.01, "speed": 0.01}, "diagnosis": {"threshold": 0.2}}
KINDS = ("none", "bias", "ramp", "loss_of_effectiveness", "stop", "sensor_bias")
KIND_PROBS = (0.1, 0.2, 0.2, 0.2, 0.15, 0.15)
ONSET_RANGE = (2.0, 15.0)  # [s] after the faulty vehicle enters
MAGNITUDE_RANGE = (-2.0, 1.0)  # [m/s^2], bias and ramp
MIN_MAGNITUDE = 0.05  # [m/s^2]: smaller is not a fault, redrawn
LOE_RANGE = (0.2, 1.0)  # lost share
SENSOR_RANGE = (-5.0, 5.0)  # [m]
MIN_SENSOR = 0.5  # [m]: smaller is redrawn
RAMP_RANGE = (1.0, 10.0)  # [s]
CONTROLLERS = ("nominal", "ftc", "oracle_brake")
ACTUATOR = ("none", "bias", "ramp", "loss_of_effectiveness")  # the kinds of the "no stop" groups
GROUPS: dict[str, Callable[[dict], bool]] = {
    "ideal, no stop": lambda d: d["channel"] == "ideal" and d["kind"] in ACTUATOR,
    "lossy, no stop": lambda d: d["channel"] == "lossy" and d["kind"] in ACTUATOR,
    "stop, ideal": lambda d: d["channel"] == "ideal" and d["kind"] == "stop",
    "stop, lossy": lambda d: d["channel"] == "lossy" and d["kind"] == "stop",
    "sensor bias": lambda d: d["kind"] == "sensor_bias",
    "fault-free": lambda d: d["kind"] == "none",
    "batch N >= 25": lambda d: d["kind"] in ACTUATOR and d["demand"] == "batch" and d["vehicles"] >= 25,
    "poisson >= 0.2 veh/s": lambda d: d["kind"] in ACTUATOR and d["demand"] == "poisson" and d["rate"] >= 0.2,
}


@cache
def _preset(plant: str) -> CAVConfig:
    """The plant's preset without its fault, over :data:`HORIZON`, with room to hold a car behind a
    wreck to the end of the longest horizon (``max_delta_r`` :data:`HOLD_ROOM`: r* runs on at up to M
    while the car stands, so the set-point must move back by M t; the oracle needs it, the FTC keeps
    its own bound on Delta r, ``CollaborativeFTC.bound``)."""
    return CAVConfig.from_yaml(PLANTS[plant]).replace(faults=[], horizon=HORIZON, max_delta_r=HOLD_ROOM)


@dataclass(frozen=True)
class Draw:
    """One draw of the module docstring's distribution (NaN, or -1 for ``vehicle``, where a
    quantity does not apply).

    ``rate`` [veh/s per approach], ``batch`` the vehicles of a batch (0 for poisson), ``delay``
    [s], ``onset`` [s], ``magnitude`` [m/s^2, the lost share, or m for a sensor bias],
    ``duration`` [s] of a ramp; ``vehicles``: how many vehicles the scenario has.
    """

    index: int
    plant: str
    demand: str
    rate: float
    batch: int
    channel: str
    drop_rate: float
    delay: float
    kind: str
    vehicle: int
    onset: float
    magnitude: float
    duration: float
    seed: int
    vehicles: int

    def config(self, with_fault: bool = True) -> CAVConfig:
        """The draw's config (``with_fault=False``: without the fault)."""
        changes: dict = {}
        if self.demand == "poisson":
            changes["demand"] = {"mode": "poisson", "rate": self.rate, "n_max": N_MAX_POISSON}
            changes["horizon"] = POISSON_HORIZON
        else:
            changes["demand"] = {"n_min": self.batch, "n_max": self.batch}
        if self.channel == "lossy":
            changes.update(LOSSY, channel={**LOSSY["channel"], "drop_rate": self.drop_rate, "delay": self.delay})
        if with_fault and self.kind != "none":
            fault = {"vehicle": self.vehicle, "onset": self.onset, "kind": self.kind}
            fault["magnitude"] = 0.0 if self.kind == "stop" else self.magnitude
            if self.kind == "ramp":
                fault["duration"] = self.duration
            changes["faults"] = [fault]
        return _preset(self.plant).replace(**changes)


def sample_draw(root_seed: int, index: int) -> Draw:
    """Draw ``index`` of the sweep with root seed ``root_seed`` (module docstring).

    Every random quantity is taken from ``np.random.default_rng([root_seed, index])`` in a fixed
    order whatever the branch (the magnitude, redrawn while too small, last), so a quantity
    means the same across draws.
    """
    rng = np.random.default_rng([root_seed, index])
    plant = "paper" if rng.random() < 0.5 else "reproduce"
    poisson = rng.random() < 0.5
    rate = float(rng.uniform(*RATE_RANGE))
    batch = int(rng.integers(BATCH_RANGE[0], BATCH_RANGE[1] + 1))
    lossy = rng.random() < 0.5
    drop_rate = float(rng.uniform(*DROP_RANGE))
    delay = DELAYS[int(rng.integers(len(DELAYS)))]
    kind = KINDS[int(rng.choice(len(KINDS), p=KIND_PROBS))]
    u_vehicle = float(rng.random())
    onset_after_entry = float(rng.uniform(*ONSET_RANGE))
    duration = float(rng.uniform(*RAMP_RANGE))
    seed = int(rng.integers(0, 2 ** 31))
    magnitude = math.nan
    if kind in ("bias", "ramp"):
        magnitude = float(rng.uniform(*MAGNITUDE_RANGE))
        while abs(magnitude) < MIN_MAGNITUDE:
            magnitude = float(rng.uniform(*MAGNITUDE_RANGE))
    elif kind == "loss_of_effectiveness":
        magnitude = float(rng.uniform(*LOE_RANGE))
    elif kind == "sensor_bias":
        magnitude = float(rng.uniform(*SENSOR_RANGE))
        while abs(magnitude) < MIN_SENSOR:
            magnitude = float(rng.uniform(*SENSOR_RANGE))
    draw = Draw(index=index, plant=plant, demand="poisson" if poisson else "batch",
                rate=rate if poisson else math.nan, batch=0 if poisson else batch,
                channel="lossy" if lossy else "ideal",
                drop_rate=drop_rate if lossy else math.nan, delay=delay if lossy else math.nan, kind=kind,
                vehicle=-1, onset=math.nan, magnitude=magnitude, duration=duration if kind == "ramp" else math.nan,
                seed=seed, vehicles=0)
    cfg = draw.config(with_fault=False)
    sc = build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(seed))
    entered = np.flatnonzero(sc.present)
    changes = {"vehicles": len(entered)}
    if kind != "none":
        vehicle = int(entered[int(u_vehicle * len(entered))])
        changes.update(vehicle=vehicle, onset=float(sc.start_step[vehicle] * cfg.dt + onset_after_entry))
    return replace(draw, **changes)


def draw_record(draw: Draw, results: dict[str, dict]) -> dict:
    """One row of ``draws.csv``: the draw's parameters and every metric of each controller."""
    row = asdict(draw)
    for name in CONTROLLERS:
        row.update({f"{name}_{k}": v for k, v in results[name].items() if k not in ("controller", "seed")})
    return row


def _rate(prefix: str, k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {f"{prefix}_runs": k, f"{prefix}_rate": k / n if n else math.nan, f"{prefix}_lo": lo, f"{prefix}_hi": hi}


def _mean(prefix: str, x: np.ndarray) -> dict:
    mean, lo, hi = bootstrap_mean_ci(x)
    return {f"{prefix}_mean": mean, f"{prefix}_lo": lo, f"{prefix}_hi": hi, f"{prefix}_runs": int(np.sum(x > 0))}


def summarize_group(name: str, records: list[dict]) -> dict:
    """The statistics of the module docstring over the draw records of one group."""
    n = len(records)
    hit = {c: np.array([r[f"{c}_collisions"] > 0 for r in records], dtype=bool) for c in CONTROLLERS}
    nom, ftc = hit["nominal"], hit["ftc"]
    diff = bootstrap_mean_ci(ftc.astype(float) - nom.astype(float))
    row = {"group": name, "draws": n, **_rate("ftc_only_collision", int(np.sum(ftc & ~nom)), n),
           **{k: v for c in CONTROLLERS for k, v in _rate(f"{c}_collision", int(hit[c].sum()), n).items()},
           **_rate("unavoidable", int(np.all([hit[c] for c in CONTROLLERS], axis=0).sum()), n),
           "collision_rate_diff": diff[0], "collision_rate_diff_lo": diff[1], "collision_rate_diff_hi": diff[2]}
    for ctrl in ("nominal", "ftc"):
        for key in ("governor_s", "speeding_s"):
            row.update(_mean(f"{ctrl}_{key}", np.array([r[f"{ctrl}_{key}"] for r in records], dtype=float)))
        row.update(_rate(f"{ctrl}_false_alarm", sum(r[f"{ctrl}_false_alarms"] > 0 for r in records), n))
    faulty = [r for r in records if r["kind"] != "none"]
    row.update(_rate("ftc_detected", sum(bool(r["ftc_detected"]) for r in faulty), len(faulty)))
    row["faulty_draws"] = len(faulty)
    return row


def _fmt_rate(row: dict, prefix: str) -> str:
    if not row["draws"]:
        return "–"
    return f"{row[f'{prefix}_runs']}/{row['draws']} [{row[f'{prefix}_lo']:.3f}, {row[f'{prefix}_hi']:.3f}]"


def _fmt_mean(row: dict, prefix: str) -> str:
    if not row["draws"]:
        return "–"
    return f"{row[f'{prefix}_mean']:.3g} [{row[f'{prefix}_lo']:.3g}, {row[f'{prefix}_hi']:.3g}]"


def markdown_summary(rows: list[dict]) -> str:
    """The summary as a Markdown table (counts / n [95 % interval])."""
    cols = {"group": lambda r: r["group"], "draws": lambda r: str(r["draws"]),
            "FTC collides, nominal not": lambda r: _fmt_rate(r, "ftc_only_collision"),
            "collision rate nominal": lambda r: _fmt_rate(r, "nominal_collision"),
            "collision rate FTC": lambda r: _fmt_rate(r, "ftc_collision"),
            "unavoidable (all three collide)": lambda r: _fmt_rate(r, "unavoidable"),
            "FTC − nominal": lambda r: "–" if not r["draws"] else
            f"{r['collision_rate_diff']:.3f} [{r['collision_rate_diff_lo']:.3f}, {r['collision_rate_diff_hi']:.3f}]",
            "governor nominal [veh·s]": lambda r: _fmt_mean(r, "nominal_governor_s"),
            "governor FTC [veh·s]": lambda r: _fmt_mean(r, "ftc_governor_s"),
            "runs speeding nominal / FTC": lambda r: f"{r['nominal_speeding_s_runs']} / {r['ftc_speeding_s_runs']}",
            "false-alarm runs nominal": lambda r: _fmt_rate(r, "nominal_false_alarm"),
            "false-alarm runs FTC": lambda r: _fmt_rate(r, "ftc_false_alarm"),
            "fault declared (FTC run)": lambda r: "–" if not r["faulty_draws"] else
            f"{r['ftc_detected_runs']}/{r['faulty_draws']} [{r['ftc_detected_lo']:.3f}, {r['ftc_detected_hi']:.3f}]"}
    return rows_table([{k: f(r) for k, f in cols.items()} for r in rows], list(cols))


def run_safety(draws: int = 1000, root_seed: int = ROOT_SEED, out_dir: str | os.PathLike = Path("out/safety"),
               workers: int = 2) -> dict[str, list[dict]]:
    """Run (or resume) the sweep, write the tables and the figure.

    :param draws: number of draws (each runs nominal, FTC and the oracle).
    :param root_seed: root of every draw's generator.
    :param out_dir: output folder; cells already under ``out_dir/cells`` are reused.
    :param workers: processes running the cells.
    :returns: ``{"draws": one record per draw, "summary": one row per group}``.
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws: {draws!r}; expected an integer >= 1")
    if isinstance(root_seed, bool) or not isinstance(root_seed, int) or root_seed < 0:
        raise ValueError(f"root_seed: {root_seed!r}; expected a non-negative integer")
    out_dir = Path(out_dir)
    sample = [sample_draw(root_seed, i) for i in tqdm(range(draws), desc="drawing scenarios", unit="draw",
                                                      leave=False)]
    cells = [Cell(d.config(), name, d.seed) for d in sample for name in CONTROLLERS]
    results = run_cells(cells, out_dir, workers=workers, desc="safety sweep")
    by_draw = [dict(zip(CONTROLLERS, results[k * len(CONTROLLERS):(k + 1) * len(CONTROLLERS)], strict=True))
               for k in range(draws)]
    records = [draw_record(d, r) for d, r in zip(sample, by_draw, strict=True)]
    summary = [summarize_group(name, [r for r in records if member(r)]) for name, member in GROUPS.items()]
    table = markdown_summary(summary)
    write_text(out_dir / "summary.md", f"Safety sweep: {draws} draws, root seed {root_seed}; "
               "counts / n [95 % interval].\n\n" + table + "\n")
    write_text(out_dir / "summary.csv", csv_text(summary))
    write_text(out_dir / "draws.csv", csv_text(records))
    plot_safety(summary, out_dir / "safety.png", f"{draws} draws, root seed {root_seed}")
    print(table)
    print(f"\nwrote {out_dir}/summary.md, summary.csv, draws.csv, safety.png ({len(cells)} cells in {out_dir}/cells)")
    return {"draws": records, "summary": summary}


def plot_safety(rows: list[dict], path: Path, subtitle: str) -> None:
    """Bars of the collision rate of each controller per group, with 95 % Wilson intervals."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(12, 4.8))
    x = np.arange(len(rows))
    width = 0.27
    for k, (ctrl, label) in enumerate((("nominal", "nominal (no FTC)"), ("ftc", "collaborative FTC"),
                                       ("oracle_brake", "unavoidable (oracle_brake)"))):
        rate = np.array([r[f"{ctrl}_collision_rate"] for r in rows])
        lo = np.array([r[f"{ctrl}_collision_lo"] for r in rows])
        hi = np.array([r[f"{ctrl}_collision_hi"] for r in rows])
        pos = x + (k - 1.0) * width
        ax.bar(pos, rate, width, label=label, yerr=np.vstack([rate - lo, hi - rate]), capsize=4)
    ax.set_xticks(x, [f"{r['group']}\n(n = {r['draws']})" for r in rows], fontsize=8)
    ax.set_ylabel("runs with a collision (95 % Wilson)")
    ax.set_ylim(bottom=0.0)
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    ax.set_title(f"Collision rate with and without collaborative FTC on fresh draws\n({subtitle})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
