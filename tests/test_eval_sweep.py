"""``cavftc eval`` and the sweep engine under it: backends and worker counts give the same episodes,
a killed sweep resumes without recomputing finished cells, episodes.parquet round-trips, the eval
config refuses bad input naming the field, the tables' statistics, and the CLI end to end."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CountingSimulateCell, same_values

from cavenv.config import CAVConfig
from cavftc.controllers import registry
from cavftc.eval import eval_sweep, sweep_engine
from cavftc.eval.cli import main
from cavftc.eval.eval_sweep import EvalConfig, paired_rows, summary_markdown, summary_rows
from cavftc.eval.statistics import wilson_interval
from cavftc.eval.sweep_engine import Cell, episode_rows, read_episodes, run_cells, write_episodes

ROOT = Path(__file__).resolve().parent.parent
REPRODUCE = str(ROOT / "configs" / "reproduce.yaml")
SHORT = CAVConfig.from_yaml(REPRODUCE).replace(horizon=20.0)  # fault on vehicle 8 at 5 s


def _cells() -> list[Cell]:
    """A few cells of different controllers, seeds and a noise-only variation."""
    return [Cell(SHORT, "nominal", 688, scenario="repro"), Cell(SHORT, "ftc", 688, scenario="repro"),
            Cell(SHORT, "local", 3, scenario="repro", overrides={"horizon": 20.0}),
            Cell(SHORT.replace(faults=[]), "fixed_theta", 1, scenario="free")]


# ---------------------------------------------------------------------- engine: backends
@pytest.fixture(scope="module")
def one_worker(tmp_path_factory) -> tuple[list[Cell], list[dict], Path]:
    out = tmp_path_factory.mktemp("w1")
    cells = _cells()
    return cells, run_cells(cells, out, workers=1), out


def test_one_and_two_local_workers_give_identical_episodes(one_worker, tmp_path):
    cells, one, out1 = one_worker
    two = run_cells(cells, tmp_path, workers=2)
    assert same_values(one, two)
    assert same_values(read_episodes(out1 / "episodes.parquet"), read_episodes(tmp_path / "episodes.parquet"))
    assert one[0]["collisions"] > 0 and one[1]["collisions"] == 0  # the reproduction: the FTC avoids the crash


def test_the_ray_backend_gives_the_same_episodes(one_worker, tmp_path):
    ray = pytest.importorskip("ray", reason="the optional extra 'ray' is not installed (pip install -e '.[ray]')")
    cells, one, _ = one_worker
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        got = run_cells(cells, tmp_path, backend="ray")
        assert ray.is_initialized()  # a runtime the caller started is left running
    finally:
        ray.shutdown()
    assert same_values(one, got)
    stored = [json.loads((tmp_path / "cells" / f"{c.key}.json").read_text())["metrics"] for c in cells]
    assert same_values(stored, one)  # the driver wrote the cell files


class _FakeRay:
    """Enough of Ray's API, run in this process, to check how the engine starts and stops it."""

    def __init__(self, fail_on: int | None = None):
        self.inits, self.shutdowns, self.cancelled, self.fail_on, self._on = [], 0, 0, fail_on, False

    def is_initialized(self):
        return self._on

    def init(self, **kwargs):
        self.inits.append(kwargs)
        self._on = True

    def shutdown(self):
        self.shutdowns += 1
        self._on = False

    def remote(self, **options):
        assert options["num_cpus"] == 1
        fake = self

        class Task:
            def __init__(self, fn):
                self.fn = fn

            def remote(self, cell):
                return ("ref", cell.seed, self.fn, cell)

        def wrap(fn):
            fake.options = options
            return Task(fn)
        return wrap

    def wait(self, refs, num_returns):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        if ref[1] == self.fail_on:
            raise RuntimeError("task failed")
        return ref[2](ref[3])

    def cancel(self, ref):
        self.cancelled += 1


def test_the_engine_starts_a_local_ray_or_joins_a_cluster_and_stops_what_it_started(tmp_path, monkeypatch):
    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(sweep_engine, "simulate_cell", lambda cell: {"collisions": 0, "seed": cell.seed})
    cells = [Cell(SHORT, "nominal", s) for s in range(3)]
    got = run_cells(cells, tmp_path / "a", workers=3, backend="ray")
    assert got == [{"collisions": 0, "seed": s} for s in range(3)]
    (kwargs,) = fake.inits
    assert kwargs["num_cpus"] == 3 and "address" not in kwargs and fake.shutdowns == 1
    assert kwargs["runtime_env"]["env_vars"] == dict.fromkeys(sweep_engine._ONE_THREAD, "1")
    run_cells(cells, tmp_path / "b", backend="ray", address="ray://head:10001")
    assert fake.inits[1]["address"] == "ray://head:10001" and "num_cpus" not in fake.inits[1]
    failing = _FakeRay(fail_on=1)
    monkeypatch.setitem(sys.modules, "ray", failing)
    with pytest.raises(RuntimeError, match="task failed"):
        run_cells(cells, tmp_path / "c", backend="ray")
    assert failing.shutdowns == 1 and failing.cancelled == 1  # the one still pending
    assert (tmp_path / "c" / "cells" / f"{cells[0].key}.json").exists()  # finished before the failure: kept


