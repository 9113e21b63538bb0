"""``cavftc run``: one episode of the paper's example (or any config), a summary table and pictures.

Any controller of :mod:`cavftc.controllers.registry` (default ``nominal``), on our plant or on
highway-env's vehicles (``plant="highway"``: :func:`cavenv.highway_bridge.run_highway`, drawn by
highway-env's own graphics in the GIF, :mod:`cavenv.highway_rendering`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cavenv import make_config, rollout, summarize
from cavenv.atomic_io import write_json
from cavenv.geometry import Intersection
from cavenv.reporting import markdown_table, pyplot
from cavenv.rollout import Trajectory
from cavenv.status import WAITING
from cavftc.controllers.registry import make_controller
from cavftc.presets import preset_path

from .sweep_engine import PLANTS

PAPER_CONFIG = preset_path("paper.yaml")


def rows_table(rows: list[dict], keys: list[str]) -> str:
    """A Markdown table of ``rows`` with columns ``keys`` (floats to 4 significant digits)."""
    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)
    return markdown_table(keys, [[fmt(r[k]) for k in keys] for r in rows])


def plot_episode(traj: Trajectory, path: Path) -> None:
    """Paths in the plane, speeds against M, and nearest distances against delta."""
    plt = pyplot()

    cfg = traj.config
    inter = Intersection(cfg.intersection)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    ax = axes[0]
    H = inter.half_size
    view = H + 80.0
    road = cfg.intersection.lanes * cfg.intersection.lane_width
    ax.axhspan(-road, road, color="0.85", zorder=0)
    ax.axvspan(-road, road, color="0.85", zorder=0)
    ax.add_patch(plt.Rectangle((-H, -H), 2 * H, 2 * H, color="0.7", zorder=0))
    faulty = {fc.vehicle for fc in cfg.faults}
    for i in np.flatnonzero(traj.present):
        m = traj.status[:, i] != WAITING
        style = dict(lw=2.5, color="tab:orange") if i in faulty else dict(lw=1.0)
        ax.plot(traj.xy[m, i, 0], traj.xy[m, i, 1], **style)
    ax.set(xlim=(-view, view), ylim=(-view, view), aspect="equal", title="paths (faulty: orange)",
           xlabel="x [m]", ylabel="y [m]")
    ax = axes[1]
    for i in np.flatnonzero(traj.present):
        speed = np.where(traj.active[:, i], traj.X[:, i, 2], np.nan)
        ax.plot(traj.t, speed, lw=2.5 if i in faulty else 0.8, color="tab:orange" if i in faulty else None)
    ax.axhline(cfg.speed_limit, color="k", ls="--", label="M")
    ax.set(xlabel="t [s]", ylabel="speed [m/s]", title="longitudinal speed", ylim=(0, cfg.speed_limit * 1.15))
    ax.legend()
    ax = axes[2]
    near = np.where(traj.active, traj.nearest, np.nan)
    for i in np.flatnonzero(traj.present):
        ax.plot(traj.t, near[:, i], lw=0.8)
    ax.axhline(cfg.delta, color="r", ls="--", label="delta")
    ax.set(xlabel="t [s]", ylabel="distance to nearest vehicle [m]", title="safety (6)", yscale="log")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_episode_gif(traj: Trajectory, path: Path, fps: int = 10, plant: str = "kernel") -> None:
    """Render every 1/fps seconds of the trajectory into an animated GIF, drawn by our renderer or (``plant``
    ``"highway"``) by highway-env's graphics."""
    from tqdm import tqdm

    from cavenv.rendering import render_frame, save_gif

    if plant == "highway":
        from cavenv.highway_rendering import render_highway_frame as render_frame

    cfg = traj.config
    inter = Intersection(cfg.intersection)
    every = max(1, int(round(1.0 / (fps * cfg.dt))))
    faulty_idx = np.array([fc.vehicle for fc in cfg.faults], dtype=int)
    onset = np.array([fc.onset for fc in cfg.faults])
    frames = []
    for k in tqdm(range(0, len(traj.t), every), desc="gif frames", unit="frame", leave=False):
        faulty = np.zeros(traj.present.shape, dtype=bool)
        faulty[faulty_idx[traj.t[k] >= onset]] = True
        pose = np.concatenate([traj.xy[k], traj.heading[k][:, None]], axis=1)
        frames.append(render_frame(inter, pose, traj.status[k], faulty, t=float(traj.t[k]),
                                   vehicle_length=cfg.vehicle.length, vehicle_width=cfg.vehicle.width))
    save_gif(frames, path, fps=fps)


def run_example(config: Path | None = None, seed: int = 0, out_dir: Path = Path("out/run"),
                gif: bool = False, controller: str = "nominal", plant: str = "kernel") -> dict:
    """Run one episode of ``config`` (default ``configs/paper.yaml``) with the controller named
    ``controller`` on ``plant`` (``"kernel"`` or ``"highway"``); print a summary table, write
    summary.json, trajectory.npz, episode.png (and episode.gif)."""
    law = make_controller(controller)  # raises for an unknown name, with the names there are
    if plant not in PLANTS:
        raise ValueError(f"plant: {plant!r} is not one of {list(PLANTS)}")
    cfg = make_config(config if config is not None else PAPER_CONFIG)
    if plant == "kernel":
        traj = rollout(cfg, law, seed=seed)
        summary = summarize(traj)
    else:
        from cavenv.highway_bridge import require_highway_env, run_highway, summarize_highway

        require_highway_env()
        run = run_highway(cfg, law, seed=seed)
        traj, summary = run.trajectory, summarize_highway(run)
    out_dir = Path(out_dir)
    traj.save(out_dir / "trajectory.npz")
    write_json(out_dir / "summary.json", {"config": cfg.to_dict(), "config_hash": cfg.config_hash(),
                                          "summary": summary}, default=float)
    plot_episode(traj, out_dir / "episode.png")
    if gif:
        save_episode_gif(traj, out_dir / "episode.gif", plant=plant)
    keys = ["controller", "vehicles", "exited", "collisions", "min_distance_m", "delta_violation_s",
            "mean_speed_ratio", "J", "duration_s"]
    print(rows_table([summary], keys))
    print(f"\nwrote {out_dir}/summary.json, trajectory.npz, episode.png" + (", episode.gif" if gif else ""))
    return summary
