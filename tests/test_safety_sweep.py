"""The sweep engine (keys, resume, worker-count invariance, corrupt cells), its statistics, the
safety sweep's draw distribution, and a CI-sized safety sweep on fresh draws (issue 8)."""

from __future__ import annotations

import collections
import csv
import json
import math

import numpy as np
import pytest
from scipy import stats

from cavenv.config import CAVConfig
from cavenv.geometry import Intersection
from cavenv.schedule import build_scenario
from cavftc.eval import safety_sweep, sweep_engine
from cavftc.eval.cli import _parser
from cavftc.eval.safety_sweep import sample_draw
from cavftc.eval.statistics import bootstrap_mean_ci, wilson_interval
from cavftc.eval.sweep_engine import Cell, run_cells

SHORT = CAVConfig.from_yaml("configs/reproduce.yaml").replace(horizon=20.0)  # fault on vehicle 8 at 5 s


def _same(a: list[dict], b: list[dict]) -> bool:
    """Equal result lists, NaN equal to NaN (compared through their JSON text)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_a_cell_key_covers_config_controller_params_seed_and_code(monkeypatch):
    cell = Cell(SHORT, "ftc", 3)
    assert len(cell.key) == 64 and cell.key == Cell(SHORT.replace(), "ftc", 3).key
    others = {Cell(SHORT, "nominal", 3).key, Cell(SHORT, "ftc", 4).key,
              Cell(SHORT.replace(channel={"drop_rate": 0.1, "drop_model": "bernoulli"}), "ftc", 3).key}
    key = cell.key
    assert key not in others and len(others) == 3
    assert Cell(SHORT, "ftc", 3, params={"window": 8.0}).key not in others | {key}
    assert Cell(SHORT, "ftc", 3, params={}).key == key
    monkeypatch.setattr(sweep_engine, "code_fingerprint", lambda: "0" * 64)  # other code
    assert cell.key != key
    for bad in ({"controller": "oracle"}, {"seed": -1}, {"seed": 1.5}, {"params": {"windw": 8.0}}, {"params": 8}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Cell(**{"config": SHORT, "controller": "ftc", "seed": 0, **bad})


def test_results_do_not_depend_on_the_worker_count(tmp_path):
    cells = [Cell(SHORT, "nominal", 688), Cell(SHORT, "ftc", 688), Cell(SHORT, "ftc", 1)]
    one = run_cells(cells, tmp_path / "w1", workers=1)
    two = run_cells(cells, tmp_path / "w2", workers=2)
    assert _same(one, two)
    assert {p.name for p in (tmp_path / "w1" / "cells").iterdir()} == {f"{c.key}.json" for c in cells}
    stored = [json.loads((tmp_path / "w2" / "cells" / f"{c.key}.json").read_text())["metrics"] for c in cells]
    assert _same(stored, one)
    assert one[0]["collisions"] > 0 and one[1]["collisions"] == 0  # the reproduction: FTC avoids the crash
    assert one[1]["detected"] and one[1]["detection_delay_s"] == pytest.approx(0.15, abs=0.011)
    assert one[1]["false_alarms"] == 0


class _Counter:
    """simulate_cell that counts its calls and can fail at call ``fail_at`` (1-based)."""

    def __init__(self, fail_at: int | None = None):
        self.calls, self.fail_at, self.real = 0, fail_at, sweep_engine.simulate_cell

    def __call__(self, cell: Cell) -> dict:
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("killed")
        return self.real(cell)


def test_an_interrupted_sweep_resumes_computing_only_the_missing_cells(tmp_path, monkeypatch):
    cells = [Cell(SHORT, "nominal", s) for s in range(5)]
    folder = tmp_path / "cells"
    first = _Counter(fail_at=3)
    monkeypatch.setattr(sweep_engine, "simulate_cell", first)
    with pytest.raises(RuntimeError, match="killed"):
        run_cells(cells, tmp_path)
    finished = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert sorted(finished) == sorted(f"{c.key}.json" for c in cells[:2])
    rerun = _Counter()
    monkeypatch.setattr(sweep_engine, "simulate_cell", rerun)
    results = run_cells(cells, tmp_path)
    assert rerun.calls == 3  # the two finished cells are not run again, and are untouched
    assert all((folder / name).stat().st_mtime_ns == t for name, t in finished.items())
    (folder / f"{cells[4].key}.json").unlink()
    again = _Counter()
    monkeypatch.setattr(sweep_engine, "simulate_cell", again)
    assert _same(run_cells(cells, tmp_path), results) and again.calls == 1
    done = _Counter()
    monkeypatch.setattr(sweep_engine, "simulate_cell", done)
    assert _same(run_cells(cells + cells[:2], tmp_path), results + results[:2]) and done.calls == 0


def test_a_corrupt_cell_file_is_named_and_recomputed(tmp_path):
    cells = [Cell(SHORT, "nominal", 0), Cell(SHORT, "nominal", 1)]
    results = run_cells(cells, tmp_path)
    for junk in ('{"key": "truncat', "[]", json.dumps({"key": "another", "metrics": {}})):
        path = tmp_path / "cells" / f"{cells[1].key}.json"
        path.write_text(junk)
        with pytest.warns(UserWarning, match=f"{cells[1].key}.json: unreadable cell file"):
            assert _same(run_cells(cells, tmp_path), results)
        assert _same([json.loads(path.read_text())["metrics"]], results[1:])


def test_bad_worker_count_is_refused(tmp_path):
    with pytest.raises(ValueError, match="workers"):
        run_cells([Cell(SHORT, "nominal", 0)], tmp_path, workers=0)


def test_wilson_interval_known_answers():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753279986288926, rel=1e-12)
    z = stats.norm.ppf(0.975)
    for k, n in ((0, 10), (1, 10), (5, 10), (10, 10), (3, 1000), (997, 1000), (0, 1)):
        p = k / n
        closed = ((p + z * z / (2 * n) - z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n),
                  (p + z * z / (2 * n) + z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n))
        ref = stats.binomtest(k, n).proportion_ci(method="wilson")
        assert wilson_interval(k, n) == pytest.approx(closed, abs=1e-12)
        assert wilson_interval(k, n) == pytest.approx((ref.low, ref.high), abs=1e-12)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="k"):
        wilson_interval(11, 10)


def test_bootstrap_mean_interval():
    assert bootstrap_mean_ci([0.0] * 20) == (0.0, 0.0, 0.0)
    assert all(math.isnan(v) for v in bootstrap_mean_ci([]))
    x = np.random.default_rng(1).normal(3.0, 1.0, 400)
    mean, lo, hi = bootstrap_mean_ci(x)
    assert lo < mean < hi and mean == pytest.approx(x.mean())
    assert hi - lo == pytest.approx(2 * 1.96 * x.std() / math.sqrt(len(x)), rel=0.15)  # the normal theory width
    assert bootstrap_mean_ci(x) == (mean, lo, hi)  # seeded


def test_draw_i_does_not_depend_on_how_many_draws_are_run(monkeypatch):
    few = [sample_draw(8, i) for i in range(3)]
    assert few == [sample_draw(8, i) for i in range(10)][:3]
    assert few[0] != sample_draw(9, 0) and few[0] != few[1]
    sampled = []
    monkeypatch.setattr(safety_sweep, "run_cells", lambda cells, *a, **k: sampled.extend(cells) or
                        [{"collisions": 0, "false_alarms": 0, "speeding_s": 0.0, "governor_s": 0.0, "detected": True}
                         for _ in cells])
    monkeypatch.setattr(safety_sweep, "plot_safety", lambda *a: None)
    monkeypatch.setattr(safety_sweep, "write_text", lambda *a: None)
    safety_sweep.run_safety(draws=3, root_seed=8, workers=1)
    assert [(c.config, c.seed) for c in sampled[::3]] == [(d.config(), d.seed) for d in few]
    assert [c.controller for c in sampled] == ["nominal", "ftc", "oracle_brake"] * 3


def test_the_draw_distribution_stays_in_its_ranges():
    draws = [sample_draw(8, i) for i in range(500)]
    counts = collections.Counter(d.kind for d in draws)
    for kind, p in zip(safety_sweep.KINDS, safety_sweep.KIND_PROBS, strict=True):
        assert abs(counts[kind] - 500 * p) < 5 * math.sqrt(500 * p * (1 - p)), (kind, counts)
    for attr, values in (("plant", ("paper", "reproduce")), ("demand", ("batch", "poisson")),
                         ("channel", ("ideal", "lossy"))):
        share = sum(getattr(d, attr) == values[0] for d in draws) / 500
        assert set(getattr(d, attr) for d in draws) == set(values) and abs(share - 0.5) < 0.1, attr
    for d in draws:
        cfg = d.config()
        assert 0 <= d.seed < 2 ** 31 and cfg.vehicle.limits and cfg.max_delta_r == 10_000.0
        assert cfg.vehicle.kp == (1.0 if d.plant == "paper" else 0.25)
        assert cfg.vehicle.kd == (2.0 if d.plant == "paper" else 1.0)
        if d.demand == "poisson":
            assert cfg.demand.mode == "poisson" and cfg.demand.n_max == 256 and 0.05 <= d.rate <= 0.3
            assert cfg.horizon == 300.0 and d.batch == 0
        else:
            assert cfg.demand.mode == "batch" and cfg.demand.n_min == cfg.demand.n_max == d.batch == d.vehicles
            assert 10 <= d.batch <= 40 and cfg.horizon == 100.0
        if d.channel == "lossy":
            ch = cfg.channel
            assert ch.drop_model == "bernoulli" and ch.drop_rate == d.drop_rate and 0.0 <= d.drop_rate <= 0.3
            assert ch.delay == d.delay in safety_sweep.DELAYS and ch.beacon_period == 0.1
            assert cfg.noise.process_accel == 0.02 and cfg.noise.position == cfg.noise.speed == 0.01
            assert cfg.diagnosis.threshold == 0.2
        else:
            assert cfg.channel_ideal and cfg.noise.process_accel == 0.0 and cfg.diagnosis.threshold == 0.1
        if d.kind == "none":
            assert cfg.faults == () and d.vehicle == -1
            continue
        (fc,) = cfg.faults
        assert (fc.kind, fc.vehicle, fc.onset) == (d.kind, d.vehicle, d.onset) and 0 <= d.vehicle < d.vehicles
        if d.kind in ("bias", "ramp"):
            assert -2.0 <= d.magnitude <= 1.0 and abs(d.magnitude) >= 0.05 and fc.magnitude == d.magnitude
        elif d.kind == "loss_of_effectiveness":
            assert 0.2 <= d.magnitude <= 1.0 and fc.magnitude == d.magnitude
        elif d.kind == "sensor_bias":
            assert -5.0 <= d.magnitude <= 5.0 and abs(d.magnitude) >= 0.5 and fc.magnitude == d.magnitude
        else:
            assert math.isnan(d.magnitude)
        assert (1.0 <= d.duration <= 10.0 and fc.duration == d.duration) if d.kind == "ramp" \
            else math.isnan(d.duration)
    signs = [d.magnitude > 0 for d in draws if d.kind in ("bias", "ramp")]
    assert 0.2 < np.mean(signs) < 0.47  # U(-2, 1): a third positive
    batches = [d.batch for d in draws if d.demand == "batch"]
    assert min(batches) == 10 and max(batches) == 40  # U{10, ..., 40}: both ends in 250 draws
    for d in draws[:60]:  # the onset: 2-15 s after the faulty vehicle enters
        if d.kind != "none":
            cfg = d.config(with_fault=False)
            sc = build_scenario(cfg, Intersection(cfg.intersection), np.random.default_rng(d.seed))
            assert sc.present[d.vehicle] and sc.n_present == d.vehicles
            assert 2.0 <= d.onset - sc.start_step[d.vehicle] * cfg.dt <= 15.0


def test_the_cli_has_a_safety_command_with_the_documented_defaults():
    args = _parser().parse_args(["safety"])
    assert (args.draws, args.root_seed, args.workers, str(args.out)) == (1000, 4242, 2, "out/safety")
    assert safety_sweep.ROOT_SEED == 4242 and safety_sweep.HELD_OUT_ROOT_SEED == 20261218


# ---------------------------------------------------------------- the CI-sized sweep (12 draws, root seed 8)
@pytest.fixture(scope="module")
def ci_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("safety")
    return out, safety_sweep.run_safety(draws=12, root_seed=8, out_dir=out, workers=2)


def test_ci_sweep_writes_its_tables_and_figure(ci_sweep):
    out, result = ci_sweep
    for name in ("summary.md", "summary.csv", "draws.csv", "safety.png"):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader((out / "draws.csv").open()))
    assert [int(r["index"]) for r in rows] == list(range(12)) and len(list((out / "cells").iterdir())) == 36
    summary = {r["group"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert list(summary) == list(safety_sweep.GROUPS)
    assert sum(int(summary[g]["draws"]) for g in ("ideal, no stop", "lossy, no stop", "stop, ideal", "stop, lossy",
                                                  "sensor bias")) == 12


def test_ci_sweep_ftc_never_collides_where_nominal_does_not(ci_sweep):
    worse = [r["index"] for r in ci_sweep[1]["draws"]
             if r["kind"] != "stop" and r["ftc_collisions"] > 0 and r["nominal_collisions"] == 0]
    assert worse == []


def test_ci_sweep_nobody_speeds_and_nobody_brakes_past_the_limit(ci_sweep):
    """The governor makes speeding impossible (cavenv.vehicle_limits), for every controller; and no
    controller, the oracle included, brakes a car harder than b_max.  The recorded deceleration
    includes the process noise of the lossy draws, a disturbance outside the actuator: there it may
    exceed b_max by 5 standard deviations of the noise's speed change per step (q / sqrt(dt))."""
    noisy = 0
    for r in ci_sweep[1]["draws"]:
        cfg = sample_draw(8, r["index"]).config()
        allowance = 5.0 * cfg.noise.process_accel / np.sqrt(cfg.dt) + 1e-9
        noisy += allowance > 1e-9
        for c in safety_sweep.CONTROLLERS:
            assert r[f"{c}_speeding_s"] == 0.0, (r["index"], c)
            assert r[f"{c}_max_decel_mps2"] <= cfg.vehicle.max_brake + allowance, (r["index"], c)
    assert 0 < noisy < len(ci_sweep[1]["draws"])  # both kinds of draws are checked


def test_ci_sweep_has_no_false_alarms(ci_sweep):
    alarms = {(r["index"], c): r[f"{c}_false_alarms"] for r in ci_sweep[1]["draws"] for c in ("nominal", "ftc")
              if r[f"{c}_false_alarms"] > 0}
    assert alarms == {}