def test_a_missing_ray_extra_and_bad_backend_arguments_are_refused(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[ray\]'"):
        run_cells([Cell(SHORT, "nominal", 0)], tmp_path, backend="ray")
    for kwargs, field in (({"backend": "dask"}, "backend"), ({"address": "auto"}, "address"),
                          ({"backend": "ray", "address": ""}, "address"), ({"workers": 0}, "workers")):
        with pytest.raises(ValueError, match=field):
            run_cells([Cell(SHORT, "nominal", 0)], tmp_path, **kwargs)


def test_labels_are_not_part_of_the_key():
    a = Cell(SHORT, "nominal", 0, scenario="a", overrides={"horizon": 20.0})
    b = Cell(SHORT, "nominal", 0)
    assert a.key == b.key and a == b and a.overrides == '{"horizon": 20.0}'
    for bad in ({"scenario": 3}, {"overrides": 3}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Cell(SHORT, "nominal", 0, **bad)


# ---------------------------------------------------------------------- engine: resume
_KILLED_SWEEP = """
import sys
from cavenv.config import CAVConfig
from cavftc.eval.sweep_engine import Cell, run_cells
cfg = CAVConfig.from_yaml(sys.argv[1]).replace(horizon=12.0)
run_cells([Cell(cfg, "ftc", s) for s in range(int(sys.argv[3]))], sys.argv[2], workers=2)
"""


def test_a_killed_sweep_resumes_without_recomputing_finished_cells(tmp_path, monkeypatch):
    n = 6
    cells = [Cell(SHORT.replace(horizon=12.0), "ftc", s) for s in range(n)]
    folder = tmp_path / "cells"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SWEEP, REPRODUCE, str(tmp_path), str(n)],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if folder.exists() and len(list(folder.glob("*.json"))) >= 2:
                break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its pool workers, mid-way
        proc.wait()
    finished = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.json")}
    assert 2 <= len(finished) < n, "the sweep was not caught mid-way"
    assert not (tmp_path / "episodes.parquet").exists()
    counter = CountingSimulateCell()
    monkeypatch.setattr(sweep_engine, "simulate_cell", counter)
    resumed = run_cells(cells, tmp_path)
    assert counter.calls == n - len(finished)  # only the missing cells ran
    assert all((folder / name).stat().st_mtime_ns == t for name, t in finished.items())
    monkeypatch.undo()
    stored = [json.loads((folder / f"{c.key}.json").read_text())["metrics"] for c in cells]
    assert same_values(resumed, stored)
    before = next(k for k, c in enumerate(cells) if f"{c.key}.json" in finished)
    after = next(k for k, c in enumerate(cells) if f"{c.key}.json" not in finished)
    fresh = run_cells([cells[before], cells[after]], tmp_path / "fresh")
    assert same_values(fresh, [resumed[before], resumed[after]])  # as an uninterrupted sweep gives them
    assert len(read_episodes(tmp_path / "episodes.parquet")) == n


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process parents from Linux's /proc")
def _workers(pid: int) -> list[int]:
    out = []
    for c in _children(pid):
        try:
            if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text():
                out.append(c)
        except OSError:
            continue
    return out


@pytest.mark.parametrize("when", ["running", "starting"])
def test_the_workers_of_a_killed_sweep_exit(tmp_path, when):
    # only the sweep's own process is killed (as `kill PID` or the OOM killer does), not its process group: nobody
    # stops the pool, and the workers must see it and go instead of waiting for work forever; "starting": killed
    # as soon as both workers exist, while they still import (handed to another parent before their first look)
    n = 40
    folder = tmp_path / "cells"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_SWEEP, REPRODUCE, str(tmp_path), str(n)],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if when == "starting" and len(_workers(proc.pid)) == 2:
                break
            if when == "running" and folder.exists() and list(folder.glob("*.json")):
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        workers += _workers(proc.pid)
        assert len(workers) == 2
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 10 * sweep_engine.ORPHAN_POLL + 5
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "a worker outlived its sweep"
    finally:
        proc.kill()
        proc.wait()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    assert len(list(folder.glob("*.json"))) < n  # caught mid-way


def test_a_controller_that_raises_stops_the_sweep_and_the_rerun_finishes_it(tmp_path, monkeypatch):
    k = 3

    class Failing:
        name, runs = "flaky", 0

        def reset(self, config, seed=None):
            Failing.runs += 1
            if Failing.runs > k:
                raise RuntimeError("controller failed")

        def act(self, obs):
            return np.zeros((obs.X.shape[0], 2))

    monkeypatch.setitem(registry.FACTORIES, "flaky", Failing)
    cells = [Cell(SHORT, "flaky", s) for s in range(5)]
    with pytest.raises(RuntimeError, match="controller failed"):
        run_cells(cells, tmp_path)
    assert len(list((tmp_path / "cells").glob("*.json"))) == k
    Failing.runs = -100  # works again
    counter = CountingSimulateCell()
    monkeypatch.setattr(sweep_engine, "simulate_cell", counter)
    run_cells(cells, tmp_path)
    assert counter.calls == 5 - k


