"""Tests of cavenv.highway_bridge: our closed loop, controllers and diagnosis on highway-env's vehicles.

Skipped where the optional extra (``highway``: highway-env) is not installed.  Each episode takes 2-4 s
(plus the bridge's numba compilation, once); the runs are shared by module fixtures.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="highway-env is not installed (optional extra 'highway': "
                                          "pip install -c constraints.txt -e '.[highway]'); the bridge needs it")

from cavenv.config import CAVConfig, make_config  # noqa: E402
from cavenv.geometry import C_KIND, C_LBOX, C_LIN, C_LTOT, Intersection  # noqa: E402
from cavenv.highway_bridge import highway_network, run_highway, summarize_highway  # noqa: E402
from cavenv.rollout import Trajectory, rollout  # noqa: E402
from cavenv.status import CRASHED, DRIVING, EXITED  # noqa: E402
from cavftc.eval.sweep_engine import cell_metrics  # noqa: E402

REPRODUCE = "configs/reproduce.yaml"
SEED = 688  # the seed of `cavftc reproduce`
# along-route agreement with our plant, fault-free nominal run of the reproduction (measured: 0.074 m and
# 0.018 m/s on the straight routes, 0.58 m on the left turn, whose car cuts 0.6 m into the turn)
STRAIGHT_P_TOL, STRAIGHT_V_TOL, TURN_P_TOL = 0.1, 0.03, 1.0


def fault_free(config: str = REPRODUCE, **overrides) -> CAVConfig:
    d = make_config(config).to_dict()
    d["faults"] = []
    d.update(overrides)
    return CAVConfig.from_dict(d)


@pytest.fixture(scope="module")
def reproduce_run():
    return run_highway(REPRODUCE, None, SEED)


@pytest.fixture(scope="module")
def fault_free_runs():
    cfg = fault_free()
    return run_highway(cfg, None, SEED), rollout(cfg, None, SEED)


@pytest.mark.parametrize("lanes", [1, 2])
def test_network_is_our_geometry(lanes):
    """Every route's highway-env lanes give our route_pose (position and heading) at every p, q."""
    inter = Intersection(CAVConfig.from_dict({"intersection": {"lanes": lanes}}).intersection)
    net, route_lanes = highway_network(inter)
    for r, lanes_r in enumerate(route_lanes):
        row = inter.table[r]
        offsets = (0.0, row[C_LIN], row[C_LIN] + row[C_LBOX])
        lengths = [net.get_lane(ix).length for ix in lanes_r]
        np.testing.assert_allclose(sum(lengths), row[C_LTOT], rtol=0, atol=1e-9)
        for p in np.linspace(0.0, row[C_LTOT] - 1e-6, 97):
            m = max(k for k in range(3) if offsets[k] <= p)
            lane = net.get_lane(lanes_r[m])
            for q in (-0.4, 0.0, 0.7):
                x, y, h = inter.poses(r, p, q)
                np.testing.assert_allclose(lane.position(p - offsets[m], q), (x, y), atol=1e-9)
                assert abs(np.angle(np.exp(1j * (lane.heading_at(p - offsets[m]) - h)))) < 1e-9
            lon, lat = lane.local_coordinates(np.array(inter.poses(r, p, 0.3)[:2]))
            np.testing.assert_allclose((lon + offsets[m], lat), (p, 0.3), atol=1e-9)
        assert (row[C_KIND] != 0.0) == (type(net.get_lane(lanes_r[1])).__name__ == "CircularLane")


def test_reproduce_runs_to_the_end(reproduce_run):
    """The paper's example runs to the end on highway-env: every vehicle left or crashed, a record
    that summarize(), traffic_metrics() and Trajectory.save/load accept, and the outcome of our plant
    (CAV 9 runs into CAV 8, at 19.01 s against our 19.0 s): both checks see that collision."""
    run, traj = reproduce_run, reproduce_run.trajectory
    assert np.all(np.isin(traj.status[-1][traj.present], (EXITED, CRASHED)))
    assert traj.t[-1] < traj.config.horizon
    s = summarize_highway(run)
    m = cell_metrics(traj)
    assert s["plant"] == "highway-env" and np.isfinite(s["J"]) and s["energy_kJ"] > 0
    assert s["collisions"] == 2 and set(np.flatnonzero(traj.status[-1] == CRASHED)) == {8, 9}
    assert s["collisions_footprint"] == 2 and s["collisions_highway_env"] == 2
    assert 18.9 < run.footprint_crash_at[9] < 19.1
    assert s["speeding_s"] == 0.0 and s["max_decel_mps2"] <= traj.config.vehicle.max_brake + 1e-9
    assert 0.0 < s["max_lateral_m"] < 1.0  # the left-turning CAV 5 cuts into its turn
    assert m["completed"] + m["crashed"] == m["vehicles"] == 10


def test_reproduce_fault_detected_without_false_alarm(reproduce_run):
    """CAV 8's -0.9 m/s^2 bias from 5 s is declared within 0.3 s (ours: 0.15 s); no healthy CAV is."""
    m = cell_metrics(reproduce_run.trajectory)
    assert m["detected"] and m["detection_delay_s"] < 0.3
    assert m["false_alarms"] == 0


