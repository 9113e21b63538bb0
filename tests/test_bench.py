"""Tests of cavftc.eval.bench on a tiny run: the JSON it writes has its schema, the sections asked for ran
(with what they need), bad sections are refused, and the CLI wraps it.  No speed is judged here: the
figures are in the README, measured by ``cavftc bench``."""

from __future__ import annotations

import json
import math

import pytest

from cavftc.eval import bench
from cavftc.eval.cli import main

MACHINE_KEYS = {"cpu_count", "python", "numpy", "numba", "platform", "cpu_model"}
TOP_KEYS = {"created", "quick", "external", "sections", "seconds_per_figure", "warmup_seconds", "total_seconds",
            "machine", "figures", "results"}
ROW_KEYS = {"system", "value", "unit", "target", "note", "status", "target_met"}


def _check_schema(data: dict, keys: set[str]) -> None:
    assert set(data) == TOP_KEYS
    assert MACHINE_KEYS <= set(data["machine"]) and data["machine"]["cpu_count"] >= 1
    assert set(data["results"]) == keys == set(data["figures"])
    for key, row in data["results"].items():
        assert ROW_KEYS <= set(row), (key, set(row))
        assert row["status"] in ("ok", "skipped", "failed")
        assert data["figures"][key] == row["value"]
        if row["status"] == "ok":
            assert isinstance(row["value"], float) and math.isfinite(row["value"]), (key, row)
            assert row["target_met"] in (None, True, False)


def test_a_tiny_run_writes_its_json_with_the_schema(tmp_path, capsys):
    path = tmp_path / "sub" / "b.json"
    returned = bench.run_bench(path, quick=True, external=False, only=["kernel", "numpy"])
    data = json.loads(path.read_text())
    assert data == returned and data["quick"] is True and data["external"] is False
    assert data["sections"] == ["kernel", "numpy"]  # numpy's scenarios were built, not reported
    _check_schema(data, {bench.KEY_KERNEL, bench.KEY_NUMPY})
    assert not list(path.parent.glob("*.tmp"))  # the temporary file was moved into place
    assert capsys.readouterr().out.startswith("| system | figure | unit | target | note |")


def test_the_ftc_cost_row_times_both_controllers_on_the_same_episode(tmp_path):
    """One quick round: a nominal and an FTC episode of the near-capacity case, their ratio the figure."""
    data = bench.run_bench(tmp_path / "b.json", quick=True, external=False, only=["ftc-cost"])
    _check_schema(data, {bench.KEY_FTC_COST})
    row = data["results"][bench.KEY_FTC_COST]
    ((nominal, ftc),) = row["details"]["pairs"]
    assert row["value"] == pytest.approx(ftc / nominal) and row["target"].startswith("<= 3")
    assert row["target_met"] == (row["value"] <= 3.0)


def test_sections_bring_what_they_need_and_bad_ones_are_refused():
    assert bench.bench_sections(["batched"]) == ["build", "numpy", "batched"]
    assert bench.bench_sections(["highway-bridge"]) == ["highway-env", "highway-bridge"]
    assert bench.bench_sections(None, external=False) == list(bench.SECTIONS)
    assert bench.bench_sections(None) == list(bench.SECTIONS + bench.EXTERNAL_SECTIONS)
    with pytest.raises(ValueError, match=r"only: \['kernal'\]; expected one or more of \['env', 'rollout'"):
        bench.bench_sections(["kernal"])
    with pytest.raises(ValueError, match=r"\['sumo'\] are external sections"):
        bench.bench_sections(["sumo"], external=False)
    with pytest.raises(ValueError, match="only"):
        bench.bench_sections([])


def test_cli_bench_only(tmp_path, capsys):
    path = tmp_path / "cli.json"
    assert main(["bench", "--quick", "--skip-external", "--only", "env", "--out", str(path)]) == 0
    data = json.loads(path.read_text())
    _check_schema(data, {bench.KEY_ENV, bench.KEY_NULL_ENV, bench.KEY_ENV_OVER_NULL})
    ratio = data["figures"][bench.KEY_ENV_OVER_NULL]
    assert ratio == data["figures"][bench.KEY_ENV] / data["figures"][bench.KEY_NULL_ENV]
    assert main(["bench", "--quick", "--only", "kernal", "--out", str(path)]) == 2
    assert "only: ['kernal']" in capsys.readouterr().err