# ---------------------------------------------------------------------- engine: Parquet
def test_the_episode_table_round_trips(one_worker):
    cells, results, out = one_worker
    path = out / "episodes.parquet"
    rows = read_episodes(path)
    assert same_values(rows, episode_rows(cells, results))
    assert [r["key"] for r in rows] == [c.key for c in cells] and rows[2]["overrides"] == '{"horizon": 20.0}'
    assert rows[0]["scenario_seed"] is None and rows[3]["scenario"] == "free"
    assert rows[0]["metric_controller"] == results[0]["controller"]  # summarize's own name, renamed
    assert rows[3]["detected"] is None and rows[0]["detected"] in (True, False)
    assert math.isnan(rows[3]["detection_delay_s"])
    assert not list(out.glob(".*.tmp"))


def test_the_episode_table_takes_the_union_of_the_metrics(tmp_path):
    cells = [Cell(SHORT, "nominal", 0), Cell(SHORT, "ftc", 1, scenario_seed=7)]
    results = [{"a": 1.5, "flag": True}, {"a": math.inf, "b": 2}]
    rows = read_episodes(write_episodes(tmp_path / "e.parquet", cells, results))
    assert rows[0]["b"] is None and rows[1]["flag"] is None and rows[1]["a"] == math.inf
    assert rows[1]["scenario_seed"] == 7 and rows[0]["controller"] == "nominal"
    with pytest.raises(ValueError, match="mixed"):
        write_episodes(tmp_path / "bad.parquet", cells, [{"mixed": "text"}, {"mixed": 1.0}])
    assert read_episodes(write_episodes(tmp_path / "empty.parquet", [], [])) == []


# ---------------------------------------------------------------------- the eval config
def _spec(**changes) -> dict:
    spec = {"base": REPRODUCE, "overrides": {"horizon": 10.0}, "controllers": ["nominal", "local"], "seeds": 2,
            "root_seed": 5, "scenarios": [{"name": "fault_free", "fault": "none"},
                                          {"name": "bias", "fault": {"vehicle": 8, "onset": 2.0, "magnitude": -0.9},
                                           "vary": {"parameter": "fault.magnitude", "values": [-0.9, -2.0]}}]}
    spec.update(changes)
    return spec


def test_scenarios_families_and_seeds():
    ecfg = EvalConfig.from_dict(_spec(scenarios=[
        {"name": "free", "fault": None},
        {"name": "rate", "overrides": {"demand": {"mode": "poisson", "n_max": 20}}, "vary": {
            "parameter": "demand.rate", "values": [0.05, 0.1]}},
        {"name": "mag", "fault": {"vehicle": 8, "onset": 2.0, "magnitude": -0.9},
         "vary": {"parameter": "fault.magnitude", "values": [-0.9, -2.0]}},
        {"name": "light", "overrides": {"scheduler": {"kind": "fixed_time"}}},
        {"name": "lossy", "fault": [{"vehicle": 1, "kind": "stop"}, {"vehicle": 2}],
         "overrides": {"channel": {"drop_model": "bernoulli", "drop_rate": 0.2}, "diagnosis": {"estimator": "kalman"}}},
    ]))
    names = [sc.name for sc in ecfg.scenarios]
    assert names == ["free", "rate[demand.rate=0.05]", "rate[demand.rate=0.1]", "mag[fault.magnitude=-0.9]",
                     "mag[fault.magnitude=-2.0]", "light", "lossy"]
    free, r1, r2, m1, m2, light, lossy = ecfg.scenarios
    assert light.config.scheduler.kind == "fixed_time" and free.config.scheduler.kind == "fcfs"
    assert free.config.faults == () and free.config.horizon == 10.0 and free.config.vehicle.kp == 0.25  # the base
    assert (r1.config.demand.rate, r2.config.demand.rate, r2.config.demand.mode) == (0.05, 0.1, "poisson")
    assert r1.config.faults == SHORT.faults and r1.family == "rate" and r1.parameter == "demand.rate"
    assert m2.config.faults[0].magnitude == -2.0 and m2.value == -2.0 and m2.config.faults[0].onset == 2.0
    assert [f.kind for f in lossy.config.faults] == ["stop", "bias"] and lossy.config.channel.drop_rate == 0.2
    assert lossy.config.diagnosis.estimator == "kalman" and lossy.family is None
    assert json.loads(m2.overrides)["faults"][0]["magnitude"] == -2.0
    seeds = ecfg.episode_seeds
    assert len(seeds) == 2 and seeds == EvalConfig.from_dict(_spec(seeds=5)).episode_seeds[:2]
    assert seeds != EvalConfig.from_dict(_spec(root_seed=6)).episode_seeds[:2]
    cells = ecfg.cells()
    assert len(cells) == 7 * 2 * 2 and [c.seed for c in cells[:4]] == seeds * 2
    assert [c.controller for c in cells[:4]] == ["nominal", "nominal", "local", "local"]
    assert cells[5].scenario == "rate[demand.rate=0.05]"


