"""The command line: ``cavftc run`` and ``cavftc reproduce`` write what they promise."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cavenv.rollout import Trajectory
from cavftc.eval.cli import main


def test_run_writes_summary_trajectory_and_pictures(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path), "--gif"]) == 0
    for name in ("summary.json", "trajectory.npz", "episode.png", "episode.gif"):
        assert (tmp_path / name).stat().st_size > 0, name
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]
    assert summary["vehicles"] == 10 and summary["collisions"] == 0
    assert "| controller |" in capsys.readouterr().out
    tr = Trajectory.load(tmp_path / "trajectory.npz")
    assert tr.X.shape[1:] == (10, 4)


def test_run_takes_any_registered_controller_and_refuses_others(tmp_path, capsys):
    assert main(["run", "--controller", "ftc", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["summary"]["controller"] == "ftc"
    assert main(["run", "--controller", "ftx", "--out", str(tmp_path / "o")]) == 2
    assert "controller: 'ftx' is not one of" in capsys.readouterr().err


def test_the_highway_plant_without_its_extra_is_refused_before_running(tmp_path, capsys, monkeypatch):
    from cavenv import highway_bridge
    from cavftc.eval.eval_sweep import EvalConfig, run_eval

    def missing():
        raise ImportError(highway_bridge.MISSING_EXTRA)

    monkeypatch.setattr(highway_bridge, "_highway_env", missing)
    assert main(["run", "--plant", "highway", "--out", str(tmp_path / "run")]) == 2
    assert "highway-env is not installed" in capsys.readouterr().err and not (tmp_path / "run").exists()
    ecfg = EvalConfig.from_dict({"plants": ["kernel", "highway"], "controllers": ["nominal"], "seeds": 1,
                                 "root_seed": 0, "scenarios": [{"name": "s"}]})
    with pytest.raises(ImportError, match="optional extra"):
        run_eval(ecfg, tmp_path / "eval")
    assert not (tmp_path / "eval").exists()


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
    assert f"cavftc run: error: argument --config: {bad}: dt: -1.0 s is out of range" in capsys.readouterr().err


def test_help_returns_0(capsys):
    assert main(["run", "--help"]) == 0
    assert "--config" in capsys.readouterr().out


BAD_ARGUMENTS = {  # name: (argv from the tmp folder, what stderr must say after "cavftc <cmd>: error: ")
    "missing_config": (lambda d: ["run", "--config", str(d / "nope.yaml")],
                       "argument --config: {d}/nope.yaml: No such file or directory"),
    "config_is_a_folder": (lambda d: ["reproduce", "--config", str(d)], "argument --config: {d}: Is a directory"),
    "malformed_yaml": (lambda d: ["run", "--config", str(d / "bad.yaml")],
                       "argument --config: {d}/bad.yaml: not valid YAML at line 3"),
    "python_tag": (lambda d: ["uncertainty", "--config", str(d / "tag.yaml"), "--out", str(d / "o")],
                   "argument --config: {d}/tag.yaml: not valid YAML at line 1"),
    "out_is_a_file": (lambda d: ["run", "--out", str(d / "file.txt")],
                      "argument --out: {d}/file.txt exists and is not a folder"),
    "out_under_a_file": (lambda d: ["reproduce", "--out", str(d / "file.txt" / "sub")],
                         "argument --out: {d}/file.txt/sub: {d}/file.txt is a file, not a folder"),
    "bench_out_is_a_folder": (lambda d: ["bench", "--quick", "--skip-external", "--out", str(d)],
                              "argument --out: {d} is a folder; expected a file name"),
    "negative_seed": (lambda d: ["run", "--seed", "-5"], "argument --seed: -5 is below 0"),
    "seed_not_a_number": (lambda d: ["reproduce", "--seed", "1.5"], "argument --seed: '1.5' is not an integer"),
    "no_seeds": (lambda d: ["uncertainty", "--seeds", "0", "--out", str(d / "o")], "argument --seeds: 0 is below 1"),
}


@pytest.mark.parametrize("case", sorted(BAD_ARGUMENTS))
def test_bad_arguments_exit_2_naming_the_argument(tmp_path, capsys, case):
    (tmp_path / "bad.yaml").write_text("dt: 0.01\nhorizon: [1, 2\nseed: 3\n")
    (tmp_path / "tag.yaml").write_text(f"dt: !!python/object/apply:os.system ['touch {tmp_path}/pwned']\n")
    (tmp_path / "file.txt").write_text("not a folder\n")
    argv, said = BAD_ARGUMENTS[case]
    argv = argv(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"cavftc {argv[0]}: error: {said.format(d=tmp_path)}" in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "o").exists()


def test_unwritable_out_folder(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if os.access(locked, os.W_OK):  # root may write anywhere: use a folder even root cannot write to
        locked = Path("/proc/1")
        if not locked.is_dir() or os.access(locked, os.W_OK):
            pytest.skip("no unwritable folder available")
    assert main(["run", "--out", str(locked / "run")]) == 2
    err = capsys.readouterr().err
    assert f"cavftc run: error: argument --out: {locked}/run: the folder {locked} is not writable" in err


def test_ctrl_c_on_a_sweep_says_what_is_kept_and_exits_130(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) during a 2-worker safety sweep:
    one line with the count of stored cells, exit 130, no traceback from the parent or the workers; the
    stored cells are the ones the line counts."""
    import re
    import signal
    import subprocess
    import sys
    import time

    def ctrl_c_as_in_a_terminal():  # a job started in the background (CI runners do) inherits SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    out = tmp_path / "safety"
    proc = subprocess.Popen([sys.executable, "-m", "cavftc.eval.cli", "safety", "--draws", "40", "--workers", "2",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "TQDM_DISABLE": "1"},
                            preexec_fn=ctrl_c_as_in_a_terminal)
    deadline = time.monotonic() + 300
    while not list((out / "cells").glob("*.json")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "SystemError" not in err, err
    last = err.strip().splitlines()[-1]
    said = re.fullmatch(r"cavftc safety: interrupted; (\d+) of 120 cells done, rerun to resume", last)
    assert said, err
    assert int(said.group(1)) == len(list((out / "cells").glob("*.json"))) >= 1


def test_ctrl_c_elsewhere_says_what_a_rerun_does(monkeypatch, capsys):
    from cavftc.eval import reproduce

    def interrupted(**_):
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduce, "run_reproduce", interrupted)
    assert main(["reproduce"]) == 130
    said = capsys.readouterr().err.strip()
    assert said == "cavftc reproduce: interrupted; nothing was kept of the unfinished run, rerun it"
