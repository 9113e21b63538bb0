"""``cavftc uncertainty``: its points reach the channel extremes, its runs are cells of the sweep
engine (same traffic, noise and channel from the seed; cached, resumed, corrupt files
recomputed), its tables hold the fault-free runs, and it refuses bad input."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import yaml
from conftest import CountingSimulateCell

from cavenv import make_config
from cavenv.counter_rng import draw_key
from cavftc.eval import sweep_engine, uncertainty_sweep
from cavftc.eval.cli import _parser, main
from cavftc.eval.reproduce import REPRODUCE_SEED
from cavftc.eval.sweep_engine import Cell

BASE = make_config(uncertainty_sweep.UNCERTAINTY_CONFIG)


@pytest.fixture
def short_config(tmp_path):
    """``configs/uncertainty.yaml`` over a 20 s horizon (the fault starts at 5 s)."""
    data = yaml.safe_load(uncertainty_sweep.UNCERTAINTY_CONFIG.read_text())
    data["horizon"] = 20.0
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def small_grid(monkeypatch):
    monkeypatch.setattr(uncertainty_sweep, "DROP_RATES", (0.0, 0.5))
    monkeypatch.setattr(uncertainty_sweep, "DELAYS", (0.0, 0.2))


def test_the_points_reach_the_channel_extremes_that_broke_fault_free_runs():
    points = uncertainty_sweep.settings()
    assert len(points) == len(set(points))
    for est in ("adaptive_observer", "kalman"):
        assert {(est, p, 0.0, True) for p in (0.0, 0.5, 0.7, 0.9)} <= set(points)
        assert {(est, 0.0, tau, True) for tau in (0.3, 0.5, 1.0)} <= set(points)
        assert (est, 0.01, 0.0, False) in points
    no_v2v = uncertainty_sweep.point_config(BASE, "kalman", 0.01, 0.0, v2v=False)
    assert no_v2v.v2v_range == 0.0 and BASE.v2v_range > 0.0
    assert (no_v2v.channel.drop_model, no_v2v.channel.drop_rate, no_v2v.channel.delay) == ("bernoulli", 0.01, 0.0)
    late = uncertainty_sweep.point_config(BASE, "adaptive_observer", 0.0, 1.0)
    assert (late.channel.drop_model, late.channel.delay, late.v2v_range) == ("none", 1.0, BASE.v2v_range)
    assert late.diagnosis.estimator == "adaptive_observer"
    ftc, free = uncertainty_sweep.point_cells(late, 1)
    assert (ftc.controller, ftc.config, ftc.scenario_seed) == ("ftc", late, REPRODUCE_SEED)
    assert (free.controller, free.config.channel, free.seed) == ("nominal", late.channel, 0)
    assert not free.config.faults and free.config.replace(faults=late.faults) == late


def test_a_scenario_seed_fixes_the_traffic_and_the_seed_only_draws_noise_and_channel(monkeypatch):
    cfg = BASE.replace(horizon=20.0)
    keys = {Cell(cfg, "ftc", 0).key, Cell(cfg, "ftc", 0, scenario_seed=REPRODUCE_SEED).key,
            Cell(cfg, "ftc", 1, scenario_seed=REPRODUCE_SEED).key, Cell(cfg, "ftc", 0, scenario_seed=1).key}
    assert len(keys) == 4
    assert Cell(cfg, "ftc", 0, np.int64(5)).scenario_seed == 5
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="scenario_seed"):
            Cell(cfg, "ftc", 0, scenario_seed=bad)
    calls = []
    monkeypatch.setattr(sweep_engine, "rollout", lambda *args, **kwargs: calls.append(kwargs))
    monkeypatch.setattr(sweep_engine, "cell_metrics", lambda traj: {})
    for seed in (0, 1):
        sweep_engine.simulate_cell(Cell(cfg, "nominal", seed, scenario_seed=REPRODUCE_SEED))
    sweep_engine.simulate_cell(Cell(cfg, "nominal", REPRODUCE_SEED))
    (a, b, plain) = calls
    assert a["seed"] == b["seed"] == REPRODUCE_SEED
    for name in ("present", "route", "start_step", "phases", "fault"):
        assert np.array_equal(getattr(a["scenario"], name), getattr(b["scenario"], name)), name
    assert [int(c["scenario"].key) for c in (a, b)] == [
        int(draw_key(np.random.default_rng([REPRODUCE_SEED, s]))) for s in (0, 1)]
    assert plain.get("scenario") is None and plain["seed"] == REPRODUCE_SEED  # without it: rollout draws from seed


def test_a_tiny_sweep_tabulates_the_ftc_and_the_fault_free_runs_and_reruns_from_its_cells(
        tmp_path, short_config, small_grid, monkeypatch):
    out = tmp_path / "out"
    args = ["uncertainty", "--out", str(out), "--config", str(short_config), "--seeds", "1", "--workers", "1"]
    assert main(args) == 0
    for name in ("uncertainty.png", "summary.md", "summary.csv"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert list(rows[0]) == list(uncertainty_sweep.COLUMNS)
    assert {"fault_free_collisions", "fault_free_delta_violation_s"} <= rows[0].keys()
    by = {(r["estimator"], float(r["drop_rate"]), float(r["delay_s"]), float(r["v2v_range_m"])): r for r in rows}
    reach = BASE.v2v_range
    assert set(by) == {(e, p, d, v) for e in ("adaptive_observer", "kalman")
                       for p, d, v in ((0.0, 0.0, reach), (0.5, 0.0, reach), (0.0, 0.2, reach), (0.01, 0.0, 0.0))}
    for est in ("adaptive_observer", "kalman"):
        ideal, late = by[(est, 0.0, 0.0, reach)], by[(est, 0.0, 0.2, reach)]
        assert float(ideal["collisions"]) == 0.0 and ideal["runs_detected"] == "1"  # the FTC keeps it safe
        # a 200 ms delay makes the fault known 200 ms later
        assert float(late["detection_delay_s"]) == pytest.approx(float(ideal["detection_delay_s"]) + 0.2, abs=0.011)
        assert float(late["diag_rmse"]) > float(ideal["diag_rmse"])
        for row in (r for r in rows if r["estimator"] == est):
            assert float(row["fault_free_collisions"]) == 0.0 and row["fault_free_runs_with_collision"] == "0"
            assert float(row["fault_free_delta_violation_s"]) == 0.0
    cells = sorted((out / "cells").iterdir())
    assert len(cells) == 16  # 2 estimators x 4 points x (FTC with the fault, nominal without it)
    rerun = CountingSimulateCell()
    monkeypatch.setattr(sweep_engine, "simulate_cell", rerun)
    assert main(args) == 0 and rerun.calls == 0  # everything from the cells
    cells[0].write_text('{"key": "trunc')
    with pytest.warns(UserWarning, match=f"{cells[0].name}: unreadable cell file"):
        assert main(args) == 0
    assert rerun.calls == 1
    assert list(csv.DictReader((out / "summary.csv").open())) == rows


def test_workers_default_to_two():
    assert _parser().parse_args(["uncertainty"]).workers == 2


@pytest.mark.parametrize(("args", "message"), [(["--seeds", "0"], "seeds"), (["--workers", "0"], "--workers"),
                                               (["--config", "configs/fault_free.yaml"], "exactly one fault")])
def test_bad_input_is_a_clear_error(tmp_path, capsys, args, message):
    assert main(["uncertainty", "--out", str(tmp_path), *args]) == 2
    assert message in capsys.readouterr().err