def test_every_scenario_runs_on_every_plant_and_the_plant_keys_only_highway_cells():
    ecfg = EvalConfig.from_dict(_spec(plants=["kernel", "highway"]))
    names = [sc.name for sc in ecfg.scenarios]
    assert names == ["fault_free", "bias[fault.magnitude=-0.9]", "bias[fault.magnitude=-2.0]",
                     "fault_free@highway", "bias@highway[fault.magnitude=-0.9]", "bias@highway[fault.magnitude=-2.0]"]
    assert [sc.plant for sc in ecfg.scenarios] == ["kernel"] * 3 + ["highway"] * 3
    assert {sc.family for sc in ecfg.scenarios} == {None, "bias", "bias@highway"}
    for a, b in zip(ecfg.scenarios[:3], ecfg.scenarios[3:], strict=True):
        assert a.config == b.config and a.overrides == b.overrides
    cells = ecfg.cells()
    assert [c.plant for c in cells] == ["kernel"] * (len(cells) // 2) + ["highway"] * (len(cells) // 2)
    kernel, highway = cells[0], cells[len(cells) // 2]
    assert (kernel.config, kernel.controller, kernel.seed) == (highway.config, highway.controller, highway.seed)
    assert kernel.key != highway.key
    # a kernel cell is the plain cell of its config, controller and seed
    assert kernel.controller == "nominal" and kernel.key == Cell(kernel.config, "nominal", kernel.seed).key
    assert EvalConfig.from_dict(_spec()).cells()[0].key == kernel.key
    # a single plant names nothing, and is the plant its cells run on
    alone = EvalConfig.from_dict(_spec(plants=["highway"]))
    assert [sc.name for sc in alone.scenarios] == names[:3]
    assert {sc.plant for sc in alone.scenarios} == {c.plant for c in alone.cells()} == {"highway"}
    with pytest.raises(ValueError, match=r"plant: 'vissim' is not one of \['kernel', 'highway', 'sumo'\]"):
        Cell(kernel.config, "nominal", 0, plant="vissim")


def test_a_sumo_plant_runs_the_nominal_row_of_fault_free_poisson_scenarios_with_its_own_key():
    spec = _spec(overrides={"horizon": 10.0, "demand": {"mode": "poisson", "rate": 0.05, "n_max": 20}},
                 scenarios=[{"name": "light", "fault": "none", "overrides": {"scheduler": {"kind": "fixed_time"}}}],
                 plants=["kernel", "sumo"])
    ecfg = EvalConfig.from_dict(spec)
    assert [sc.name for sc in ecfg.scenarios] == ["light", "light@sumo"]
    assert ecfg.controllers_of(ecfg.scenarios[0]) == ("nominal", "local")
    assert ecfg.controllers_of(ecfg.scenarios[1]) == ("nominal",)  # SUMO's drivers: no set-point controller
    cells = ecfg.cells()
    kernel, sumo = cells[0], [c for c in cells if c.plant == "sumo"][0]
    assert (kernel.config, kernel.seed) == (sumo.config, sumo.seed) and kernel.key != sumo.key


def test_a_later_base_file_changes_only_its_keys(tmp_path):
    (tmp_path / "more.yaml").write_text("vehicle:\n  kd: 1.5\nhorizon: 30.0\n")
    ecfg = EvalConfig.from_dict(_spec(base=[REPRODUCE, "more.yaml"], overrides=None), folder=tmp_path)
    assert (ecfg.base.vehicle.kp, ecfg.base.vehicle.kd, ecfg.base.horizon) == (0.25, 1.5, 30.0)
    assert EvalConfig.from_dict(_spec(base=None, overrides=None)).base == CAVConfig()


@pytest.mark.parametrize(("changes", "message"), [
    ({"seed": 3}, r"eval config: unknown key\(s\) \['seed'\]"),
    ({"seeds": 0}, r"seeds: 0; expected an integer >= 1"),
    ({"seeds": "3"}, r"seeds: '3'"),
    ({"root_seed": -1}, r"root_seed: -1"),
    ({"controllers": ["nominal", "cbf"]}, r"controllers\[1\]: 'cbf' is not one of"),
    ({"controllers": ["nominal", "nominal"]}, r"controllers\[1\]: 'nominal' is listed twice"),
    ({"controllers": "nominal"}, r"controllers: expected a non-empty list"),
    ({"baseline": "ftc"}, r"baseline: 'ftc' is not one of the controllers"),
    ({"metrics": ["J", "Jay"]}, r"metrics\[1\]: 'Jay' is not one of"),
    ({"confidence": 1.5}, r"confidence: 1.5"),
    ({"description": 3}, r"description: expected a string"),
    ({"base": "missing.yaml"}, r"base: .*missing.yaml: No such file"),
    ({"base": 3}, r"base: expected a YAML file name"),
    ({"overrides": {"horizon": -1.0}}, r"overrides: horizon: -1.0 s is out of range"),
    ({"overrides": {"channel": {"drop_rat": 0.1}}}, r"overrides: channel: unknown key\(s\) \['drop_rat'\]"),
    ({"scenarios": []}, r"scenarios: expected a non-empty list"),
    ({"scenarios": [{"name": "a b"}]}, r"scenarios\[0\].name: 'a b'"),
    ({"scenarios": [{"name": "a", "faults": []}]}, r"scenarios\[0\]: unknown key\(s\) \['faults'\]"),
    ({"scenarios": [{"name": "a"}, {"name": "a"}]}, r"scenarios: the name 'a' is used twice"),
    ({"scenarios": [{"name": "a", "fault": {"vehicle": 8, "magnitude": 99.0}}]},
     r"scenarios\[0\]: faults\[0\].magnitude: 99.0"),
    ({"scenarios": [{"name": "a", "fault": {"vehicle": 8, "kind": "leak"}}]}, r"scenarios\[0\]: faults\[0\].kind"),
    ({"scenarios": [{"name": "a", "fault": 3}]}, r"scenarios\[0\].fault: expected a fault entry"),
    ({"scenarios": [{"name": "a", "fault": "none", "overrides": {"faults": []}}]},
     r"scenarios\[0\].fault: give the faults either"),
    ({"scenarios": [{"name": "a", "overrides": {"demand": {"rate": -0.1}}}]}, r"scenarios\[0\]: demand.rate: -0.1"),
    ({"scenarios": [{"name": "a", "vary": {"parameter": "demand.rate", "values": [0.1]}}]},
     r"scenarios\[0\].vary.values: expected a list of at least two"),
    ({"scenarios": [{"name": "a", "vary": {"parameter": "demand.rate"}}]}, r"scenarios\[0\].vary: expected"),
    ({"scenarios": [{"name": "a", "vary": {"parameter": "demand.rat", "values": [0.1, 0.2]}}]},
     r"scenarios\[0\] \(demand.rat = 0.1\): demand: unknown key\(s\) \['rat'\]"),
    ({"scenarios": [{"name": "a", "vary": {"parameter": "demand.rate", "values": [0.1, 5.0]}}]},
     r"scenarios\[0\] \(demand.rate = 5.0\): demand.rate: 5.0"),
    ({"scenarios": [{"name": "a", "fault": "none", "vary": {"parameter": "fault.onset", "values": [1.0, 2.0]}}]},
     r"scenarios\[0\].vary.parameter: 'fault.onset' needs exactly one fault"),
    ({"seeds": [], "root_seed": None}, r"seeds: an empty list"),
    ({"seeds": [3, -1]}, r"seeds\[1\]: -1; expected an integer >= 0"),
    ({"seeds": [3, 3]}, r"seeds\[1\]: 3 is listed twice"),
    ({"seeds": [3]}, r"root_seed: not used with an explicit list"),
    ({"plants": ["kernel", "vissim"]}, r"plants\[1\]: 'vissim' is not one of \['kernel', 'highway', 'sumo'\]"),
    ({"plants": ["kernel", "sumo"]}, r"scenarios\[0\]: the sumo plant runs fault-free Poisson demand only .* 0 "
                                     r"fault\(s\) and demand.mode 'batch'"),
    ({"plants": ["sumo"], "baseline": "local"}, r"baseline: 'local'; an eval on the sumo plant needs the baseline"),
    ({"curves": [{"name": "c", "x": "J", "y": "J", "families": ["bias"], "webster": "bias"}]},
     r"curves\[0\].webster: Webster's delay is drawn on x: throughput_veh_per_min"),
    ({"curves": [{"name": "c", "x": "throughput_veh_per_min", "y": "delay_s_per_veh", "families": ["bias"],
                  "webster": "bias"}]}, r"curves\[0\].webster: family 'bias' is not a fixed-time light's"),
    ({"plants": "highway"}, r"plants: expected a non-empty list"),
    ({"plants": ["highway", "highway"]}, r"plants\[1\]: 'highway' is listed twice"),
    ({"curves": {}}, r"curves: expected a list"),
    ({"curves": [{"name": "c", "x": "J", "y": "J", "families": ["bias"], "color": 1}]},
     r"curves\[0\]: unknown key\(s\) \['color'\]"),
    ({"curves": [{"name": "c", "x": "J", "families": ["bias"]}]}, r"curves\[0\].y: missing"),
    ({"curves": [{"name": "c", "x": "Jay", "y": "J", "families": ["bias"]}]}, r"curves\[0\].x: 'Jay' is not one of"),
    ({"curves": [{"name": "c", "x": "J", "y": "J", "families": ["fault_free"]}]},
     r"curves\[0\].families\[0\]: 'fault_free' is not one of \['bias'\]"),
    ({"curves": [{"name": "c", "x": "J", "y": "J", "families": ["bias"], "controllers": ["ftc"]}]},
     r"curves\[0\].controllers\[0\]: 'ftc' is not one of"),
    ({"curves": [{"name": "c", "x": "J", "y": "J", "families": ["bias"]}] * 2}, r"curves\[1\].name: 'c'"),
    ({"scenarios": [{"name": "a", "vary": {"parameter": "horizon.x", "values": [1.0, 2.0]}}]},
     r"scenarios\[0\] \(horizon.x = 1.0\): horizon: expected a number"),
])
def test_the_eval_config_refuses_bad_input_naming_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        EvalConfig.from_dict(_spec(**changes))


def test_missing_keys_and_bad_files_are_named(tmp_path):
    for key in ("scenarios", "controllers", "seeds", "root_seed"):
        spec = _spec()
        del spec[key]
        with pytest.raises(ValueError, match=f"{key}: missing"):
            EvalConfig.from_dict(spec)
    with pytest.raises(ValueError, match="expected a mapping"):
        EvalConfig.from_dict([1])
    bad = tmp_path / "bad.yaml"
    bad.write_text("seeds: [1\n")
    with pytest.raises(ValueError, match="bad.yaml: not valid YAML"):
        EvalConfig.from_yaml(bad)
    with pytest.raises(ValueError, match="nowhere.yaml: No such file"):
        EvalConfig.from_yaml(tmp_path / "nowhere.yaml")


def test_the_presets_load():
    schedulers = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "schedulers.yaml")
    assert {sc.config.scheduler.kind for sc in schedulers.scenarios} == {"fcfs", "fixed_time", "all_way_stop"}
    assert schedulers.curves[0].x == "throughput_veh_per_min" and schedulers.curves[0].y == "delay_s_per_veh"
    assert schedulers.plants == ("kernel", "sumo") and schedulers.curves[0].webster == "fixed_time"
    for sc in schedulers.scenarios:  # steady state: a warm-up of two of the light's longest cycles, ten analysed
        cfg = sc.config
        assert cfg.warmup >= 2 * 120.0 and cfg.horizon - cfg.warmup >= 10 * 120.0 and not cfg.faults
        assert cfg.demand.n_max >= 4 * cfg.demand.rate * cfg.horizon * 1.1  # no arrival cut off by the cap
    quick = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "quick.yaml")
    assert {"nominal", "ftc"} <= set(quick.controllers) and quick.seeds <= 10 and len(quick.cells()) <= 280
    compare = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "compare.yaml")
    assert {"nominal", "ftc", "learned"} <= set(compare.controllers)
    assert compare.root_seed != 20261215  # not the training run's root seed
    kinds = {(sc.config.faults[0].kind, sc.config.faults[0].magnitude) if sc.config.faults else None
             for sc in quick.scenarios}
    assert {None, ("stop", -0.5), ("bias", -4.0), ("bias", -0.9)} <= kinds
    example = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "highway_example.yaml")
    assert example.episode_seeds == [688] and example.root_seed is None and example.seeds == 1
    assert example.scenarios[0].config.faults[0].magnitude == -0.9  # configs/reproduce.yaml's fault
    highway = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "highway.yaml")
    assert highway.plants == ("kernel", "highway") and highway.root_seed == compare.root_seed
    assert {"nominal", "ftc", "cbf_qp", "learned", "oracle_brake"} <= set(highway.controllers)
    full = EvalConfig.from_yaml(ROOT / "configs" / "eval" / "full.yaml")
    assert full.seeds >= 100 and len(full.scenarios) > len(quick.scenarios)
    assert {"nominal", "local", "fixed_theta", "ftc_paper", "ftc", "oracle_ftc", "cbf_qp"} <= set(full.controllers)