def test_paper_fault_detected_without_false_alarm():
    """The paper's fault (CAV 1, bias -0.5 m/s^2 from 5 s), a 12 s horizon: declared within 0.4 s
    (measured 0.26 s: the fault-free f_hat bias of +0.067 m/s^2 of this plant delays it; ours 0.19 s),
    the estimate near the fault, no false alarm."""
    cfg = make_config("configs/paper.yaml").to_dict()
    cfg["horizon"] = 12.0
    traj = run_highway(cfg, None, 1).trajectory
    m = cell_metrics(traj)
    assert m["detected"] and m["detection_delay_s"] < 0.4
    assert m["false_alarms"] == 0
    late = traj.active[:, 1] & (traj.t > 8.0)
    assert abs(np.mean(traj.f_hat[late, 1]) - (-0.5)) < 0.1


def test_fault_free_nominal_crosses_without_collision(fault_free_runs):
    run, _ = fault_free_runs
    s = summarize_highway(run)
    assert s["collisions"] == s["collisions_footprint"] == s["collisions_highway_env"] == 0
    assert s["exited"] == s["vehicles"] == 10
    assert s["delta_violation_steps"] == 0
    assert cell_metrics(run.trajectory)["false_alarms"] == 0


def test_positions_agree_with_our_plant(fault_free_runs):
    """Fault-free nominal: the along-route state read back from highway-env follows our plant's within
    the stated tolerances (straight routes: Euler integration; the left turn: its lateral deviation)."""
    run, ours = fault_free_runs
    traj = run.trajectory
    assert len(traj.t) == len(ours.t)
    both = traj.active & ours.active
    assert np.mean(traj.active == ours.active) > 0.999
    dp = np.where(both, np.abs(traj.X[..., 0] - ours.X[..., 0]), 0.0).max(axis=0)
    dv = np.where(both, np.abs(traj.X[..., 2] - ours.X[..., 2]), 0.0).max(axis=0)
    straight = Intersection(traj.config.intersection).table[traj.route, C_KIND] == 0.0
    assert straight.sum() >= 5 and (~straight).sum() >= 1
    assert np.all(dp[straight] < STRAIGHT_P_TOL) and np.all(dv[straight] < STRAIGHT_V_TOL)
    assert np.all(dp[~straight] < TURN_P_TOL)
    assert np.abs(traj.X[:, straight, 1])[both[:, straight]].max() < 1e-9  # no lateral deviation there


def test_same_seed_same_result(tmp_path):
    cfg = fault_free(horizon=8.0)
    a, b = run_highway(cfg, None, 3), run_highway(cfg, None, 3)
    for name in ("X", "xy", "heading", "status", "f_hat", "power", "nearest", "limit"):
        np.testing.assert_array_equal(getattr(a.trajectory, name), getattr(b.trajectory, name), err_msg=name)
    np.testing.assert_array_equal(a.highway_crash_at, b.highway_crash_at)
    loaded = Trajectory.load(a.trajectory.save(tmp_path / "highway.npz"))
    np.testing.assert_array_equal(loaded.X, a.trajectory.X)
    assert np.any(a.trajectory.status == DRIVING)


def test_controllers_run_unchanged():
    """The constraint-aware FTC runs unchanged on highway-env and, as on our plant, gets every CAV
    of the paper's example across (measured: J 382.9 against our 378.9); CBF-QP runs to the end."""
    from cavftc.controllers.cbf_qp import CBFSafetyFilter
    from cavftc.controllers.collaborative_ftc import CollaborativeFTC

    run = run_highway(REPRODUCE, CollaborativeFTC(), SEED)
    s = summarize_highway(run)
    assert s["collisions"] == 0 and s["exited"] == 10
    traj = run.trajectory
    assert np.abs(traj.r - traj.r_nominal)[traj.active].max() > 0.1  # the FTC retuned set-points
    cbf = run_highway(REPRODUCE, CBFSafetyFilter(), SEED).trajectory
    assert np.all(np.isin(cbf.status[-1][cbf.present], (EXITED, CRASHED)))


@pytest.mark.parametrize("override, field", [({"channel": {"drop_model": "bernoulli", "drop_rate": 0.1}}, "channel"),
                                             ({"channel": {"delay": 0.1}}, "channel"),
                                             ({"noise": {"position": 0.01}}, "noise.position"),
                                             ({"noise": {"process_accel": 0.02}}, "noise.process_accel")])
def test_refuses_what_it_does_not_model(override, field):
    with pytest.raises(ValueError, match=field):
        run_highway(CAVConfig.from_dict(override))


# ---------------------------------------------------------------------- the eval backend, rendering, the bench
TINY_EVAL = {"base": "configs/reproduce.yaml",
             "overrides": {"horizon": 8.0, "faults": [], "demand": {"n_min": 3, "n_max": 3}},
             "plants": ["kernel", "highway"], "controllers": ["nominal", "ftc"], "seeds": 2, "root_seed": 3,
             "metrics": ["J", "collisions_highway_env", "max_lateral_m"],
             "scenarios": [{"name": "stop", "fault": {"vehicle": 1, "onset": 2.0, "kind": "stop"}}]}


