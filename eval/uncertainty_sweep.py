"""``cavftc uncertainty``: diagnosis and FTC safety against V2V packet drops and delays.

On the reproduction scenario with process and sensor noise (``configs/uncertainty.yaml``), the
paper's FTC (constrained variant) runs with each estimator (adaptive observer, Kalman filter)
over two sweeps of the channel (:mod:`cavenv.v2v_channel`): Bernoulli drop rates 0-50 % without
delay, and fixed delays 0-300 ms without drops.  Each point is repeated over ``seeds`` draws
of the noise and the channel (the traffic is the same scenario every time).  Measured per run:

* ``diag_rmse`` [m/s^2]: RMS of f_hat - f of the faulty vehicle while it drives after the onset;
* ``detection_delay_s`` [s] (mean over the runs that declared the fault after its onset) and
  ``false_alarms`` (healthy vehicles declared faulty, and the faulty one declared too early);
* ``collisions``, ``min_distance_m``, ``delta_violation_s`` (:func:`cavenv.summarize`).

Every run is cached as ``runs/v<RESULTS_VERSION>_<config hash>_<seed>.json`` (written
atomically), so an interrupted sweep resumes where it stopped.  Writes ``uncertainty.png``, ``summary.csv`` and
``summary.md`` (mean over seeds, and the worst case).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cavenv import make_config, rollout, summarize
from cavenv.atomic_io import write_json, write_text
from cavenv.config import CAVConfig
from cavenv.counter_rng import draw_key
from cavenv.rollout import Trajectory
from cavenv.schedule import build_scenario
from cavenv.simulator import SimParams
from controllers.collaborative_ftc import CollaborativeFTC

from .reproduce import REPRODUCE_SEED
from .run_example import markdown_table

UNCERTAINTY_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "uncertainty.yaml"
DROP_RATES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
DELAYS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)  # [s]
ESTIMATORS = {"adaptive_observer": "adaptive observer", "kalman": "Kalman filter"}
# part of every cache key: bump it when the simulator or the metrics change what a run gives
RESULTS_VERSION = 2
METRICS = ("diag_rmse", "detection_delay_s", "false_alarms", "collisions", "min_distance_m", "delta_violation_s")


def settings() -> list[tuple[str, float, float]]:
    """(estimator, drop rate, delay [s]) of every point of the two sweeps."""
    points = [(d, 0.0) for d in DROP_RATES] + [(0.0, tau) for tau in DELAYS if tau > 0.0]
    return [(est, p, tau) for est in ESTIMATORS for p, tau in points]


def point_config(base: CAVConfig, estimator: str, drop_rate: float, delay: float) -> CAVConfig:
    return base.replace(diagnosis={"estimator": estimator},
                        channel={"drop_model": "bernoulli" if drop_rate else "none", "drop_rate": drop_rate,
                                 "delay": delay})


def run_metrics(traj: Trajectory, cfg: CAVConfig) -> dict:
    """The per-run measurements of the module docstring."""
    fc = cfg.faults[0]
    i = fc.vehicle
    after = traj.active[:, i] & (traj.t >= fc.onset)
    err = traj.f_hat[after, i] - traj.f[after, i]
    s = summarize(traj)
    healthy = np.ones(len(traj.present), dtype=bool)
    healthy[i] = False
    early = bool(traj.detected_at[i] < fc.onset)  # the faulty car declared before its fault: a false alarm
    return {"diag_rmse": float(np.sqrt(np.mean(err ** 2))) if len(err) else float("nan"),
            "detection_delay_s": float("nan") if early else float(traj.detected_at[i] - fc.onset),
            "false_alarms": int(np.sum(np.isfinite(traj.detected_at) & healthy & traj.present)) + int(early),
            "collisions": s["collisions"], "min_distance_m": s["min_distance_m"],
            "delta_violation_s": s["delta_violation_s"]}


def run_point(cfg: CAVConfig, seed: int, cache: Path) -> dict:
    """One run (or its cached result): the reproduction scenario with noise and channel draws
    from ``seed``."""
    path = cache / f"v{RESULTS_VERSION}_{cfg.config_hash()}_{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    params = SimParams.from_config(cfg)
    sc = build_scenario(cfg, params.inter, np.random.default_rng(REPRODUCE_SEED))
    sc = dataclasses.replace(sc, key=np.array(draw_key(np.random.default_rng([REPRODUCE_SEED, seed]))))
    traj = rollout(cfg, CollaborativeFTC(), seed=REPRODUCE_SEED, scenario=sc, stop_when_done=False)
    result = run_metrics(traj, cfg)
    write_json(path, result)
    return result


def run_uncertainty(out_dir: Path = Path("out/uncertainty"), config: Path | None = None, seeds: int = 5) -> list[dict]:
    """Run (or resume) the sweep; write the figure and the tables; return the summary rows."""
    if seeds < 1:
        raise ValueError(f"seeds: {seeds}; expected at least 1")
    base = make_config(config if config is not None else UNCERTAINTY_CONFIG)
    if len(base.faults) != 1:
        raise ValueError(f"config: the sweep needs exactly one fault, got {len(base.faults)}")
    out_dir = Path(out_dir)
    cache = out_dir / "runs"
    cache.mkdir(parents=True, exist_ok=True)
    jobs = [(point, seed) for point in settings() for seed in range(seeds)]
    results: dict[tuple, list[dict]] = {}
    for (est, p, tau), seed in tqdm(jobs, desc="uncertainty sweep", unit="run"):
        results.setdefault((est, p, tau), []).append(run_point(point_config(base, est, p, tau), seed, cache))
    rows = []
    for (est, p, tau), runs in results.items():
        row = {"estimator": est, "drop_rate": p, "delay_s": tau, "runs": len(runs)}
        for m in METRICS:
            values = np.array([r[m] for r in runs], dtype=float)
            row[m] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
        row["worst_min_distance_m"] = float(min(r["min_distance_m"] for r in runs))
        row["runs_with_collision"] = int(sum(r["collisions"] > 0 for r in runs))
        rows.append(row)
    keys = ["estimator", "drop_rate", "delay_s", "runs", *METRICS, "worst_min_distance_m", "runs_with_collision"]
    table = markdown_table(rows, keys)
    write_text(out_dir / "summary.md", table + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    write_text(out_dir / "summary.csv", buf.getvalue())
    plot_uncertainty(rows, base, out_dir / "uncertainty.png")
    print(table)
    print(f"\nwrote {out_dir}/uncertainty.png, summary.md, summary.csv ({len(jobs)} runs cached in {cache})")
    return rows


def plot_uncertainty(rows: list[dict], cfg: CAVConfig, path: Path) -> None:
    """Diagnosis error, detection, false alarms and closest approach against drop rate and delay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 2, figsize=(10, 11), sharex="col", sharey="row")
    sweeps = (("drop_rate", "delay_s", 100.0, "packet drop rate [%] (no delay)"),
              ("delay_s", "drop_rate", 1000.0, "delay [ms] (no drops)"))
    panels = (("diag_rmse", "RMS error of f̂ [m/s²]"), ("detection_delay_s", "detection delay [s]"),
              ("false_alarms", "healthy CAVs declared\nfaulty (mean per run)"),
              ("min_distance_m", "closest approach [m]\n(mean; dotted: worst)"))
    for col, (x_key, other, scale, label) in enumerate(sweeps):
        for est, name in ESTIMATORS.items():
            pts = sorted((r for r in rows if r["estimator"] == est and r[other] == 0.0), key=lambda r: r[x_key])
            x = np.array([r[x_key] for r in pts]) * scale
            for row, (key, _) in enumerate(panels):
                line, = axes[row, col].plot(x, [r[key] for r in pts], marker="o" if est == "kalman" else "s",
                                            label=name)
            axes[3, col].plot(x, [r["worst_min_distance_m"] for r in pts], ls=":", color=line.get_color())
            crashed = [(xi, r["min_distance_m"]) for xi, r in zip(x, pts, strict=True) if r["runs_with_collision"]]
            if crashed:
                axes[3, col].plot(*zip(*crashed, strict=True), "rx", ms=10, label=f"{name}: a run collided")
        axes[3, col].axhline(cfg.delta, color="r", ls="--", lw=1, label="δ")
        axes[3, col].set_xlabel(label)
        for row, (_, ylabel) in enumerate(panels):
            axes[row, col].grid(alpha=0.3)
            if col == 0:
                axes[row, col].set_ylabel(ylabel)
    axes[3, 0].set_ylim(bottom=0.0)
    axes[0, 0].legend(fontsize=8)
    axes[3, 0].legend(fontsize=8, loc="lower left")
    n = rows[0]["runs"] if rows else 0
    fig.suptitle("Fault diagnosis and collaborative FTC under V2V packet drops and delays\n"
                 f"(reproduction scenario, process and sensor noise, 10 Hz beacons; mean of {n} draws)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