# ---------------------------------------------------------------------- statistics of the tables
def test_summary_and_paired_rows_known_answers():
    ecfg = EvalConfig.from_dict(_spec(seeds=4, scenarios=[{"name": "s", "fault": "none"}],
                                      metrics=["min_distance_m", "energy_per_vehicle_kJ"]))

    def run(collisions, dist, energy):
        return {"collisions": collisions, "min_distance_m": dist, "energy_kJ": energy, "vehicles": 10}

    nominal = [run(0, math.inf, 100.0), run(2, 3.0, 200.0), run(0, 4.0, 300.0), run(1, 5.0, 400.0)]
    local = [run(0, 3.5, 100.0), run(0, 3.0, 150.0), run(0, 4.5, 300.0), run(1, 5.0, 400.0)]
    rows = summary_rows(ecfg, nominal + local)
    assert [r["controller"] for r in rows] == ["nominal", "local"]
    r = rows[0]
    assert (r["episodes"], r["episodes_with_collision"], r["collision_rate"]) == (4, 2, 0.5)
    assert (r["collision_rate_lo"], r["collision_rate_hi"]) == wilson_interval(2, 4)
    assert r["min_distance_m"] == 4.0 and r["min_distance_m_n"] == 3  # inf left out
    assert r["energy_per_vehicle_kJ"] == 25.0 and r["energy_per_vehicle_kJ_lo"] < 25.0 < r["energy_per_vehicle_kJ_hi"]
    (p,) = paired_rows(ecfg, nominal + local)
    assert (p["controller"], p["baseline"], p["pairs"]) == ("local", "nominal", 4)
    assert p["collision_rate_diff"] == -0.25 and p["min_distance_m_diff_n"] == 3
    assert p["min_distance_m_diff"] == pytest.approx(0.5 / 3)
    assert p["energy_per_vehicle_kJ_diff"] == pytest.approx(-1.25)
    assert eval_sweep.format_interval(1.0, 0.5, 2.0) == "1 [0.5, 2]"
    assert eval_sweep.format_interval(math.nan, math.nan, math.nan) == "—"
    assert eval_sweep.format_interval(0.0, 0.0, 0.0) == "0"



