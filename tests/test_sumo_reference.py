"""cavftc.eval.sumo_reference: SUMO on the library's demand, geometry, routes, turn speeds and signal plan."""

from __future__ import annotations

import contextlib
import io
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest

INSTALL = "install the sumo extra: pip install -c constraints.txt -e '.[sumo]'"
with contextlib.redirect_stdout(io.StringIO()):  # libsumo prints a pyarrow notice on import
    libsumo = pytest.importorskip("libsumo", reason=f"libsumo is not installed; {INSTALL}")
sumolib = pytest.importorskip("sumolib", reason=f"sumolib is not installed; {INSTALL}")

from cavenv.config import make_config  # noqa: E402
from cavenv.geometry import C_LBOX, C_R, Intersection  # noqa: E402
from cavenv.schedule import UnmetDemandWarning, box_speed, build_scenario  # noqa: E402
from cavenv.signal_plan import signal_plan  # noqa: E402
from cavftc.eval import sumo_reference as sr  # noqa: E402

try:
    sr.sumo_binary("netconvert")
except ImportError as exc:  # libsumo without the eclipse-sumo binaries
    pytest.skip(f"{exc}", allow_module_level=True)

BASE = {"dt": 0.1, "decision_dt": 0.1, "horizon": 120.0,
        "demand": {"mode": "poisson", "rate": 0.05, "n_max": 60}, "scheduler": {"kind": "fixed_time"}}
# SUMO smooths turns into polylines (straight internal lanes are exactly 2H): measured on the default
# geometry, left 21.37 m vs C_LBOX 20.81 m (+2.7 %), right 15.72 m vs 15.32 m (+2.6 %); on 2-3 lanes and
# other corner radii within +-0.7 m.  4 % + 0.05 m allows for that and SUMO's rounding, not for a wrong turn.
TURN_LENGTH_REL_TOL = 0.04
LENGTH_ABS_TOL = 0.05  # [m]


@pytest.fixture(scope="module")
def cfg():
    return make_config(BASE)


@pytest.fixture(scope="module")
def inter(cfg):
    return Intersection(cfg.intersection)


@pytest.fixture(scope="module")
def scenario(cfg, inter):
    return build_scenario(cfg, inter, np.random.default_rng(0))


@pytest.mark.parametrize("ic", [{}, {"lanes": 2}, {"lanes": 3, "corner_radius": 4.0}])
@pytest.mark.parametrize("junction", sr.JUNCTIONS)
def test_network_matches_the_library(tmp_path, ic, junction):
    cfg = make_config({**BASE, "intersection": ic})
    inter = Intersection(cfg.intersection)
    net_path = sr.export_network(cfg, tmp_path, junction)
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    ext = [c for e in net.getEdges(withInternal=False) for cs in e.getOutgoing().values() for c in cs]
    assert len(ext) == len(inter.routes)  # one connection per route, nothing else (no U-turns)
    for e in ("N_in", "E_in", "S_in", "W_in"):
        assert net.getEdge(e).getLength() == pytest.approx(cfg.intersection.approach_length, abs=LENGTH_ABS_TOL)
        assert net.getEdge(e).getLaneNumber() == cfg.intersection.lanes
    for e in ("N_out", "E_out", "S_out", "W_out"):
        assert net.getEdge(e).getLength() == pytest.approx(cfg.intersection.exit_length, abs=LENGTH_ABS_TOL)
    conns = sr.route_connections(cfg, net_path)
    for r, c in zip(inter.routes, conns, strict=True):
        sumo_lane = cfg.intersection.lanes - 1 - r.lane  # SUMO counts from the kerb, the library from the centre
        assert (c["from"], c["to"]) == (f"{r.approach}_in", f"{r.exit_road}_out")
        assert int(c["fromLane"]) == sumo_lane and int(c["toLane"]) == sumo_lane
        via = net.getLane(c["via"])
        assert via.getSpeed() == pytest.approx(box_speed(cfg, inter.table[r.index, C_R]), abs=1e-3)
    lengths = sr.internal_lengths(cfg, net_path)
    lbox = inter.table[:, C_LBOX]
    straight = np.array([r.turn == "straight" for r in inter.routes])
    np.testing.assert_allclose(lengths[straight], lbox[straight], atol=LENGTH_ABS_TOL)
    np.testing.assert_allclose(lengths[~straight], lbox[~straight], rtol=TURN_LENGTH_REL_TOL, atol=LENGTH_ABS_TOL)


