"""Tests of cavenv.rollout and cavenv.metrics: Trajectory layout and files, determinism,
the controller interface, and summarize() with hand-computed answers."""

from __future__ import annotations

import importlib
import json
import tracemalloc
import zipfile
from dataclasses import fields

import numpy as np
import pytest
from conftest import single_vehicle

from cavenv import Controller, Trajectory, rollout, summarize
from cavenv.config import CAVConfig
from cavenv.simulator import CRASHED, DRIVING, EXITED, WAITING, SimParams, current_setpoints
from cavenv.vehicle_limits import LIMIT_ACCEL, LIMIT_BRAKE, LIMIT_GOVERNOR
from cavftc.controllers.nominal import NominalController

CFG = CAVConfig.from_dict({"demand": {"mode": "poisson", "rate": 0.2, "n_min": 1, "n_max": 8}, "horizon": 8.0,
                           "faults": [{"vehicle": 0, "onset": 2.0, "kind": "bias", "magnitude": -0.5}]})
rollout_module = importlib.import_module("cavenv.rollout")  # the package's ``rollout`` is the function
SUMMARY_KEYS = {"controller", "seed", "vehicles", "exited", "collisions", "min_distance_m",
                "delta_violation_steps", "delta_violation_s", "mean_speed_ratio", "speeding_s", "max_decel_mps2", "J",
                "energy_kJ", "energy_kJ_per_km", "duration_s", "J27_mean", "limit_s", "governor_s"}


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    return rollout(CFG, None, seed=3, stop_when_done=False)


def test_shapes(traj):
    T, N = CFG.n_steps, CFG.max_vehicles
    assert traj.t.shape == (T,)
    np.testing.assert_allclose(traj.t, (np.arange(T) + 1) * CFG.dt)
    assert traj.X.shape == (T, N, 4)
    assert traj.r.shape == traj.r_nominal.shape == traj.xy.shape == (T, N, 2)
    for name in ("f", "f_hat", "heading", "active", "status", "nearest"):
        assert getattr(traj, name).shape == (T, N), name
    assert traj.route.shape == traj.present.shape == (N,)
    assert traj.active.dtype == bool
    np.testing.assert_array_equal(traj.active, traj.status == DRIVING)
    assert traj.config == CFG
    assert traj.seed == 3 and traj.controller == "nominal"


def test_contents_are_consistent(traj):
    # vehicles absent from the scenario never move; waiting vehicles have zero state
    assert np.all(traj.status[:, ~traj.present] == WAITING)
    waiting = traj.status == WAITING
    assert np.all(traj.X[waiting] == 0.0)
    # nominal controller: applied set-point equals r* on the road
    np.testing.assert_array_equal(traj.r[traj.active], traj.r_nominal[traj.active])
    np.testing.assert_array_equal(traj.r_nominal[..., 1], 0.0)
    # the fault of vehicle 0 and its estimate
    on = (traj.t - CFG.dt >= 2.0 - 1e-9) & traj.active[:, 0]
    np.testing.assert_allclose(traj.f[on, 0], -0.5)
    assert abs(traj.f_hat[on, 0][-1] + 0.5) < 0.01
    # nearest is inf only when alone on the road
    alone = traj.active.sum(axis=1) <= 1
    assert np.all(np.isinf(traj.nearest[alone][traj.active[alone]]))


def test_nearest_is_the_smallest_centre_distance_to_another_vehicle_on_the_road():
    """Recomputed from the recorded centres of the vehicles on the road (driving or a wreck), with the
    kernel's formula: equal bit for bit (the kernel takes the root of the smallest square, which is the
    smallest root: sqrt is monotone and correctly rounded)."""
    cfg = CFG.replace(horizon=30.0, demand={"rate": 0.5, "n_max": 16},
                      faults=[{"vehicle": 2, "onset": 4.0, "kind": "stop"}])
    tr = rollout(cfg, None, seed=1, stop_when_done=False)
    on_road = (tr.status == DRIVING) | (tr.status == CRASHED)
    assert (tr.status == CRASHED).any() and on_road.sum(axis=1).max() >= 6
    d = tr.xy[:, :, None, :] - tr.xy[:, None, :, :]
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    pair = on_road[:, :, None] & on_road[:, None, :] & ~np.eye(cfg.max_vehicles, dtype=bool)
    expected = np.where(pair, dist, np.inf).min(axis=2)
    np.testing.assert_array_equal(tr.nearest[on_road], expected[on_road])