def test_the_capacity_is_the_largest_throughput_of_the_saturated_points_known_answers():
    """capacity_rows: offered demand = rate x 4 approaches x 60 [veh/min]; saturated points fall more than 5 %
    short of it; the capacity is the largest mean throughput among them, or "not reached" (the largest of all)."""
    ecfg = EvalConfig.from_dict(_spec(seeds=2, controllers=["nominal"], metrics=["throughput_veh_per_min"], scenarios=[
        {"name": "q", "fault": "none", "overrides": {"demand": {"mode": "poisson", "n_max": 20}},
         "vary": {"parameter": "demand.rate", "values": [0.05, 0.1, 0.2]}},
        {"name": "free", "fault": "none"}]))

    def runs(throughput):
        return [{"collisions": 0, "throughput_veh_per_min": x} for x in throughput]

    # offered 12, 24 and 48 veh/min: 11.9 is within 5 % of 12; 20 and 21 are short of 24 (saturated);
    # 30 and 32 short of 48; the fault-free scenario has no demand rate and is left out
    rows = summary_rows(ecfg, runs([11.8, 12.0]) + runs([20.0, 22.0]) + runs([30.0, 32.0]) + runs([5.0, 5.0]))
    (cap,) = eval_sweep.capacity_rows(ecfg, rows)
    assert cap["reached"] and cap["saturated_points"] == 2 and cap["points"] == 3
    assert cap["capacity_veh_per_min"] == 31.0 and cap["at_demand_rate"] == 0.2 and cap["offered_veh_per_min"] == 48.0
    assert cap["capacity_lo"] <= 31.0 <= cap["capacity_hi"]
    assert "31 [" in eval_sweep.capacity_markdown([cap])
    # nothing saturated: the largest throughput, flagged as a lower bound
    rows = summary_rows(ecfg, runs([12.0, 12.0]) + runs([24.0, 23.5]) + runs([47.0, 46.0]) + runs([5.0, 5.0]))
    (cap,) = eval_sweep.capacity_rows(ecfg, rows)
    assert not cap["reached"] and cap["capacity_veh_per_min"] == 46.5 and cap["saturated_points"] == 0
    assert "not reached" in eval_sweep.capacity_markdown([cap])
    # no scenario varies a Poisson rate: no table
    plain = EvalConfig.from_dict(_spec(seeds=2, controllers=["nominal"], metrics=["throughput_veh_per_min"],
                                       scenarios=[{"name": "free", "fault": "none"}]))
    assert eval_sweep.capacity_rows(plain, summary_rows(plain, runs([5.0, 5.0]))) == []