def _program_states(xml: str) -> tuple[np.ndarray, list[str]]:
    phases = ET.fromstring(xml).find("tlLogic").findall("phase")
    return np.array([float(p.get("duration")) for p in phases]), [p.get("state") for p in phases]


@pytest.mark.parametrize("plan", ["approach", "protected"])
def test_signal_program_is_the_library_plan(tmp_path, plan):
    cfg = make_config({**BASE, "scheduler": {"kind": "fixed_time", "phase_plan": plan}})
    inter = Intersection(cfg.intersection)
    sp = signal_plan(cfg, inter)
    net_path = sr.export_network(cfg, tmp_path, "traffic_light")
    xml = sr.signal_program(cfg, net_path)
    durations, states = _program_states(xml)
    assert durations.sum() == pytest.approx(sp.cycle, abs=1e-3)
    ends = np.cumsum(durations)
    link = [int(c["linkIndex"]) for c in sr.route_connections(cfg, net_path)]
    code = {"G": "green", "g": "green", "y": "amber", "r": "red"}
    # the program (offset 0) against SignalPlan.state, off the phase boundaries
    times = np.concatenate([sp.green_start + 0.5, sp.green_start + sp.green + 0.5 * sp.amber,
                            sp.green_start + sp.green + sp.amber + 0.5 * sp.all_red]) % sp.cycle
    for t in times:
        state = states[int(np.searchsorted(ends, t, side="right"))]
        for r in inter.routes:
            want = "red" if sp.route_phase[r.index] < 0 else sp.state(sp.route_phase[r.index], t)
            assert code[state[link[r.index]]] == want, (t, r)
    # and what SUMO shows when it runs it, in the first and second cycle
    add = tmp_path / "signal.add.xml"
    add.write_text(xml)
    libsumo.start(["sumo", "-n", str(net_path), "-a", str(add), "--step-length", "0.1", "--no-step-log", "true",
                   "--end", str(2 * sp.cycle + 1)])
    try:
        libsumo.trafficlight.setProgram("C", sr.PROGRAM_ID)
        for t in sorted(np.concatenate([times, times + sp.cycle])):
            while libsumo.simulation.getTime() < t - 1e-9:
                libsumo.simulationStep()
            state = libsumo.trafficlight.getRedYellowGreenState("C")
            now = libsumo.simulation.getTime()
            for r in inter.routes:
                want = "red" if sp.route_phase[r.index] < 0 else sp.state(sp.route_phase[r.index], now)
                assert code[state[link[r.index]]] == want, (now, r)
    finally:
        libsumo.close()


@pytest.mark.parametrize("junction", sr.JUNCTIONS)
def test_run_sumo_every_vehicle_once(cfg, scenario, junction, tmp_path):
    run = sr.run_sumo(cfg, scenario, junction, workdir=tmp_path)
    demanded = np.isfinite(scenario.arrival)
    assert demanded.sum() > 5
    np.testing.assert_array_equal(run.demanded, demanded)
    assert run.t_end == pytest.approx(cfg.horizon)
    assert len(run.t) == round(cfg.horizon / cfg.decision_dt)
    assert run.junction == junction and run.sumo_version.startswith("SUMO")
    ids = [int(e.get("id")) for e in ET.parse(tmp_path / "tripinfo.xml").getroot().iter("tripinfo")]
    assert len(ids) == len(set(ids))  # nobody listed twice
    assert set(ids) <= set(np.flatnonzero(demanded))
    inserted = np.isfinite(run.depart)
    assert set(np.flatnonzero(inserted)) == set(ids)
    # never-inserted vehicles are the backlog at the end and wait from their arrival to the end
    never = demanded & ~inserted
    assert never.sum() == run.backlog[-1]
    np.testing.assert_allclose(run.depart_delay[never], run.t_end - run.arrival[never])
    cd = run.control_delay
    assert np.all(np.isfinite(cd[demanded])) and np.all(np.isnan(cd[~demanded]))
    assert np.all(cd[demanded] >= -1e-6)
    assert np.all(run.exit[run.finished] > run.depart[run.finished])
    assert not np.any(run.finished & ~inserted)
    assert 0 < run.finished.sum() <= demanded.sum()
    assert run.throughput == pytest.approx(run.finished.sum() / cfg.horizon)
    np.testing.assert_array_less(-1, run.halting_on_approaches)
    np.testing.assert_array_less(-1, run.backlog)