def _entry_rows(traj):
    """(T, N) True at the row where a vehicle has just entered (waiting before, driving now);
    row 0 is left out (vehicles due at t = 0 are on the road before the first step)."""
    prev = np.vstack([traj.status[:1], traj.status[:-1]])
    return (prev == WAITING) & (traj.status == DRIVING)


def test_xy_heading_match_geometry(traj):
    params = SimParams.from_config(CFG)
    act = traj.active & ~_entry_rows(traj)
    pose = params.inter.poses(np.broadcast_to(traj.route, act.shape), traj.X[..., 0], traj.X[..., 1])
    np.testing.assert_allclose(traj.xy[act], pose[act][:, :2], atol=1e-12)
    np.testing.assert_allclose(traj.heading[act], pose[act][:, 2], atol=1e-12)


def test_xy_at_the_entry_step(traj):
    params = SimParams.from_config(CFG)
    entry = _entry_rows(traj)
    assert entry.any()
    pose = params.inter.poses(np.broadcast_to(traj.route, entry.shape), traj.X[..., 0], traj.X[..., 1])
    np.testing.assert_allclose(traj.xy[entry], pose[entry][:, :2], atol=1e-12)


def test_save_load_round_trip(traj, tmp_path):
    path = traj.save(tmp_path / "sub" / "ep")  # the .npz suffix is added, folders created
    assert path.suffix == ".npz" and path.exists()
    back = Trajectory.load(path)
    for f in fields(Trajectory):
        a, b = getattr(traj, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b and type(a) is type(b), f.name
    assert back.config == traj.config
    assert back.config.config_hash() == CFG.config_hash()
    assert summarize(back) == summarize(traj)
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temporary files left


def test_load_rejects_other_files(tmp_path):
    p = tmp_path / "other.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        Trajectory.load(p)



def _saved(traj, path, **changes):
    """Save ``traj``'s fields to ``path`` with some of them replaced."""
    np.savez(path, **{**{f.name: np.asarray(getattr(traj, f.name)) for f in fields(Trajectory)}, **changes})
    return path


def _flip_inside(path, member):
    """Corrupt the compressed bytes of one member of a .npz in place."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    raw = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    mid = start + info.compress_size // 2
    raw[mid:mid + 64] = bytes(b ^ 0xFF for b in raw[mid:mid + 64])
    path.write_bytes(bytes(raw))


def test_load_names_the_path_of_a_corrupt_file(traj, tmp_path):
    good = traj.save(tmp_path / "good").read_bytes()
    np.save(tmp_path / "array.npy", np.zeros(3))
    corrupt = {"truncated": good[:len(good) // 2], "junk": b"not a trajectory at all", "empty": b"",
               "array": (tmp_path / "array.npy").read_bytes()}
    for name, data in corrupt.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(data)
        with pytest.raises(ValueError, match=f"{name}.npz: not a readable cavftc trajectory"):
            Trajectory.load(p)
    p = traj.save(tmp_path / "flipped")
    _flip_inside(p, "X.npy")  # zlib.error or a bad CRC, found only when X is read
    with pytest.raises(ValueError, match="flipped.npz: not a readable cavftc trajectory"):
        Trajectory.load(p)


def test_load_checks_shapes_and_kinds(traj, tmp_path):
    T, N = traj.X.shape[:2]
    bad = {"X": (np.zeros((T, N, 3)), rf"field X has shape \({T}, {N}, 3\), expected \({T}, {N}, 4\)"),
           "nearest": (np.zeros((T - 1, N)), rf"field nearest has shape \({T - 1}, {N}\), expected \({T}, {N}\)"),
           "route": (np.zeros(N + 1, dtype=np.int64), rf"field route has shape \({N + 1},\), expected \({N},\)"),
           "t": (np.zeros((T, 1)), "field t has shape"),
           "active": (np.zeros((T, N)), "field active holds float64 values, expected boolean ones"),
           "config_json": (np.asarray("{not json"), "field config_json is not a valid configuration")}
    for name, (value, match) in bad.items():
        p = _saved(traj, tmp_path / f"bad_{name}.npz", **{name: value})
        with pytest.raises(ValueError, match=f"bad_{name}.npz: {match}"):
            Trajectory.load(p)
    # every (T, N) field one vehicle short, consistently: N no longer matches the saved config
    short = {name: getattr(traj, name)[..., :N - 1] if getattr(traj, name).ndim == 1 else getattr(traj, name)[:, :N - 1]
             for name in ("X", "r", "r_nominal", "f", "f_hat", "xy", "heading", "active", "status", "nearest",
                          "power", "limit", "detected_at", "route", "present", "arrival")}
    p = _saved(traj, tmp_path / "short.npz", **short)
    with pytest.raises(ValueError, match=f"short.npz: .*{N - 1} vehicle slots.*demand.n_max = {N}"):
        Trajectory.load(p)


def test_same_seed_identical_and_seeds_differ(traj):
    again = rollout(CFG, None, seed=3, stop_when_done=False)
    for f in fields(Trajectory):
        a, b = getattr(traj, f.name), getattr(again, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b
    other = rollout(CFG, None, seed=4, stop_when_done=False)
    assert not np.array_equal(other.X, traj.X)


def test_config_forms(tmp_path):
    import yaml

    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(CFG.to_dict()))
    a = rollout(CFG, None, 1)
    b = rollout(CFG.to_dict(), None, 1)
    c = rollout(p, None, 1)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.X, c.X)
    assert json.loads(a.config_json) == CFG.to_dict()


def test_stop_when_done_ends_when_everyone_has_left(alone_cfg):
    _, sc = single_vehicle(alone_cfg)
    tr = rollout(alone_cfg, None, 0, scenario=sc)
    assert tr.status[-1, 0] == EXITED
    assert tr.t[-1] < alone_cfg.horizon
    assert round(tr.t[-1] / alone_cfg.decision_dt, 9) % 1 == 0  # ends on a decision step
    full = rollout(alone_cfg, None, 0, scenario=sc, stop_when_done=False)
    assert len(full.t) == alone_cfg.n_steps
    np.testing.assert_array_equal(full.X[:len(tr.t)], tr.X)


# ---------------------------------------------------------------------- memory
def test_a_recording_over_the_budget_is_refused_before_it_runs():
    with pytest.raises(ValueError, match="max_record_bytes"):
        rollout(CFG, None, 0, max_record_bytes=1000)
    # issue 8, case 10: one hour of 100 slots is 4.4 GB at 123 bytes per vehicle-step
    big = CFG.replace(horizon=3600.0, demand={"n_max": 100})
    assert rollout_module.record_bytes(big) == 360_000 * (100 * 123 + 8)
    with pytest.raises(ValueError, match=r"4\.43 GB .*horizon, lower demand\.n_max, or pass a larger max_record_bytes"):
        rollout(big, None, 0)


def test_the_record_bytes_count_every_recorded_array(traj):
    arrays = [getattr(traj, f.name) for f in fields(Trajectory)
              if isinstance(getattr(traj, f.name), np.ndarray) and getattr(traj, f.name).ndim >= 2]
    # xy and heading are views of one pose array
    nbytes = sum(a.nbytes for a in arrays) + traj.t.nbytes
    assert nbytes == rollout_module.record_bytes(CFG)


def test_an_episode_that_ends_early_holds_only_what_it_ran(short_roads):
    # 64 slots for 600 s would be 469 MB; the batch has left after about 50 s
    cfg = CAVConfig.from_dict({**short_roads, "demand": {"n_min": 1, "n_max": 64}, "horizon": 600.0})
    full = rollout_module.record_bytes(cfg)
    rollout(cfg.replace(horizon=10.0, demand={"n_max": 1}), None, 0)  # compile outside the measurement
    tracemalloc.start()
    try:
        tr = rollout(cfg, None, 0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(tr.t) < cfg.n_steps // 5
    assert peak < full / 4, (peak, full)


def test_recording_in_chunks_changes_nothing(monkeypatch):
    whole = rollout(CFG, NominalController(), seed=3, stop_when_done=False)
    monkeypatch.setattr(rollout_module, "CHUNK_BYTES", 1)  # one decision step a chunk
    chunked = rollout(CFG, NominalController(), seed=3, stop_when_done=False)
    for f in fields(Trajectory):
        a, b = getattr(whole, f.name), getattr(chunked, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f.name
            np.testing.assert_array_equal(a, b, err_msg=f.name)


# ---------------------------------------------------------------------- controllers
class Recorder:
    """Applies a constant lateral offset and records what it was shown."""

    name = "recorder"

    def __init__(self, dq=0.5):
        self.dq = dq
        self.inputs = []
        self.resets = []

    def reset(self, config, seed=None):
        self.resets.append((config, seed))

    def act(self, obs):
        self.inputs.append(obs)
        out = np.zeros((obs.X.shape[0], 2))
        out[:, 1] = self.dq
        return out


def test_controller_interface_and_inputs():
    ctrl = Recorder()
    assert isinstance(ctrl, Controller) and isinstance(NominalController(), Controller)
    tr = rollout(CFG, ctrl, seed=2, stop_when_done=False)
    assert ctrl.resets == [(CFG, 2)]
    assert len(ctrl.inputs) == CFG.n_steps // CFG.substeps
    assert tr.controller == "recorder"
    N = CFG.max_vehicles
    for d, view in enumerate(ctrl.inputs):
        assert view.t == pytest.approx(d * CFG.decision_dt)
        assert view.X.shape == (N, 4) and view.r_nominal.shape == (N, 2) and view.f_hat.shape == (N,)
        assert view.plan.shape[0] == N and view.detected.shape == (N,)
        k = d * CFG.substeps - 1  # trajectory row of the state at time t
        if k >= 0:
            active = tr.status[k] == DRIVING
            np.testing.assert_array_equal(view.active, active)
            np.testing.assert_array_equal(view.X[active], tr.X[k][active])
            assert np.all(view.X[~active] == 0.0)  # nothing is received from cars off the road
            np.testing.assert_array_equal(view.f_hat, tr.f_hat[k])
    # the lateral offset was applied: r_q = 0.5 (from the first step driven) and q settles to 0.5
    np.testing.assert_allclose(tr.r[tr.active & ~_entry_rows(tr)][:, 1], 0.5)
    np.testing.assert_array_equal(tr.r[_entry_rows(tr)], 0.0)  # nothing was applied before entering
    for i in np.flatnonzero(tr.active[-1]):
        k0 = int(np.flatnonzero(tr.active[:, i])[0])
        if tr.t[-1] - tr.t[k0] >= 6.0:  # settled: critically damped with a 1 s time constant
            assert abs(tr.X[-1, i, 1] - 0.5) < 0.02


def test_controller_r_nominal_matches_current_setpoints():
    ctrl = Recorder(dq=0.0)
    rollout(CFG, ctrl, seed=2, stop_when_done=False)
    from cavenv.schedule import build_scenario
    from cavenv.simulator import BatchScenario, SimState, advance

    params = SimParams.from_config(CFG)
    sc = build_scenario(CFG, params.inter, np.random.default_rng(2))
    batch = BatchScenario.stack([sc])
    st = SimState.initial(params, batch)
    for view in ctrl.inputs[:30]:
        np.testing.assert_array_equal(view.r_nominal, current_setpoints(params, batch, st)[0])
        np.testing.assert_array_equal(view.plan, sc.phases)
        st, _, _ = advance(params, batch, st, np.zeros((1, CFG.max_vehicles, 2)), CFG.substeps)


def test_nominal_controller_equals_no_controller(traj):
    tr = rollout(CFG, NominalController(), seed=3, stop_when_done=False)
    np.testing.assert_array_equal(tr.X, traj.X)
    np.testing.assert_array_equal(tr.r, traj.r)
    assert tr.controller == "nominal"


def test_sensor_bias_is_in_the_broadcast_state():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 6.0,
                               "faults": [{"vehicle": 0, "onset": 1.0, "kind": "sensor_bias", "magnitude": 0.3}]})
    _, sc = single_vehicle(cfg)
    ctrl = Recorder(dq=0.0)
    tr = rollout(cfg, ctrl, 0, scenario=sc, stop_when_done=False)
    view = ctrl.inputs[40]  # t = 4 s
    k = 40 * cfg.substeps - 1
    assert view.X[0, 0] - tr.X[k, 0, 0] == pytest.approx(0.3, abs=1e-9)


# ---------------------------------------------------------------------- summarize
def _hand_made():
    cfg = CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 3}, "dt": 0.5, "decision_dt": 0.5,
                               "horizon": 2.0, "speed_limit": 10.0, "delta": 2.0})
    T, N = 4, 3
    X = np.zeros((T, N, 4))
    X[..., 2] = [[10.0, 8.0, 0.0], [10.2, 6.0, 0.0], [9.0, 0.0, 0.0], [9.0, 0.0, 0.0]]
    status = np.array([[1, 1, 0], [1, 1, 0], [1, 3, 0], [2, 3, 0]], dtype=np.int8)
    nearest = np.array([[5.0, 5.0, 0.0], [1.0, 1.0, 0.0], [np.inf, 0.5, 0.0], [np.inf, np.inf, 0.0]])
    r_nom = np.zeros((T, N, 2))
    r = r_nom.copy()
    r[0, 0] = [1.0, 2.0]  # |dr|^2 = 5 while active
    r[2, 1] = [3.0, 0.0]  # vehicle 1 crashed there: only J counts it
    zeros = np.zeros((T, N))
    limit = np.zeros((T, N), dtype=np.int8)
    limit[1, 0], limit[2, 0] = LIMIT_BRAKE, LIMIT_GOVERNOR
    limit[0, 1], limit[2, 1] = LIMIT_ACCEL, LIMIT_BRAKE  # the second on the row vehicle 1 crashed: not driving
    return cfg, Trajectory(t=(np.arange(T) + 1) * 0.5, X=X, r=r, r_nominal=r_nom, f=zeros, f_hat=zeros, limit=limit,
                           xy=np.zeros((T, N, 2)), heading=zeros, active=status == DRIVING, status=status,
                           nearest=nearest, power=np.full((T, N), 1000.0) * (status == DRIVING),
                           detected_at=np.full(N, np.inf), route=np.zeros(N, dtype=np.int64),
                           present=np.array([True, True, False]), arrival=np.array([0.0, 0.0, np.nan]),
                           config_json=json.dumps(cfg.to_dict()), seed=7, controller="hand")


def test_summarize_known_answers():
    cfg, tr = _hand_made()
    m = summarize(tr)
    assert set(m) == SUMMARY_KEYS
    assert m["controller"] == "hand" and m["seed"] == 7
    assert m["vehicles"] == 2
    assert m["exited"] == 1 and m["collisions"] == 1
    assert m["min_distance_m"] == 0.5  # the step vehicle 1 crashed on counts (issue 8, case 5)
    assert m["delta_violation_steps"] == 3  # both vehicles at row 1, vehicle 1 at its crash row 2
    assert m["delta_violation_s"] == 1.0  # two time steps with a violation
    speeds = np.array([10.0, 8.0, 10.2, 6.0, 9.0])
    assert m["mean_speed_ratio"] == pytest.approx(speeds.mean() / 10.0)
    assert m["speeding_s"] == 0.5  # 10.2 > 10 + 0.05 once
    assert m["max_decel_mps2"] == pytest.approx(4.0)  # vehicle 1: 8 -> 6 m/s in 0.5 s
    assert m["limit_s"] == 1.0 and m["governor_s"] == 0.5  # vehicle-seconds while driving
    assert m["energy_kJ"] == pytest.approx(5 * 1000.0 * 0.5 / 1e3)  # 5 driving vehicle-steps at 1 kW
    assert m["energy_kJ_per_km"] == pytest.approx(2.5 / (speeds.sum() * 0.5 / 1e3))
    # J also integrates the step vehicle 1 crashed on (speed 0, |dr|^2 = 9) and the one vehicle 0
    # left the road on (speed 9), as the kernel does (metrics.driven_rows)
    J = (np.sum((10.0 - speeds) ** 2) + 10.0 ** 2 + 1.0 + cfg.reward.setpoint_weight * (5.0 + 9.0)) * 0.5
    assert m["J"] == pytest.approx(J)
    assert m["duration_s"] == 2.0
    json.dumps(m)  # ready for JSON


def test_summarize_of_a_real_rollout(traj):
    m = summarize(traj)
    assert set(m) == SUMMARY_KEYS
    assert m["vehicles"] == int(traj.present.sum())
    assert m["collisions"] == int(np.sum(traj.status[-1] == CRASHED))
    assert m["duration_s"] == pytest.approx(CFG.horizon)
    assert 0.0 < m["mean_speed_ratio"] <= 1.0 + CFG.speed_tolerance / CFG.speed_limit
    assert m["J"] >= 0.0 and np.isfinite(m["J"])
