"""``cavftc reproduce``: the paper's example (Sec. VI) with and without fault-tolerant control.

The scenario (``configs/reproduce.yaml``, seed :data:`REPRODUCE_SEED`) is the paper's: 10 CAVs,
[0, 100] s, dt = 0.01 s (10,000 steps), delta = 1.8 m, M = 30 mph and one small actuator fault
(a -0.9 m/s^2 bias from t = 5 s).  The vehicles' own tracking loop is slow (k_p = 0.25 1/s^2,
k_d = 1.0 1/s), so that without collaboration the fault makes the faulty car fall ~3.6 m behind
its reservation and a healthy car runs into it.

Every controller runs on the same scenario; the figures show the quantities of the paper's
figures 5-8 for the faulty CAV ``i`` and the healthy CAV ``j`` that runs into it (or else comes
closest to it) without FTC.  Writes ``fig5_fault_diagnosis.png``, ``fig6_speed.png``, ``fig7_setpoint_tuning.png``,
``fig8_distance.png``, one ``traj_<controller>.npz`` each, and ``summary.json`` / ``.md`` /
``.csv``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cavenv import make_config, rollout, summarize
from cavenv.atomic_io import write_json, write_text
from cavenv.config import CAVConfig
from cavenv.reporting import csv_text, pyplot
from cavenv.rollout import Trajectory
from cavenv.status import CRASHED, DRIVING
from cavftc.controllers.nominal import NominalController
from cavftc.controllers.registry import make_controller
from cavftc.presets import preset_path

from .run_example import rows_table

REPRODUCE_CONFIG = preset_path("reproduce.yaml")
REPRODUCE_SEED = 688
TABLE_KEYS = ["controller", "collisions", "min_distance_m", "delta_violation_steps", "delta_violation_s",
              "speeding_s", "max_decel_mps2", "limit_s", "governor_s", "mean_speed_ratio", "J", "energy_kJ",
              "detection_delay_s", "f_hat_settle_s", "f_hat_steady_error"]


# the controllers compared (names of cavftc.controllers.registry): no FTC, the baselines, and the paper's FTC in
# two variants
CONTROLLERS = ("nominal", "local", "fixed_theta", "ftc_paper", "ftc", "oracle_ftc")


def controllers() -> list:
    """A fresh controller of each of :data:`CONTROLLERS` (the nominal one as an object, for its name)."""
    return [make_controller(name) or NominalController() for name in CONTROLLERS]


def diagnosis_metrics(traj: Trajectory, cfg: CAVConfig) -> dict:
    """Detection delay, 5 % settle time and steady-state error of f_hat for the faulty vehicle."""
    if not cfg.faults:
        return {"detection_delay_s": float("nan"), "f_hat_settle_s": float("nan"), "f_hat_steady_error": float("nan")}
    fc = cfg.faults[0]
    i = fc.vehicle
    after = (traj.t >= fc.onset) & traj.active[:, i]
    err = np.abs(traj.f_hat[:, i] - traj.f[:, i])
    tol = 0.05 * np.abs(traj.f[:, i])
    bad = np.flatnonzero(after & (err > tol))
    settle = float(traj.t[bad[-1]] + cfg.dt - fc.onset) if len(bad) else 0.0
    last = np.flatnonzero(after)[-int(1.0 / cfg.dt):]
    return {"detection_delay_s": float(traj.detected_at[i] - fc.onset),
            "f_hat_settle_s": settle,
            "f_hat_steady_error": float(np.mean(traj.f_hat[last, i] - traj.f[last, i])) if len(last) else float("nan")}


def closest_healthy(traj: Trajectory, i: int) -> int:
    """The vehicle that collides with vehicle i, or else comes closest to it (in the plane,
    while both are on the road)."""
    on = (traj.status == DRIVING) | (traj.status == CRASHED)
    d = np.linalg.norm(traj.xy - traj.xy[:, i:i + 1], axis=-1)
    d = np.where(on & on[:, i:i + 1], d, np.inf)
    d[:, i] = np.inf
    crashed = np.flatnonzero(traj.status[:, i] == CRASHED)
    if len(crashed):  # the partner crashed at the same step, nearest to i
        k = crashed[0]
        partners = np.flatnonzero((traj.status[k] == CRASHED) & (traj.status[k - 1] != CRASHED))
        partners = partners[partners != i]
        if len(partners):
            return int(partners[np.argmin(d[k, partners])])
    return int(np.argmin(d.min(axis=0)))


def pair_distance(traj: Trajectory, i: int, j: int) -> np.ndarray:
    """Centre distance [m] of vehicles i and j (NaN when one is off the road)."""
    on = (traj.status[:, [i, j]] == DRIVING) | (traj.status[:, [i, j]] == CRASHED)
    d = np.linalg.norm(traj.xy[:, i] - traj.xy[:, j], axis=-1)
    return np.where(on.all(axis=1), d, np.nan)


def run_reproduce(out_dir: Path = Path("out/reproduce"), config: Path | None = None,
                  seed: int = REPRODUCE_SEED) -> dict:
    """Run every controller on the example; write figures, trajectories and the summary."""
    cfg = make_config(config if config is not None else REPRODUCE_CONFIG)
    if len(cfg.faults) != 1:
        raise ValueError(f"config: the reproduction needs exactly one fault, got {len(cfg.faults)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trajs: dict[str, Trajectory] = {}
    rows, seconds = [], {}
    for c in tqdm(controllers(), desc="controllers", unit="run"):
        t0 = time.perf_counter()
        traj = rollout(cfg, c, seed=seed, stop_when_done=False)
        seconds[c.name] = time.perf_counter() - t0
        trajs[c.name] = traj
        traj.save(out_dir / f"traj_{c.name}.npz")
        rows.append({**summarize(traj), **diagnosis_metrics(traj, cfg), "compute_s": seconds[c.name]})
    i = cfg.faults[0].vehicle
    j = closest_healthy(trajs["nominal"], i)
    plot_figures(trajs, cfg, i, j, out_dir)
    summary = {"config": cfg.to_dict(), "config_hash": cfg.config_hash(), "seed": seed, "faulty_vehicle": i,
               "second_vehicle": j, "controllers": rows,
               "reproduce_compute_s": seconds["nominal"] + seconds["ftc"]}
    write_json(out_dir / "summary.json", summary, default=float)
    table = rows_table(rows, TABLE_KEYS)
    write_text(out_dir / "summary.md", table + "\n")
    write_text(out_dir / "summary.csv", csv_text(rows))
    print(table)
    print(f"\nfaulty CAV {i}, second CAV {j}; nominal + FTC computed in "
          f"{summary['reproduce_compute_s']:.2f} s; wrote {out_dir}/fig5..fig8, summary.json/.md/.csv, traj_*.npz")
    return summary


def plot_figures(trajs: dict[str, Trajectory], cfg: CAVConfig, i: int, j: int, out_dir: Path) -> None:
    """The quantities of the paper's figures 5-8, FTC and no FTC overlaid."""
    plt = pyplot()

    nom, ftc = trajs["nominal"], trajs["ftc"]
    fc = cfg.faults[0]
    t_end = max(nom.t[nom.active.any(axis=1)].max(), ftc.t[ftc.active.any(axis=1)].max()) + 2.0

    def on(tr, k):
        return np.where(tr.active[:, k], 1.0, np.nan)

    # Fig. 5: fault diagnosis
    fig, ax = plt.subplots(figsize=(7, 4))
    others = [k for k in np.flatnonzero(ftc.present) if k != i]
    for k in others:
        ax.plot(ftc.t, ftc.f_hat[:, k] * on(ftc, k), color="0.75", lw=0.8)
    ax.plot(ftc.t, ftc.f[:, i] * on(ftc, i), "k--", lw=1.5, label=f"true fault f of CAV {i}")
    ax.plot(ftc.t, ftc.f_hat[:, i] * on(ftc, i), color="tab:red", lw=2, label=f"estimate f_hat of CAV {i}")
    ax.axhspan(-cfg.diagnosis.threshold, cfg.diagnosis.threshold, color="tab:green", alpha=0.12,
               label="detection threshold")
    ax.axvline(ftc.detected_at[i], color="tab:red", ls=":", label=f"declared at {ftc.detected_at[i]:.2f} s")
    ax.set(xlabel="t [s]", ylabel="fault [m/s²]", title="Fig. 5: fault diagnosis (other CAVs grey)",
           xlim=(0, t_end))
    ax.legend(loc="lower right", fontsize=8)
    _save(fig, out_dir / "fig5_fault_diagnosis.png")

    # Fig. 6: speed
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, colour in ((i, "tab:red"), (j, "tab:blue")):
        ax.plot(ftc.t, ftc.X[:, k, 2] * on(ftc, k), color=colour, lw=2.5, alpha=0.6, label=f"CAV {k}, FTC")
        ax.plot(nom.t, nom.X[:, k, 2] * on(nom, k), color=colour, ls="--", lw=1.2, label=f"CAV {k}, no FTC")
    ax.axhline(cfg.speed_limit, color="k", ls=":", label="M")
    ax.axvline(fc.onset, color="0.5", ls=":", lw=1)
    ax.set(xlabel="t [s]", ylabel="speed ṗ [m/s]", title="Fig. 6: speed near M", xlim=(0, t_end),
           ylim=(0, 1.1 * cfg.speed_limit))
    ax.legend(fontsize=8, loc="lower left")
    _save(fig, out_dir / "fig6_speed.png")

    # Fig. 7: set-point tuning
    fig, ax = plt.subplots(figsize=(7, 4))
    dr = ftc.r[..., 0] - ftc.r_nominal[..., 0]
    for k in np.flatnonzero(ftc.present):
        if k == i:
            continue
        ax.plot(ftc.t, dr[:, k] * on(ftc, k), lw=2.5 if k == j else 0.9, label=f"CAV {k}" if k == j else None)
    ax.axvline(ftc.detected_at[i], color="tab:red", ls=":", label="fault declared")
    ax.set(xlabel="t [s]", ylabel="Δr_p [m]", title=f"Fig. 7: set-point tuning Δr of the healthy CAVs (j ≠ {i})",
           xlim=(0, t_end))
    ax.legend(fontsize=8)
    _save(fig, out_dir / "fig7_setpoint_tuning.png")

    # Fig. 8: distance between the two CAVs
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(nom.t, pair_distance(nom, i, j), "--", color="tab:gray", lw=1.5, label="no FTC")
    ax.plot(ftc.t, pair_distance(ftc, i, j), color="tab:green", lw=2, label="FTC")
    crash = np.flatnonzero((nom.status[:, i] == CRASHED) | (nom.status[:, j] == CRASHED))
    if len(crash):
        ax.axvline(nom.t[crash[0]], color="tab:red", lw=1, label=f"collision without FTC ({nom.t[crash[0]]:.1f} s)")
    ax.axhline(cfg.delta, color="r", ls=":", label="δ")
    ax.axhline(cfg.vehicle.length, color="0.4", ls="-.", lw=0.8, label="car length")
    ax.set(xlabel="t [s]", ylabel=f"‖x_{i} − x_{j}‖ [m]", title=f"Fig. 8: distance between CAV {i} and CAV {j}",
           xlim=(0, t_end), ylim=(0, 40))
    ax.legend(fontsize=8)
    _save(fig, out_dir / "fig8_distance.png")


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