def test_rows_show_the_oracles_collisions_as_unavoidable():
    ecfg = EvalConfig.from_dict(_spec(seeds=3, controllers=["nominal", "oracle_brake"],
                                      scenarios=[{"name": "s", "fault": "none"}], metrics=["min_distance_m"]))
    # nominal collides on seeds 0, 1, the oracle on 1, 2: only seed 1 nobody got through
    runs = [{"collisions": c, "min_distance_m": 3.0, "J": 1.0} for c in (1, 2, 0, 0, 1, 3)]
    rows = summary_rows(ecfg, runs)
    assert [(r["controller"], r["episodes_with_collision"], r["unavoidable"]) for r in rows] == [
        ("nominal", 2, 1), ("oracle_brake", 2, 1)]
    assert "2/3 = 0.667 [" in summary_markdown(ecfg, rows) and "; unavoidable 1/3 |" in summary_markdown(ecfg, rows)
    # the oracle alone is no bound: where it collides and nominal does not, the draw is not unavoidable
    plain = EvalConfig.from_dict(_spec(seeds=3, scenarios=[{"name": "s", "fault": "none"}], metrics=["J"]))
    assert summary_rows(plain, runs)[0]["unavoidable"] == ""
    assert "unavoidable" not in summary_markdown(plain, summary_rows(plain, runs))