def test_lone_vehicle_drives_freely(tmp_path):
    cfg = make_config({**BASE, "horizon": 40.0, "demand": {"mode": "poisson", "n_max": 1}})
    inter = Intersection(cfg.intersection)
    r = inter.route_index("N", "straight")  # on the major road of the priority junction
    sc = build_scenario(cfg, inter, None, vehicles=[(r, 2.0, 0.0)])
    run = sr.run_sumo(cfg, sc, "priority")
    assert run.finished[0] and run.depart[0] == pytest.approx(2.0)
    assert run.control_delay[0] < 0.5
    # SUMO's route length: approach + box + exit minus the length it starts into the approach (base: L + 0.1 m)
    assert run.route_length[0] == pytest.approx(inter.table[r, C_LBOX] + 300.0 - cfg.vehicle.length - 0.1, abs=0.1)
    assert run.exit[0] == pytest.approx(run.arrival[0] + run.route_length[0] / cfg.speed_limit, abs=cfg.decision_dt)


def test_all_way_stop_holds_stop_time():
    for stop in (1.0, 5.0):
        cfg = make_config({**BASE, "horizon": 60.0, "demand": {"mode": "poisson", "n_max": 1},
                           "scheduler": {"kind": "all_way_stop", "stop_time": stop}})
        inter = Intersection(cfg.intersection)
        sc = build_scenario(cfg, inter, None, vehicles=[(inter.route_index("E", "straight"), 0.0, 0.0)])
        run = sr.run_sumo(cfg, sc, "allway_stop")
        assert run.finished[0] and run.waiting_count[0] == 1
        assert run.waiting_time[0] == pytest.approx(stop, abs=2 * cfg.decision_dt)


def test_write_routes(cfg, scenario, tmp_path):
    path = sr.write_routes(cfg, scenario, tmp_path / "d.rou.xml", tau=1.5)
    root = ET.parse(path).getroot()
    vt = root.find("vType")
    assert float(vt.get("tau")) == 1.5 and float(vt.get("sigma")) == 0.0
    assert float(vt.get("minGap")) == pytest.approx(2.0)  # max(5 + 2, 1.8 + 1) - 5 on the defaults
    veh = root.findall("vehicle")
    assert len(veh) == np.isfinite(scenario.arrival).sum()
    departs = [float(v.get("depart")) for v in veh]
    assert departs == sorted(departs)
    for v in veh:
        i = int(v.get("id"))
        assert float(v.get("depart")) == pytest.approx(scenario.arrival[i], abs=0.05)
        assert v.get("route") == f"r{scenario.demand_route[i]}"


def test_never_scheduled_vehicles_are_demanded_too(tmp_path):
    cfg = make_config({**BASE, "horizon": 40.0, "demand": {"mode": "poisson", "rate": 0.4, "n_max": 120}})
    inter = Intersection(cfg.intersection)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnmetDemandWarning)
        sc = build_scenario(cfg, inter, np.random.default_rng(1))
    run = sr.run_sumo(cfg, sc, "traffic_light")
    demanded = np.isfinite(sc.arrival)
    assert run.demanded.sum() == demanded.sum() > sc.present.sum()
    never = demanded & np.isnan(run.depart)
    assert never.any()  # oversaturated: some never enter within the horizon
    assert np.all(run.time_loss[never] == 0.0)
    assert np.all(np.isnan(run.exit[never]))


def test_bad_input(cfg, scenario, tmp_path):
    with pytest.raises(ValueError, match=r"junction: 'stop' is not one of \['traffic_light', 'allway_stop', "
                                         r"'priority'\]"):
        sr.run_sumo(cfg, scenario, "stop")
    with pytest.raises(ValueError, match="junction: 'roundabout'"):
        sr.export_network(cfg, tmp_path, "roundabout")
    batch = make_config({**BASE, "demand": {"mode": "batch", "n_min": 4, "n_max": 4}})
    inter = Intersection(batch.intersection)
    sc = build_scenario(batch, inter, np.random.default_rng(0))
    with pytest.raises(ValueError, match="demand.mode: 'batch' is not supported; expected 'poisson'"):
        sr.run_sumo(batch, sc, "priority")
    with pytest.raises(ValueError, match="demand.mode"):
        sr.write_routes(batch, sc, tmp_path / "x.rou.xml")
    with pytest.raises(ValueError, match="tau"):
        sr.write_routes(cfg, scenario, tmp_path / "x.rou.xml", tau=0.0)


def test_missing_sumo_names_the_install_command(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "libsumo", None)
    with pytest.raises(ImportError, match=r'pip install -c constraints.txt -e "\.\[sumo\]"'):
        sr.require_sumo()
    monkeypatch.setattr(sr, "_sumo_home", lambda: None)
    monkeypatch.setattr(sr.shutil, "which", lambda name: None)
    with pytest.raises(ImportError, match=r'netconvert was not found .*pip install -c constraints.txt -e "\.\[sumo\]"'):
        sr.sumo_binary("netconvert")


