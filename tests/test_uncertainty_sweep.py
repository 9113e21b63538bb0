"""``cavftc uncertainty``: the sweep runs, resumes from its cache and refuses bad input."""

from __future__ import annotations

import csv

import pytest

from eval import uncertainty_sweep
from eval.cli import main


@pytest.fixture
def small_grid(monkeypatch):
    monkeypatch.setattr(uncertainty_sweep, "DROP_RATES", (0.0, 0.5))
    monkeypatch.setattr(uncertainty_sweep, "DELAYS", (0.0, 0.2))


def test_the_sweep_writes_its_figure_and_tables_and_resumes(tmp_path, small_grid, monkeypatch):
    assert main(["uncertainty", "--out", str(tmp_path), "--seeds", "1"]) == 0
    for name in ("uncertainty.png", "summary.md", "summary.csv"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert {(r["estimator"], float(r["drop_rate"]), float(r["delay_s"])) for r in rows} == {
        (e, p, d) for e in ("adaptive_observer", "kalman") for p, d in ((0.0, 0.0), (0.5, 0.0), (0.0, 0.2))}
    by = {(r["estimator"], float(r["drop_rate"]), float(r["delay_s"])): r for r in rows}
    for est in ("adaptive_observer", "kalman"):
        ideal, late = by[(est, 0.0, 0.0)], by[(est, 0.0, 0.2)]
        assert float(ideal["collisions"]) == 0.0  # the FTC keeps the reproduction safe
        # a 200 ms delay makes the fault known 200 ms later
        assert float(late["detection_delay_s"]) == pytest.approx(float(ideal["detection_delay_s"]) + 0.2, abs=0.011)
        assert float(late["diag_rmse"]) > float(ideal["diag_rmse"])
    cached = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(cached) == 6

    def no_rollout(*args, **kwargs):
        raise AssertionError("a cached run was computed again")

    monkeypatch.setattr(uncertainty_sweep, "rollout", no_rollout)
    assert main(["uncertainty", "--out", str(tmp_path), "--seeds", "1"]) == 0  # everything from the cache


@pytest.mark.parametrize(("args", "message"), [(["--seeds", "0"], "seeds"),
                                               (["--config", "configs/fault_free.yaml"], "exactly one fault")])
def test_bad_input_is_a_clear_error(tmp_path, capsys, args, message):
    assert main(["uncertainty", "--out", str(tmp_path), *args]) == 2
    assert message in capsys.readouterr().err
