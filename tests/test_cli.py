"""The command line: ``cavftc run`` and ``cavftc reproduce`` write what they promise."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cavenv.rollout import Trajectory
from eval.cli import main


def test_run_writes_summary_trajectory_and_pictures(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path), "--gif"]) == 0
    for name in ("summary.json", "trajectory.npz", "episode.png", "episode.gif"):
        assert (tmp_path / name).stat().st_size > 0, name
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]
    assert summary["vehicles"] == 10 and summary["collisions"] == 0
    assert "| controller |" in capsys.readouterr().out
    tr = Trajectory.load(tmp_path / "trajectory.npz")
    assert tr.X.shape[1:] == (10, 4)


def test_reproduce_writes_figures_and_a_summary_per_controller(tmp_path):
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    for name in ("fig5_fault_diagnosis.png", "fig6_speed.png", "fig7_setpoint_tuning.png", "fig8_distance.png",
                 "summary.json", "summary.md", "summary.csv", "traj_nominal.npz", "traj_ftc.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "summary.json").read_text())
    rows = {r["controller"]: r for r in data["controllers"]}
    assert set(rows) == {"nominal", "local", "fixed_theta", "ftc_paper", "ftc", "oracle_ftc"}
    assert rows["nominal"]["collisions"] > 0 and rows["ftc"]["collisions"] == 0
    assert 0 < rows["ftc"]["detection_delay_s"] < 0.5
    assert rows["ftc"]["f_hat_settle_s"] == pytest.approx(1.19, abs=0.05)
    assert abs(rows["ftc"]["f_hat_steady_error"]) < 1e-6
    tr = Trajectory.load(tmp_path / "traj_ftc.npz")
    assert len(tr.t) == 10_000  # the paper's 100 s at dt = 0.01 s
    assert np.isfinite(tr.detected_at[data["faulty_vehicle"]])


def test_bad_config_path_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("dt: -1\n")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "dt: -1.0 s is out of range" in capsys.readouterr().err