def test_an_eval_runs_every_scenario_on_both_plants(tmp_path):
    from cavftc.controllers.collaborative_ftc import CollaborativeFTC
    from cavftc.eval.eval_sweep import EvalConfig, run_eval
    from cavftc.eval.sweep_engine import read_episodes

    ecfg = EvalConfig.from_dict(TINY_EVAL, folder=".")
    out = run_eval(ecfg, tmp_path, workers=1)
    rows = {(r["scenario"], r["controller"]): r for r in out["rows"]}
    assert set(rows) == {(s, c) for s in ("stop", "stop@highway") for c in ("nominal", "ftc")}
    assert rows["stop", "ftc"]["plant"] == "kernel" and rows["stop@highway", "ftc"]["plant"] == "highway"
    # the highway-only metrics are counted on the highway rows only
    assert rows["stop", "ftc"]["max_lateral_m_n"] == 0 and rows["stop@highway", "ftc"]["max_lateral_m_n"] == 2
    episodes = read_episodes(tmp_path / "episodes.parquet")
    assert [e["plant"] for e in episodes] == ["kernel"] * 4 + ["highway"] * 4
    # a highway cell is the bridge's episode, measured as the kernel's are
    cell = next(c for c in out["cells"] if c.plant == "highway" and c.controller == "ftc")
    direct = cell_metrics(run_highway(cell.config, CollaborativeFTC(), cell.seed).trajectory)
    stored = episodes[out["cells"].index(cell)]
    for name in ("J", "collisions", "min_distance_m", "energy_kJ", "false_alarms", "mean_speed_ratio"):
        assert stored[name] == direct[name], name
    assert "stop@highway" in (tmp_path / "summary.md").read_text()


def test_cavftc_run_on_highway_writes_a_gif_drawn_by_highway_env(tmp_path):
    import json

    import yaml
    from PIL import Image

    from cavftc.eval.cli import main

    cfg = tmp_path / "short.yaml"
    cfg.write_text(yaml.safe_dump({**yaml.safe_load(open(REPRODUCE)), "horizon": 4.0}))
    assert main(["run", "--config", str(cfg), "--seed", str(SEED), "--controller", "ftc", "--plant", "highway",
                 "--gif", "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())["summary"]
    assert summary["controller"] == "ftc" and summary["plant"] == "highway-env"
    with Image.open(tmp_path / "o" / "episode.gif") as gif:
        assert gif.n_frames > 10 and gif.size == (640, 640)


def test_highway_frames_are_north_up_with_our_colours():
    from cavenv.highway_rendering import CRASH, FAULTY, HEALTHY, render_highway_frame
    from cavenv.status import WAITING

    inter = Intersection(CAVConfig().intersection)
    poses = np.array([[-1.75, 60.0, -np.pi / 2], [1.75, -60.0, np.pi / 2], [60.0, -1.75, np.pi], [0.0, 0.0, 0.0]])
    status = np.array([DRIVING, DRIVING, CRASHED, WAITING])
    img = render_highway_frame(inter, poses, status, faulty=np.array([False, True, False, False]), t=1.0)
    assert img.shape == (640, 640, 3) and img.dtype == np.uint8

    def where(colour):
        rows, cols = np.nonzero(np.all(img == colour, axis=-1))
        return rows.mean(), cols.mean(), rows.size

    (r_h, _, n_h), (r_f, _, n_f), (r_c, c_c, n_c) = where(HEALTHY), where(FAULTY), where(CRASH)
    assert min(n_h, n_f, n_c) > 20
    assert r_h < 320 < r_f  # north (y = +60 m) is up, south down
    assert c_c > 320 and abs(r_c - 320) < 20  # east is right
    # the vehicle waiting at (0, 0) is not drawn; driving, it is
    driving = render_highway_frame(inter, poses, np.array([DRIVING] * 4), faulty=np.array([False, True, False, False]))
    assert np.all(driving == HEALTHY, axis=-1).sum() > n_h + 20
    with pytest.raises(ValueError, match="poses: shape"):
        render_highway_frame(inter, poses[:, :2], status)
    with pytest.raises(ValueError, match="status: shape"):
        render_highway_frame(inter, poses, status[:2])
    with pytest.raises(ValueError, match="size: 4 px"):
        render_highway_frame(inter, poses, status, size=4)


def test_the_bench_measures_the_bridge_beside_highway_env(tmp_path, capsys):
    from cavftc.eval import bench

    data = bench.run_bench(tmp_path / "bench.json", quick=True, only=["highway-env", "highway-bridge"])
    row = data["results"][bench.KEY_HIGHWAY_BRIDGE]
    assert row["status"] == "ok" and row["value"] > 0
    assert row["details"]["over_highway_env"] > 0 and "highway-env's own env" in row["note"]
