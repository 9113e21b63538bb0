"""Held-out evaluations of a training run and its learning curve, for PPO and for behaviour cloning.

:func:`evaluate` runs a controller on ``eval_episodes`` held-out episodes of the training env
(rollout seeds ``eval_seed``, ``eval_seed + 1``, ..., a fault drawn by the run's fault mix from
each seed; no training episode uses them).  A run writes one row per evaluation to
``<out>/evaluations.csv`` (:func:`write_evaluations`: samples, wall time, collisions, mean time
closer than delta, mean J of (12), the J-reward and mean speed / M) and, once, the reference
controllers on the same episodes to ``<out>/reference.json`` (:func:`write_references`: the
nominal controller, Delta r = 0, the collaborative FTC and the CBF-QP filter).
``plot_learning_curve(out)`` draws ``<out>/learning_curve.png``: collisions, mean J and mean
speed / M after each evaluation, each reference as a horizontal line.  Files are written
atomically.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from cavenv.atomic_io import atomic_write, write_json
from cavenv.controller import Controller
from cavenv.metrics import summarize
from cavenv.reporting import csv_text, pyplot
from cavenv.rollout import rollout
from cavenv.schedule import build_scenario
from cavenv.simulator import SimParams
from cavftc.controllers.registry import make_controller

from .train_config import TrainConfig

PANELS = (("collisions", "collisions (held-out episodes)"), ("J", "mean J of (12)"),
          ("mean_speed_ratio", "mean speed / M"))
EVAL_FIELDS = ("samples", "seconds", "collisions", "delta_violation_s", "J", "mean_J_reward", "mean_speed_ratio")
REFERENCES = ("nominal", "ftc", "cbf_qp")
_STYLE = {"nominal": ("k", "--"), "ftc": ("tab:green", ":"), "cbf_qp": ("tab:red", "-.")}


def evaluate(controller: Controller | None, cfg: TrainConfig) -> dict:
    """The held-out rollouts of ``controller`` (None: the nominal controller, Delta r = 0): the
    collisions over all episodes, the mean time closer than delta [s], the mean J of (12), the mean
    J-reward (J times ``reward.objective_weight`` / M^2) and the mean speed / M."""
    cav = cfg.cav_config
    inter = SimParams.from_config(cav).inter
    rows = []
    for k in range(cfg.eval_episodes):
        seed = cfg.eval_seed + k
        rng = np.random.default_rng(seed)
        sc = cfg.fault_mix(build_scenario(cav, inter, rng), rng)
        rows.append(summarize(rollout(cav, controller, seed, scenario=sc)))
    J = float(np.mean([r["J"] for r in rows]))
    return {"collisions": int(sum(r["collisions"] for r in rows)),
            "delta_violation_s": float(np.mean([r["delta_violation_s"] for r in rows])),
            "J": J, "mean_J_reward": -J * cav.reward.objective_weight / cav.speed_limit ** 2,
            "mean_speed_ratio": float(np.mean([r["mean_speed_ratio"] for r in rows]))}


def reference_controller(name: str) -> Controller | None:
    """A reference of :data:`REFERENCES` by name (:func:`cavftc.controllers.registry.make_controller`)."""
    if name not in REFERENCES:
        raise ValueError(f"reference: {name!r} is not one of {list(REFERENCES)}")
    return make_controller(name)


def write_references(out: str | Path, cfg: TrainConfig, names: tuple[str, ...] = REFERENCES) -> dict:
    """Evaluate the reference controllers ``names`` on the held-out episodes into ``<out>/reference.json``."""
    refs = {name: evaluate(reference_controller(name), cfg) for name in names}
    write_json(Path(out) / "reference.json", refs)
    return refs


def write_evaluations(out: str | Path, rows: list[dict]) -> None:
    """``rows`` (dicts with :data:`EVAL_FIELDS`) as ``<out>/evaluations.csv``."""
    text = csv_text(rows, EVAL_FIELDS)
    atomic_write(Path(out) / "evaluations.csv", lambda fh: fh.write(text.encode()))


def read_evaluations(out: str | Path) -> list[dict]:
    """The rows of ``<out>/evaluations.csv`` as dicts of numbers ([] if there is none yet)."""
    f = Path(out) / "evaluations.csv"
    if not f.exists():
        return []
    with open(f) as fh:
        return [{k: (int(v) if k in ("samples", "collisions") else float(v)) for k, v in row.items()}
                for row in csv.DictReader(fh)]


def read_references(out: str | Path) -> dict:
    """``<out>/reference.json`` as {name: evaluation} ({} if absent; a file of a single evaluation, as
    runs before the FTC and CBF-QP references wrote it, is the nominal controller's)."""
    f = Path(out) / "reference.json"
    if not f.exists():
        return {}
    refs = json.loads(f.read_text())
    return {"nominal": refs} if "J" in refs else refs


def plot_learning_curve(out: str | Path, label: str = "PPO policy",
                        xlabel: str = "samples trained on [millions]") -> Path | None:
    """Write ``<out>/learning_curve.png`` (module docstring); None when there is nothing to plot."""
    plt = pyplot()

    out = Path(out)
    rows = read_evaluations(out)
    if not rows:
        return None
    refs = read_references(out)
    x = [r["samples"] / 1e6 for r in rows]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.2), constrained_layout=True)
    for ax, (key, title) in zip(axes, PANELS, strict=True):
        ax.plot(x, [r[key] for r in rows], "o-", label=label)
        for name, ref in refs.items():
            color, ls = _STYLE.get(name, ("grey", "--"))
            ax.axhline(ref[key], ls=ls, color=color, label=name if name != "nominal" else "nominal (Delta r = 0)")
        if key == "J":
            ax.set_yscale("log")  # a collapsed policy's J is orders of magnitude above a working one's
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    path = out / "learning_curve.png"
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110))
    plt.close(fig)
    return path