# ---------------------------------------------------------------------- the command
def test_the_cli_runs_a_tiny_preset_end_to_end(tmp_path, capsys):
    preset = tmp_path / "tiny.yaml"
    preset.write_text(textwrap.dedent(f"""\
        description: tiny
        base: {REPRODUCE}
        overrides: {{horizon: 8.0}}
        controllers: [nominal, local]
        seeds: 2
        root_seed: 3
        scenarios:
          - {{name: fault_free, fault: none}}
          - name: bias
            fault: {{vehicle: 8, onset: 2.0, kind: bias, magnitude: -0.9}}
            vary: {{parameter: fault.magnitude, values: [-0.9, -3.0]}}
        curves:
          - {{name: energy_vs_J, x: J, y: energy_per_vehicle_kJ, families: [bias], controllers: [local]}}
        """))
    out = tmp_path / "out"
    assert main(["eval", "--config", str(preset), "--out", str(out), "--workers", "1"]) == 0
    for name in ("summary.md", "summary.csv", "paired.md", "paired.csv", "bars.png", "family_bias.png",
                 "curve_energy_vs_J.png", "episodes.parquet", "eval_config.json"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * 2 and rows[2]["scenario"] == "bias[fault.magnitude=-0.9]" and rows[2]["value"] == "-0.9"
    assert {"collision_rate", "collision_rate_lo", "J", "J_hi", "energy_per_vehicle_kJ_n"} <= set(rows[0])
    md = (out / "summary.md").read_text()
    assert "| scenario | controller | n | collision rate |" in md and "energy per vehicle [kJ]" in md
    assert "local − nominal" in (out / "paired.md").read_text()
    assert len(read_episodes(out / "episodes.parquet")) == 12
    assert "wrote" in capsys.readouterr().out
    assert (out / "bars.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_cli_refuses_bad_eval_arguments(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"base: {REPRODUCE}\ncontrollers: [nominal]\nseeds: 0\nroot_seed: 1\nscenarios: [{{name: a}}]\n")
    assert main(["eval", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "seeds: 0; expected an integer >= 1" in capsys.readouterr().err
    good = tmp_path / "good.yaml"
    good.write_text(bad.read_text().replace("seeds: 0", "seeds: 1"))
    assert main(["eval", "--config", str(good), "--out", str(tmp_path / "o"), "--address", "auto"]) == 2
    assert "--address needs --backend ray" in capsys.readouterr().err
    assert main(["eval", "--config", str(good), "--out", str(tmp_path / "o"), "--backend", "dask"]) == 2
    assert main(["eval", "--out", str(tmp_path / "o")]) == 2  # --config is required


def test_every_registered_controller_builds_under_its_own_name():
    from cavenv.controller import Controller

    for name in registry.controller_names():
        controller = registry.make_controller(name)
        if name == "nominal":
            assert controller is None  # Delta r = 0
        else:
            assert isinstance(controller, Controller) and controller.name == name, name


def test_a_family_over_a_categorical_parameter_is_plotted(tmp_path):
    ecfg = EvalConfig.from_dict(_spec(seeds=3, scenarios=[
        {"name": "sched", "fault": "none", "vary": {"parameter": "scheduler.kind",
                                                    "values": ["fcfs", "fixed_time", "all_way_stop"]}}],
        curves=[{"name": "tp", "x": "throughput_veh_per_min", "y": "delay_s_per_veh", "families": ["sched"]}]))
    assert [sc.config.scheduler.kind for sc in ecfg.scenarios] == ["fcfs", "fixed_time", "all_way_stop"]
    assert ecfg.row_metrics[-2:] == ("throughput_veh_per_min", "delay_s_per_veh")
    rng = np.random.default_rng(0)
    results = [{"collisions": int(rng.integers(2)), "delta_violation_s": 0.0, "min_distance_m": 3.0 + rng.random(),
                "mean_speed_ratio": rng.random(), "J": 100 * rng.random(), "energy_kJ": 50.0, "vehicles": 10,
                "throughput_veh_per_min": 10 * rng.random(), "delay_s_per_veh": 5 * rng.random()}
               for _ in ecfg.cells()]
    rows = summary_rows(ecfg, results)
    assert {"throughput_veh_per_min_lo", "delay_s_per_veh_hi"} <= set(rows[0])
    eval_sweep.plot_family(ecfg, rows, "sched", tmp_path / "f.png")
    eval_sweep.plot_curve(ecfg, rows, ecfg.curves[0], tmp_path / "c.png")
    eval_sweep.plot_bars(ecfg, rows, tmp_path / "b.png")
    assert all((tmp_path / n).read_bytes()[:4] == b"\x89PNG" for n in ("f.png", "c.png", "b.png"))


def test_a_scenario_may_run_a_subset_of_the_controllers(tmp_path):
    from cavftc.eval.eval_sweep import EvalConfig, paired_rows, summary_rows

    spec = {"overrides": {"horizon": 4.0, "demand": {"n_min": 2, "n_max": 2}}, "controllers": ["nominal", "local"],
            "seeds": 2, "root_seed": 1,
            "scenarios": [{"name": "both", "fault": "none"},
                          {"name": "alone", "fault": "none", "controllers": ["nominal"]}]}
    ecfg = EvalConfig.from_dict(spec)
    cells = ecfg.cells()
    assert [(c.scenario, c.controller) for c in cells] == [("both", "nominal")] * 2 + [("both", "local")] * 2 \
        + [("alone", "nominal")] * 2
    results = [{"collisions": 0, "delta_violation_s": 0.0, "min_distance_m": 3.0, "mean_speed_ratio": 0.9, "J": 1.0,
                "energy_kJ": 1.0, "vehicles": 2}] * len(cells)
    rows = summary_rows(ecfg, results)
    assert [(r["scenario"], r["controller"]) for r in rows] == [("both", "nominal"), ("both", "local"),
                                                              ("alone", "nominal")]
    assert [(r["scenario"], r["controller"]) for r in paired_rows(ecfg, results)] == [("both", "local")]
    with pytest.raises(ValueError, match=r"scenarios\[0\].controllers.*baseline"):
        EvalConfig.from_dict({**spec, "scenarios": [{"name": "x", "fault": "none", "controllers": ["local"]}]})
    with pytest.raises(ValueError, match=r"scenarios\[0\].controllers"):
        EvalConfig.from_dict({**spec, "scenarios": [{"name": "x", "fault": "none", "controllers": ["ftc"]}]})


def test_no_controller_of_the_quick_preset_brakes_past_the_limit_or_speeds(tmp_path):
    """Every scenario and controller of configs/eval/quick.yaml on its first 2 seeds (noise-free, so
    the recorded deceleration is the actuators'): at most b_max, never above M + tolerance."""
    import yaml

    from cavenv.config import _yaml_loader

    path = ROOT / "configs" / "eval" / "quick.yaml"
    spec = yaml.load(path.read_bytes(), Loader=_yaml_loader())
    ecfg = EvalConfig.from_dict({**spec, "seeds": 2}, folder=path.parent)
    assert ecfg.episode_seeds == EvalConfig.from_yaml(path).episode_seeds[:2]
    cells = ecfg.cells()
    assert {c.controller for c in cells} == set(ecfg.controllers)
    results = run_cells(cells, tmp_path, workers=2)
    for cell, m in zip(cells, results, strict=True):
        assert cell.config.noise.process_accel == 0.0
        assert m["max_decel_mps2"] <= cell.config.vehicle.max_brake + 1e-9, (cell.scenario, cell.controller)
        assert m["speeding_s"] == 0.0, (cell.scenario, cell.controller)