def test_one_simulation_at_a_time(cfg, scenario, tmp_path):
    net_path = sr.export_network(cfg, tmp_path, "priority")
    libsumo.start(["sumo", "-n", str(net_path), "--no-step-log", "true"])
    try:
        with pytest.raises(RuntimeError, match="already running"):
            sr.run_sumo(cfg, scenario, "priority")
    finally:
        libsumo.close()
    assert np.isfinite(sr.run_sumo(cfg, scenario, "priority").t_end)  # and closed again after a run


# ---------------------------------------------------------------------- agreement with the library's schedulers
def _side_by_side(kind: str, rate: float, seeds: tuple[int, ...]) -> tuple[dict, dict]:
    """Mean traffic columns over ``seeds`` of the library's plant and of SUMO on the same arrivals:
    600 s, the first 120 s a warm-up (dt = SUMO's step = 0.1 s)."""
    from cavenv import rollout
    from cavenv.metrics import traffic_metrics

    cfg = make_config({**BASE, "horizon": 600.0, "warmup": 120.0, "scheduler": {"kind": kind},
                       "demand": {"mode": "poisson", "rate": rate, "n_max": int(4 * rate * 600 * 1.4) + 20}})
    inter = Intersection(cfg.intersection)
    ours, sumo = [], []
    for seed in seeds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnmetDemandWarning)
            sc = build_scenario(cfg, inter, np.random.default_rng(seed))
        ours.append(traffic_metrics(rollout(cfg, None, scenario=sc)))
        sumo.append(sr.sumo_traffic_metrics(sr.run_sumo(cfg, sc, sr.JUNCTION_OF_SCHEDULER[kind]), cfg))
    keys = ("throughput_veh_per_min", "delay_s_per_veh", "collisions")
    return ({k: float(np.mean([m.get(k, 0) for m in ours])) for k in keys},
            {k: float(np.mean([m[k] for m in sumo])) for k in keys})


def test_fixed_time_light_agrees_with_sumo_below_capacity():
    """The issue's tolerances below capacity (0.2 veh/s against Webster's 0.42): throughput within
    10 %, control delay within 20 % of SUMO's on the same arrivals and signal plan."""
    ours, sumo = _side_by_side("fixed_time", 0.05, (11, 12))
    assert ours["throughput_veh_per_min"] == pytest.approx(sumo["throughput_veh_per_min"], rel=0.10)
    assert ours["delay_s_per_veh"] == pytest.approx(sumo["delay_s_per_veh"], rel=0.20)
    assert sumo["collisions"] == 0


def test_all_way_stop_capacity_agrees_with_sumo():
    """Past both capacities (0.72 veh/s of demand, 43 veh/min: at 0.56 SUMO's all-way stop still passed
    all but 4 % of the schedulers preset's demand) the throughput is the capacity: within 20 % of SUMO's
    ``allway_stop`` junction (conflicts resolved where paths cross, in both)."""
    ours, sumo = _side_by_side("all_way_stop", 0.18, (11,))
    assert max(ours["throughput_veh_per_min"], sumo["throughput_veh_per_min"]) < 0.95 * 0.18 * 4 * 60  # saturated
    assert ours["throughput_veh_per_min"] == pytest.approx(sumo["throughput_veh_per_min"], rel=0.20)
    assert ours["throughput_veh_per_min"] > 25.0  # the old box-occupancy rule gave 17-18 veh/min


def test_sumo_traffic_metrics_use_the_library_definitions(cfg, scenario):
    run = sr.run_sumo(cfg, scenario, "traffic_light")
    m = sr.sumo_traffic_metrics(run, cfg)
    demanded = run.demanded
    assert m["vehicles"] == demanded.sum() and m["entered"] + m["never_entered"] == m["vehicles"]
    assert m["delay_vehicles"] == demanded.sum()  # no warm-up: every arrival is analysed
    assert m["delay_s_per_veh"] == pytest.approx(np.mean(run.control_delay[demanded]))
    assert m["insertion_wait_s_per_veh"] == pytest.approx(np.mean(run.depart_delay[demanded]))
    assert m["throughput_veh_per_min"] == pytest.approx(run.finished.sum() / run.t_end * 60.0)
    assert m["queue_veh"] >= m["backlog_veh"] >= 0.0
