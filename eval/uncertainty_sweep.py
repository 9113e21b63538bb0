"""``cavftc uncertainty``: diagnosis and FTC safety against V2V packet drops, delays and no V2V.

On the reproduction scenario with process and sensor noise (``configs/uncertainty.yaml``), the
constraint-aware collaborative FTC (controller ``ftc``) runs with each estimator (adaptive
observer, Kalman filter) at three kinds of channel point (:mod:`cavenv.v2v_channel`):

* Bernoulli drop rates 0-90 % without delay (:data:`DROP_RATES`);
* fixed delays 0-1 s without drops (:data:`DELAYS`);
* no V2V: ``v2v_range`` = 0 m, with Bernoulli drops of :data:`NO_V2V_DROP_RATE`.

Each point is repeated over ``seeds`` draws of the noise and the channel on the same traffic:
the scenario of seed :data:`~cavftc.eval.reproduce.REPRODUCE_SEED`, with the key of its noise and
channel draws taken from seed ``s = 0 .. seeds - 1`` (``Cell.scenario_seed`` of
:mod:`cavftc.eval.sweep_engine`).  At every point and seed the nominal controller also runs the config
without its fault: fault-free traffic has to stay safe at every channel point, however stale
the links (issue 8).

Every run is a cell of :mod:`cavftc.eval.sweep_engine`, which keys, stores (``<out>/cells/<key>.json``,
atomically), resumes and parallelises the runs: an interrupted sweep resumes where it stopped,
and a cell file that cannot be read is recomputed with a warning naming it.  Measured per run
(:func:`cavftc.eval.sweep_engine.cell_metrics`):

* ``diag_rmse`` [m/s^2]: RMS of f_hat - f of the faulty vehicle while it drives after the onset;
* ``detection_delay_s`` [s]: declaration minus onset (NaN when the fault is not declared after
  its onset; the table's mean is over the runs that declared it, counted in ``runs_detected``)
  and ``false_alarms`` (healthy vehicles declared faulty, and the faulty one declared too early);
* ``collisions``, ``min_distance_m`` [m], ``delta_violation_s`` [s] (:func:`cavenv.summarize`).

Writes ``summary.md`` and ``summary.csv`` (per estimator and point: the means over seeds, the
worst closest approach and the runs with a collision; and of the fault-free nominal runs the
mean collisions, the runs with a collision, the mean delta-violation time, the worst closest
approach and the mean false alarms, as ``fault_free_*``) and ``uncertainty.png``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cavenv import make_config
from cavenv.atomic_io import write_text
from cavenv.config import CAVConfig
from cavenv.reporting import csv_text, pyplot
from cavftc.presets import preset_path

from .reproduce import REPRODUCE_SEED
from .run_example import rows_table
from .sweep_engine import Cell, run_cells

UNCERTAINTY_CONFIG = preset_path("uncertainty.yaml")
DROP_RATES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 0.9)
DELAYS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 1.0)  # [s]
NO_V2V_DROP_RATE = 0.01  # Bernoulli drops of the no-V2V point (v2v_range = 0)
ESTIMATORS = {"adaptive_observer": "adaptive observer", "kalman": "Kalman filter"}
METRICS = ("diag_rmse", "detection_delay_s", "false_alarms", "collisions", "min_distance_m", "delta_violation_s")
FAULT_FREE = ("collisions", "runs_with_collision", "delta_violation_s", "worst_min_distance_m", "false_alarms")
COLUMNS = ("estimator", "drop_rate", "delay_s", "v2v_range_m", "runs", "runs_detected", *METRICS,
           "worst_min_distance_m", "runs_with_collision", *(f"fault_free_{k}" for k in FAULT_FREE))


def settings() -> list[tuple[str, float, float, bool]]:
    """(estimator, drop rate, delay [s], V2V on) of every point of the sweep."""
    points = [(d, 0.0, True) for d in DROP_RATES] + [(0.0, tau, True) for tau in DELAYS if tau > 0.0]
    points.append((NO_V2V_DROP_RATE, 0.0, False))
    return [(est, p, tau, v2v) for est in ESTIMATORS for p, tau, v2v in points]


def point_config(base: CAVConfig, estimator: str, drop_rate: float, delay: float, v2v: bool = True) -> CAVConfig:
    """``base`` with the estimator and the channel of one point (``v2v=False``: ``v2v_range`` = 0 m)."""
    changes = {} if v2v else {"v2v_range": 0.0}
    return base.replace(diagnosis={"estimator": estimator},
                        channel={"drop_model": "bernoulli" if drop_rate else "none", "drop_rate": drop_rate,
                                 "delay": delay}, **changes)


def point_cells(cfg: CAVConfig, seeds: int) -> list[Cell]:
    """The runs of one point: the FTC on ``cfg``, then the nominal controller on ``cfg`` without
    its fault, each over the noise and channel draws of seeds ``0 .. seeds - 1``."""
    return ([Cell(cfg, "ftc", s, scenario_seed=REPRODUCE_SEED) for s in range(seeds)]
            + [Cell(cfg.replace(faults=[]), "nominal", s, scenario_seed=REPRODUCE_SEED) for s in range(seeds)])


def _mean(runs: list[dict], key: str) -> float:
    """Mean of ``key`` over ``runs``, NaN values left out (NaN when every value is NaN)."""
    values = np.array([r[key] for r in runs], dtype=float)
    return float(np.nanmean(values)) if not np.isnan(values).all() else float("nan")


def point_row(point: tuple[str, float, float, bool], cfg: CAVConfig, faulty: list[dict],
              fault_free: list[dict]) -> dict:
    """One row of the tables (module docstring) from the metrics of the point's FTC runs
    (``faulty``) and fault-free nominal runs (``fault_free``)."""
    est, p, tau, _ = point
    row = {"estimator": est, "drop_rate": p, "delay_s": tau, "v2v_range_m": cfg.v2v_range, "runs": len(faulty),
           "runs_detected": sum(bool(r["detected"]) for r in faulty)}
    row.update({m: _mean(faulty, m) for m in METRICS})
    for prefix, runs in (("", faulty), ("fault_free_", fault_free)):
        row[f"{prefix}worst_min_distance_m"] = float(min(r["min_distance_m"] for r in runs))
        row[f"{prefix}runs_with_collision"] = int(sum(r["collisions"] > 0 for r in runs))
    row.update({f"fault_free_{m}": _mean(fault_free, m) for m in ("collisions", "delta_violation_s", "false_alarms")})
    return {k: row[k] for k in COLUMNS}


def run_uncertainty(out_dir: str | os.PathLike = Path("out/uncertainty"), config: str | os.PathLike | None = None,
                    seeds: int = 5, workers: int = 2) -> list[dict]:
    """Run (or resume) the sweep; write the figure and the tables; return the summary rows.

    :param out_dir: output folder; runs already under ``out_dir/cells`` are reused.
    :param config: YAML config with exactly one fault (default ``configs/uncertainty.yaml``).
    :param seeds: noise and channel draws per point.
    :param workers: processes running the cells.
    :raises ValueError: for ``seeds`` < 1, ``workers`` < 1 or a config without exactly one fault.
    """
    if seeds < 1:
        raise ValueError(f"seeds: {seeds}; expected at least 1")
    base = make_config(config if config is not None else UNCERTAINTY_CONFIG)
    if len(base.faults) != 1:
        raise ValueError(f"config: the sweep needs exactly one fault, got {len(base.faults)}")
    out_dir = Path(out_dir)
    points = settings()
    configs = [point_config(base, *pt) for pt in points]
    cells = [cell for cfg in configs for cell in point_cells(cfg, seeds)]
    results = run_cells(cells, out_dir, workers=workers, desc="uncertainty sweep")
    per_point = 2 * seeds
    rows = [point_row(pt, cfg, results[k * per_point:k * per_point + seeds],
                      results[k * per_point + seeds:(k + 1) * per_point])
            for k, (pt, cfg) in enumerate(zip(points, configs, strict=True))]
    table = rows_table(rows, list(COLUMNS))
    write_text(out_dir / "summary.md", table + "\n")
    write_text(out_dir / "summary.csv", csv_text(rows, list(COLUMNS)))
    plot_uncertainty(rows, base, out_dir / "uncertainty.png")
    print(table)
    print(f"\nwrote {out_dir}/uncertainty.png, summary.md, summary.csv ({len(cells)} runs in {out_dir}/cells)")
    return rows


def plot_uncertainty(rows: list[dict], cfg: CAVConfig, path: Path) -> None:
    """Diagnosis error, detection, false alarms and closest approach with the FTC, and the closest
    approach of the fault-free nominal runs, against drop rate and delay (the no-V2V point as a
    star at its drop rate)."""
    plt = pyplot()

    fig, axes = plt.subplots(5, 2, figsize=(10, 13.5), sharex="col", sharey="row")
    sweeps = (("drop_rate", "delay_s", 100.0, "packet drop rate [%] (no delay)"),
              ("delay_s", "drop_rate", 1000.0, "delay [ms] (no drops)"))
    panels = (("diag_rmse", "RMS error of f̂ [m/s²]"), ("detection_delay_s", "detection delay [s]"),
              ("false_alarms", "healthy CAVs declared\nfaulty (mean per run)"),
              ("min_distance_m", "closest approach [m]\n(mean; dotted: worst)"),
              ("fault_free_worst_min_distance_m", "fault-free, no FTC:\nworst closest approach [m]"))
    crash_counts = (("min_distance_m", "runs_with_collision", 3), ("fault_free_worst_min_distance_m",
                                                                   "fault_free_runs_with_collision", 4))
    for col, (x_key, other, scale, label) in enumerate(sweeps):
        for est, name in ESTIMATORS.items():
            mine = [r for r in rows if r["estimator"] == est]
            pts = sorted((r for r in mine if r[other] == 0.0 and r["v2v_range_m"] > 0.0), key=lambda r: r[x_key])
            no_v2v = [r for r in mine if r["v2v_range_m"] == 0.0] if col == 0 else []  # at its drop rate
            x = np.array([r[x_key] for r in pts]) * scale
            for row, (key, _) in enumerate(panels):
                line, = axes[row, col].plot(x, [r[key] for r in pts], marker="o" if est == "kalman" else "s",
                                            label=name)
                for r in no_v2v:
                    axes[row, col].plot(r[x_key] * scale, r[key], "*", ms=13, color=line.get_color(),
                                        label=f"{name}, no V2V")
            axes[3, col].plot(x, [r["worst_min_distance_m"] for r in pts], ls=":", color=line.get_color())
            for key, count, row in crash_counts:
                crashed = [(r[x_key] * scale, r[key]) for r in pts + no_v2v if r[count]]
                if crashed:
                    axes[row, col].plot(*zip(*crashed, strict=True), "rx", ms=10, label=f"{name}: a run collided")
        for row in (3, 4):
            axes[row, col].axhline(cfg.delta, color="r", ls="--", lw=1, label="δ")
        axes[4, col].set_xlabel(label)
        for row, (_, ylabel) in enumerate(panels):
            axes[row, col].grid(alpha=0.3)
            if col == 0:
                axes[row, col].set_ylabel(ylabel)
    for row in (3, 4):
        axes[row, 0].set_ylim(bottom=0.0)
        axes[row, 0].legend(fontsize=7, loc="lower left")
    axes[0, 0].legend(fontsize=8)
    n = rows[0]["runs"] if rows else 0
    fig.suptitle("Fault diagnosis and collaborative FTC under V2V packet drops, delays and no V2V\n"
                 f"(reproduction scenario, process and sensor noise, 10 Hz beacons; mean of {n} draws;\n"
                 f"★: no V2V, v2v_range = 0 m with {NO_V2V_DROP_RATE:.0%} drops)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
