r"""A bridge to highway-env: our closed loop, controllers and diagnosis on its kinematic-bicycle vehicles.

The paper designs its controller on the linear closed-loop model (2)-(5) and asks in Sec. VII.C how it
fares on realistic, nonlinear vehicle dynamics (:math:`\aleph(x)` of (22)).  This module runs one
episode of a :class:`~cavenv.config.CAVConfig` on highway-env's vehicles (the optional extra ``highway``,
``highway-env``), with everything above the plant unchanged: the same scenario (demand, routes, the
reserved speed profiles r* of :mod:`cavenv.schedule`), the same controllers (any
:class:`~cavenv.controller.Controller`, called with the same :class:`~cavenv.controller.ControllerInput`
every ``decision_dt``), the same fault signals (:mod:`cavenv.faults`), the same physical limits
(:mod:`cavenv.vehicle_limits`), the same diagnosis (:func:`cavenv.diagnosis.diagnose`, the very njit
function the kernel runs, on arrays the bridge keeps) and a :class:`~cavenv.rollout.Trajectory` that
:func:`cavenv.metrics.summarize` and :func:`cavenv.metrics.traffic_metrics` read as they read ours.

**The road.**  :func:`highway_network` builds a highway-env ``RoadNetwork`` whose lanes are our
intersection (:class:`~cavenv.geometry.Intersection`, same plane coordinates: x east, y north, the box
centred at the origin): per route an approach ``StraightLane`` (``approach_length`` [m]), a box lane (a
``StraightLane`` of 2H [m] straight through, a ``CircularLane`` of radius H + o [m] about the near-left
corner for a left turn, H - o [m] about the near-right one for a right turn) and an exit ``StraightLane``
(``exit_length`` [m]), shared by the routes that share them.  highway-env's own ``intersection-v1`` network
is not used: its lanes are 4 m wide, its turn radii 9 m and 13 m and its approaches 100 m, ours 3.5 m,
9.75 m and 13.25 m and 200 m by default.  (highway-env's viewer draws y downwards, so our right-hand
map would look mirrored there; rendering is not part of this module.)

**One physics step** (dt [s], our config's) of vehicle i, from t = k dt:

.. math::

    r_{p,i} = r^*_{p,i}(t + dt/2) + \Delta r_{p,i},\qquad
    u^c_i = k_c (y_{\dot p, j} - y_{\dot p, i}),\qquad
    a^{cmd}_i = k_p (r_{p,i} - p_i) - k_d \dot p_i + u^c_i,

    a_i = \mathrm{sat}_{[-b_{max}, a_{max}]}(a^{cmd}_i + f_i) + a^d_i,

the loop of (2) with the coupling of (4) (j the coupled same-lane predecessor, the ideal channel), the
fault f_i of (2) (:func:`cavenv.faults.fault_accel`: bias, ramp, loss of effectiveness, sensor bias,
stop) and the limits (:func:`cavenv.vehicle_limits.saturate`; air drag (21) when ``vehicle.air_drag``).
The governor at M + tolerance and the speed floor act on highway-env's speed: a is lowered so that
``speed + a dt`` stays within [0, M + tolerance] [m/s].  a is highway-env's ``acceleration`` action;
its ``steering`` comes from highway-env's own lane follower (``ControlledVehicle.steering_control``,
following the vehicle's route lane by lane with ``follow_road``); highway-env's ``Road.step``
integrates its kinematic bicycle and checks its collisions.  Then the states are read back: the
along-route position p [m] is the vehicle's longitudinal coordinate on its current route lane
(highway-env's ``local_coordinates``) plus the lengths of the route's lanes before it, q [m] its
lateral coordinate (to the left, as in (1)), p_dot [m/s] its speed (the odometer's, which the
acceleration integrates) and q_dot [m/s] its lateral velocity speed sin(heading + beta - lane
heading), beta the bicycle's slip angle.  (The along-route component speed cos(heading + beta - lane
heading) is not used for p_dot: beta follows the steering without lag, and the steering jumps when the
lane follower switches to the next lane, so that component jumps by up to 2 % at the end of a turn, a
step of the speed that no actuator made; the loop and the estimators would read it as a 10 m/s^2
deceleration and a 0.2 m/s^2 fault.)  From there on the step
is the kernel's (:mod:`cavenv.simulator`): exits, footprint collisions, the energy of (23)-(24),
entries (:func:`cavenv.simulator.entry_clear`), measurement and diagnosis (the adaptive observer of
(13)-(15) or the Kalman filter of VII.B) with the same update equations, and the record.

**What differs from our plant** (the model mismatch this bridge exists to show):

* *Integration*: highway-env's forward Euler (position + speed dt with the speed at the start of the
  step, then speed + a dt) with the acceleration command held over the step (a loop sampled at 1/dt),
  instead of the exact zero-order hold of the continuous loop (2) with r held
  (:mod:`cavenv.group_model`): the position advances a dt^2 / 2 [m] less per step (0.5 mm at
  9 m/s^2, dt = 0.01 s), which the loop carries as a lag of k_d a dt / (2 k_p) [m] through a phase of
  constant acceleration.
* *Kinematic bicycle and steering*: the heading turns at speed sin(beta) / (L/2) with
  beta = atan(tan(delta) / 2), delta the lane follower's steering angle (at most pi/3); the loop's
  acceleration acts along the heading + beta, not along the route.
* *Lateral deviation*: q is highway-env's lateral offset from the lane centre (the lane follower
  switches to the next lane 2.5 m before a lane ends, so it cuts into the turns: up to 0.6 m on a
  left turn of ``configs/reproduce.yaml``); our plant has q = 0 for every shipped controller.  Inside a
  curve the projection p advances faster than the speed the loop damps with, so a turning car runs
  ahead of its plan (0.36 m to 0.58 m measured on left turns).  Delta r_q is recorded but not applied (the steering is
  highway-env's); every shipped controller sets it to 0.
* *Collisions*: a vehicle crashes (status CRASHED, stopped for good, an obstacle on the road) when
  our footprint check (:func:`cavenv.safety.rectangles_overlap`, ``vehicle.length`` x
  ``vehicle.width``, at highway-env's poses) **or** highway-env's ``crashed`` flag says so; both
  are reported separately (:class:`HighwayRun`).  highway-env flags a pair one step ahead (its
  polygons swept over dt) and pushes it apart, so its flag can come first or alone.  Its vehicles
  get our ``length`` and ``width``.
* *The estimators' model* is still the linear ZOH loop (their matrices are our plant's), so on
  highway-env's plant f_hat carries the mismatch even without a fault: the held acceleration misses the
  loop's own response within the step, a bias of about (k_p p_dot + k_d a) dt / 2 [m/s^2] in the adaptive
  observer's f_hat (measured: 0.017 on ``configs/reproduce.yaml``'s slow loop, 0.067 cruising and up
  to 0.083 on the paper's k_p = 1, k_d = 2, against the threshold 0.1).  The Kalman filter, whose
  default noise floors (0.1 mm, 0.1 mm/s) make it trust every step, turns the a dt^2 / 2 position
  mismatch into f_hat spikes of 0.3-0.5 m/s^2 at the schedule's acceleration changes and declares
  healthy cars faulty there (paper's example); use the adaptive observer on this plant.
* *Energy*: (23)-(24) from highway-env's speed (the vehicle's, not its along-route component).

Not modelled by the bridge (``ValueError`` naming the field): a lossy or delayed V2V channel
(only the ideal channel of (4)), process noise and sensor noise.  Per-vehicle Python objects cannot be
avoided on highway-env's side; the bridge's own computations (inputs, faults, limits, footprints,
diagnosis) run on (N,) arrays in a few compiled functions per step.
"""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import CAVConfig, make_config
from .controller import Controller, ControllerInput
from .diagnosis import EST_KALMAN, EST_NONE, EST_OBSERVER, diagnose, diagnosis_workspace, new_estimators
from .estimator_layout import E_DETECTED, E_FHAT, N_U, U_C, U_DRAG, U_LIMIT, U_RP, U_RQ, W_U, W_Y
from .faults import fault_accel, sensor_offset
from .geometry import (
    C_BX,
    C_BY,
    C_CX,
    C_CY,
    C_EX,
    C_EY,
    C_KIND,
    C_LBOX,
    C_LIN,
    C_LTOT,
    C_R,
    C_X0,
    C_XE,
    C_Y0,
    C_YE,
    Intersection,
    route_elevation,
)
from .metrics import summarize
from .rollout import DEFAULT_MAX_RECORD_BYTES, Trajectory, check_delta_r, record_bytes
from .safety import rectangles_overlap
from .schedule import Scenario, build_scenario, setpoint_p
from .simulator import (
    N_ACC,
    P_AERO,
    P_ETA,
    P_FMAX,
    P_GAMMA,
    P_HOLD,
    P_LAMBDA,
    P_MASS,
    P_REGEN,
    P_ROLL,
    P_THRESH,
    P_WEIGHT,
    SimParams,
    entry_clear,
)
from .status import CRASHED, DRIVING, EXITED, WAITING, coupled_predecessor, on_road
from .v2v_channel import N_MSG
from .vehicle_limits import GOVERNED, GOVERNOR_TOL, LIMIT_GOVERNOR, saturate

MISSING_EXTRA = ("highway-env is not installed: the highway-env bridge needs the optional extra "
                 "(pip install -c constraints.txt -e '.[highway]')")
_ESTIMATOR_CODES = {"none": EST_NONE, "adaptive_observer": EST_OBSERVER, "kalman": EST_KALMAN}
N_SEGMENTS = 3  # lanes of a route: approach, box, exit


def _highway_env():
    """The highway-env modules the bridge uses, imported on first use (an optional extra)."""
    try:
        from highway_env.road.lane import CircularLane, LineType, StraightLane
        from highway_env.road.road import Road, RoadNetwork
        from highway_env.vehicle.controller import ControlledVehicle
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(MISSING_EXTRA) from exc
    return CircularLane, LineType, StraightLane, Road, RoadNetwork, ControlledVehicle


def require_highway_env() -> None:
    """Raise ``ImportError`` (saying how to install it) unless the optional extra is installed."""
    _highway_env()


@functools.cache
def vehicle_class(length: float, width: float) -> type:
    """highway-env's ``ControlledVehicle`` with our footprint, ``length`` x ``width`` [m] (highway-env's
    default car is 5 m x 2 m; its ``LENGTH`` is also the bicycle's wheelbase scale).

    Its acceleration is set by :meth:`cav_act` (our loop's), its steering by highway-env's lane follower.
    ``on_state_update`` does not search the whole network for the closest lane (highway-env's default,
    which in the crossing box can return a crossing route's lane, and scans every lane per vehicle and
    step): the bridge keeps ``lane_index`` / ``lane`` on the vehicle's own route.
    """
    ControlledVehicle = _highway_env()[-1]

    class CAVVehicle(ControlledVehicle):
        LENGTH = float(length)
        WIDTH = float(width)

        def cav_act(self, acceleration: float) -> None:
            """Follow the route's lanes (highway-env's steering control); accelerate at ``acceleration``
            [m/s^2]."""
            self.follow_road()
            self.action = {"steering": self.steering_control(self.target_lane_index),
                           "acceleration": float(acceleration)}

        def on_state_update(self) -> None:  # the bridge tracks the lane along the route
            pass

    CAVVehicle.__name__ = CAVVehicle.__qualname__ = "CAVVehicle"
    return CAVVehicle


def highway_network(inter: Intersection, speed_limit: float = 20.0) -> tuple:
    """(RoadNetwork, lanes) of our intersection: ``lanes[r]`` the three highway-env lane indices
    (approach, box, exit) of route r (module docstring).  Lanes are as wide as ours and carry
    ``speed_limit`` [m/s] only for display; p [m] along route r on lane m is its longitudinal
    coordinate there plus the lengths of the lanes before it (``approach_length``, the box path)."""
    CircularLane, LineType, StraightLane, _, RoadNetwork, _ = _highway_env()
    cfg, table = inter.cfg, inter.table
    w = cfg.lane_width
    net = RoadNetwork()
    none, striped = LineType.NONE, LineType.STRIPED
    approach_lanes: dict[tuple, tuple] = {}
    exit_lanes: dict[tuple, tuple] = {}
    lanes = []
    for route in inter.routes:
        row = table[route.index]
        key_in, key_out = (route.approach, route.lane), (route.exit_road, route.exit_lane)
        start, entry = row[C_X0:C_Y0 + 1], row[C_BX:C_BY + 1]
        exit_pt, exit_h = row[C_XE:C_YE + 1], row[C_EX:C_EY + 1]
        node_box, node_out = f"box_{route.approach}{route.lane}", f"out_{route.exit_road}{route.exit_lane}"
        if key_in not in approach_lanes:
            net.add_lane(f"in_{route.approach}{route.lane}", node_box,
                         StraightLane(start, entry, width=w, line_types=(striped, striped),
                                      speed_limit=speed_limit))
            approach_lanes[key_in] = (f"in_{route.approach}{route.lane}", node_box, 0)
        if key_out not in exit_lanes:
            net.add_lane(node_out, f"end_{route.exit_road}{route.exit_lane}",
                         StraightLane(exit_pt, exit_pt + cfg.exit_length * exit_h, width=w,
                                      line_types=(striped, striped), speed_limit=speed_limit))
            exit_lanes[key_out] = (node_out, f"end_{route.exit_road}{route.exit_lane}", 0)
        elif not np.allclose(net.get_lane(exit_lanes[key_out]).start, exit_pt, atol=1e-9):
            raise AssertionError(f"route {route.index}: its exit lane does not start where the shared one does")
        if row[C_KIND] == 0.0:
            box = StraightLane(entry, exit_pt, width=w, line_types=(none, none), speed_limit=speed_limit)
        else:
            centre, radius = row[C_CX:C_CY + 1], row[C_R]
            phase = math.atan2(entry[1] - centre[1], entry[0] - centre[0])
            left = row[C_KIND] > 0.0  # counter-clockwise in our (y-up) plane: highway-env's "clockwise"
            box = CircularLane(centre, radius, phase, phase + (0.5 if left else -0.5) * math.pi, clockwise=left,
                               width=w, line_types=(none, none), speed_limit=speed_limit)
        net.add_lane(node_box, node_out, box)
        box_index = (node_box, node_out, len(net.graph[node_box][node_out]) - 1)
        lanes.append((approach_lanes[key_in], box_index, exit_lanes[key_out]))
    return net, tuple(lanes)


def check_supported(cfg: CAVConfig) -> None:
    """Raise ``ValueError`` naming the field for what the bridge does not model."""
    if not cfg.channel_ideal:
        raise ValueError("channel: the highway-env bridge models only the ideal V2V channel of (4) (drop_model "
                         "'none', delay 0, no jitter, beacon_period <= dt)")
    nz = cfg.noise
    for name in ("process_accel", "position", "speed"):
        if getattr(nz, name) > 0.0:
            raise ValueError(f"noise.{name}: {getattr(nz, name)}; the highway-env bridge runs without process and "
                             "sensor noise (set it to 0)")


@dataclass(frozen=True)
class HighwayRun:
    """One episode on highway-env (:func:`run_highway`).

    ``trajectory``: the record, field for field as :func:`cavenv.rollout.rollout`'s (X is the state read
    back from highway-env, ``xy`` / ``heading`` its poses); ``footprint_crash_at`` and
    ``highway_crash_at`` (N,) [s]: when our footprint check and highway-env's ``crashed`` flag first
    saw each vehicle in a collision (inf: never); ``wall_s`` [s] the episode's wall time.
    """

    trajectory: Trajectory
    footprint_crash_at: np.ndarray
    highway_crash_at: np.ndarray
    wall_s: float


def summarize_highway(run: HighwayRun) -> dict:
    """:func:`cavenv.metrics.summarize` of the run's trajectory (``collisions``: vehicles crashed by
    either check), plus ``plant`` ("highway-env"), ``collisions_footprint`` and
    ``collisions_highway_env`` (vehicles each check saw in a collision), ``max_lateral_m`` (largest
    |q| [m] of a driving vehicle) and ``wall_s``."""
    traj = run.trajectory
    out = summarize(traj)
    q = np.abs(traj.X[..., 1])[traj.active]
    out.update({"plant": "highway-env",
                "collisions_footprint": int(np.isfinite(run.footprint_crash_at).sum()),
                "collisions_highway_env": int(np.isfinite(run.highway_crash_at).sum()),
                "max_lateral_m": float(q.max()) if q.size else 0.0,
                "wall_s": float(run.wall_s)})
    return out


# ------------------------------------------------------------------------------------- compiled phases
@njit(cache=True)
def _inputs(t, dt, status, X, Y, speed, phases, pred, dr, fault, kp, kd, kc, edec, a_max, b_max, v_gov, c_drag,
            r_p, rn, f_out, accel, limit, u_msg):
    r"""The inputs of every driving vehicle at t = k dt [s] (module docstring), held over the step:
    the set-point ``r_p`` and r*_p ``rn`` [m] (r* at t + dt/2), the fault ``f_out`` [m/s^2]
    (:func:`cavenv.faults.fault_accel`), the acceleration ``accel`` [m/s^2] highway-env applies (the
    actuator's limits, the drag, then the governor and the speed floor on highway-env's ``speed``
    [m/s]), the LIMIT_* code ``limit`` and the message's inputs ``u_msg`` (N, N_U)."""
    for i in range(status.shape[0]):
        if status[i] != DRIVING:
            continue
        j = coupled_predecessor(pred, status, i)
        uc = kc * (Y[j, 2] - Y[i, 2]) if j >= 0 else 0.0
        rn[i] = setpoint_p(phases, i, j, t + 0.5 * dt, kp, kd, kc)
        r_p[i] = rn[i] + dr[i, 0]
        a_cmd = kp * (r_p[i] - X[i, 0]) - kd * X[i, 2] + uc
        f, hold = fault_accel(fault[i, 0], fault[i, 1], fault[i, 2], fault[i, 3], t, a_cmd, X[i, 2], kp, edec)
        f_out[i] = f
        a, code = saturate(a_cmd + f, a_max, b_max)
        v0 = speed[i]
        if c_drag > 0.0:
            a -= c_drag * v0 * abs(v0)
        limit[i] = code
        msg_code = code
        v1 = v0 + a * dt
        if v1 > v_gov:  # the governor holds the speed at v_gov
            a = (v_gov - v0) / dt
            msg_code += GOVERNED
            if v1 - v_gov > GOVERNOR_TOL:
                limit[i] = LIMIT_GOVERNOR
        if hold or v0 + a * dt < 0.0:  # the brakes hold the car at a standstill
            a = -v0 / dt
        accel[i] = a
        u_msg[i, U_RP], u_msg[i, U_RQ], u_msg[i, U_C] = r_p[i], dr[i, 1], uc
        u_msg[i, U_DRAG] = -c_drag * Y[i, 2] * abs(Y[i, 2])
        u_msg[i, U_LIMIT] = msg_code


@njit(cache=True)
def _safety(status, pose, hw_crashed, hl, hw, nearest, crashed_now, fp_now):
    """Footprint collisions and nearest centre distances (6) [m] of the vehicles on the road after the
    step, as the kernel's ``pairwise_safety``; a driving vehicle that overlaps another, or that
    highway-env flagged ``hw_crashed``, becomes CRASHED (``crashed_now``; ``fp_now``: by our check)."""
    N = status.shape[0]
    nearest[:] = np.inf
    for i in range(N):
        if not on_road(status[i]):
            continue
        for j in range(i + 1, N):
            if not on_road(status[j]):
                continue
            dx, dy = pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]
            d = np.sqrt(dx * dx + dy * dy)
            nearest[i] = min(nearest[i], d)
            nearest[j] = min(nearest[j], d)
            if rectangles_overlap(pose[i, 0], pose[i, 1], pose[i, 2], pose[j, 0], pose[j, 1], pose[j, 2], hl, hw):
                fp_now[i] = True
                fp_now[j] = True
    for i in range(N):
        if status[i] == DRIVING and (fp_now[i] or hw_crashed[i]):
            status[i] = CRASHED
            crashed_now[i] = True


@njit(cache=True)
def _diagnose_all(kind, fresh, Y, u_msg, kn, tn, ring, dm, dt, lam, gamma, thresh, hold_time, f_max, est, Pcov,
                  work):
    """The kernel's ``diagnose_received`` with the ideal channel: every vehicle that sent a fresh message
    at step kn (t = tn [s]) is diagnosed on it (:func:`cavenv.diagnosis.diagnose`)."""
    for j in range(fresh.shape[0]):
        if not fresh[j]:
            continue
        for c in range(4):
            work[W_Y, c] = Y[j, c]
        for c in range(N_U):
            work[W_U, c] = u_msg[j, c]
        diagnose(kind, 0, j, kn, tn, ring, 0, dm, dt, lam, gamma, thresh, hold_time, f_max, est, Pcov, work)


@njit(cache=True)
def _setpoints_now(t, phases, pred, status, kp, kd, kc, out):
    """r*_p [m] at t [s] of the driving vehicles, with the coupling that is on now (as
    :func:`cavenv.simulator.current_setpoints`)."""
    for i in range(status.shape[0]):
        if status[i] == DRIVING:
            out[i, 0] = setpoint_p(phases, i, coupled_predecessor(pred, status, i), t, kp, kd, kc)


# ------------------------------------------------------------------------------------------- the bridge
class HighwayBridge:
    """One scenario of ``config`` on a highway-env ``Road`` (module docstring).

    ``reset(scenario)`` places the vehicles due at t = 0; ``controller_input()`` is what a controller
    sees now (as :func:`cavenv.episode.controller_input`); ``step(delta_r)`` advances one physics step
    with the set-point increments ``delta_r`` (N, 2) [m] and returns its record row.
    """

    def __init__(self, config: CAVConfig | dict | str | None = None):
        self.cfg = cfg = make_config(config)
        check_supported(cfg)
        self.params = SimParams.from_config(cfg)
        self.inter = self.params.inter
        self.network, self.route_lanes = highway_network(self.inter, cfg.speed_limit)
        self.vehicle_cls = vehicle_class(cfg.vehicle.length, cfg.vehicle.width)
        table = self.inter.table
        self.offsets = np.stack([np.zeros(len(table)), table[:, C_LIN], table[:, C_LIN] + table[:, C_LBOX]], axis=1)
        self.lane_objects = [[self.network.get_lane(ix) for ix in lanes] for lanes in self.route_lanes]
        s = self.params.scalars
        v = cfg.vehicle
        self._gains = (v.kp, v.kd, v.kc, v.emergency_decel, v.max_accel if v.limits else np.inf,
                       v.max_brake if v.limits else np.inf,
                       cfg.speed_limit + cfg.speed_tolerance if v.limits else np.inf,
                       s[P_AERO] / s[P_MASS] if v.air_drag else 0.0)
        self._diag = (_ESTIMATOR_CODES[cfg.diagnosis.estimator], s[P_LAMBDA], s[P_GAMMA], s[P_THRESH], s[P_HOLD],
                      s[P_FMAX])
        self._energy = (s[P_MASS], s[P_AERO], s[P_ROLL], s[P_ETA], s[P_REGEN], s[P_WEIGHT], cfg.intersection.grade)
        self.scenario: Scenario | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, scenario: Scenario, seed: int = 0) -> None:
        """Start ``scenario``: a fresh highway-env ``Road`` on the network, the vehicles due at t = 0 on it
        (their first messages start the estimators)."""
        Road = _highway_env()[3]
        self.scenario = sc = scenario
        N = len(sc.present)
        self.road = Road(network=self.network, vehicles=[], np_random=np.random.RandomState(seed % 2 ** 32),
                         record_history=False)
        self.k = 0
        self.vehicles: list = [None] * N
        self._status2 = np.zeros((1, N), dtype=np.int8)
        self.status = self._status2[0]
        self._route2 = np.ascontiguousarray(sc.route[None])
        self._phases2 = np.ascontiguousarray(sc.phases[None])
        self.phases, self.pred = self._phases2[0], np.ascontiguousarray(sc.pred)
        self.fault = np.ascontiguousarray(sc.fault)
        self.X, self.Y = np.zeros((N, 4)), np.zeros((N, 4))
        self.speed = np.zeros(N)
        self.pose = np.zeros((N, 3))
        self.seg = np.zeros(N, dtype=np.int64)
        self.nearest = np.full(N, np.inf)
        self.est, self.Pcov = new_estimators(1, N), np.zeros((1, N, 5, 5))
        self._ring, self._work = np.zeros((1, N, 1, N_MSG)), diagnosis_workspace()
        self._acc = np.zeros((1, N, N_ACC))
        self.u_msg = np.zeros((N, N_U))
        self.footprint_crash_at, self.highway_crash_at = np.full(N, np.inf), np.full(N, np.inf)
        self.f_now = np.zeros(N)
        moved = np.zeros(N, dtype=bool)
        self._enter_and_diagnose(0, moved)

    @property
    def done(self) -> bool:
        """No vehicle of the scenario is waiting to enter or driving any more."""
        return not bool(np.any((self.status <= DRIVING) & self.scenario.present))

    def controller_input(self, f_true: np.ndarray | None = None) -> ControllerInput:
        """What a controller sees now (the ideal channel: the vehicles' measurements, age 0)."""
        cfg, st = self.cfg, self.status
        t = self.k * cfg.dt
        driving, wrecked = st == DRIVING, st == CRASHED
        r_nom = np.zeros((len(st), 2))
        v = cfg.vehicle
        _setpoints_now(t, self.phases, self.pred, st, v.kp, v.kd, v.kc, r_nom)
        detected = np.isfinite(self.est[0, :, E_DETECTED])
        return ControllerInput(t=t, X=np.where(driving[:, None], self.Y, 0.0), active=driving.copy(),
                               r_nominal=r_nom, f_hat=self.est[0, :, E_FHAT].copy(), detected=detected,
                               route=self.scenario.route, pred=self.pred, plan=self.phases, f_true=f_true,
                               age=np.where(st != WAITING, 0.0, np.inf),
                               wrecks=np.where(wrecked[:, None], self.Y, np.nan))

    def step(self, delta_r: np.ndarray) -> tuple:
        """One physics step from t = k dt with set-point increments ``delta_r`` (N, 2) [m]; returns the
        record row (X, r*_p, f, pose, status, nearest, f_hat, power, limit) at t + dt."""
        cfg, dt = self.cfg, self.cfg.dt
        N, st = len(self.status), self.status
        t = self.k * dt
        kp, kd, kc, edec, a_max, b_max, v_gov, c_drag = self._gains
        rn, r_p, f, accel = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N)
        limit = np.zeros(N, dtype=np.int8)
        dr = np.ascontiguousarray(delta_r, dtype=np.float64)
        _inputs(t, dt, st, self.X, self.Y, self.speed, self.phases, self.pred, dr, self.fault, kp, kd, kc, edec,
                a_max, b_max, v_gov, c_drag, r_p, rn, f, accel, limit, self.u_msg)
        moved = st == DRIVING
        p_old, v_old = self.X[:, 0].copy(), self.speed.copy()
        for i in np.flatnonzero(moved | (st == CRASHED)):
            veh = self.vehicles[i]
            if moved[i]:
                veh.cav_act(accel[i])
            else:  # a wreck stands
                veh.speed = 0.0
                veh.action = {"steering": 0.0, "acceleration": 0.0}
        self.road.step(dt)
        hw_crashed = np.zeros(N, dtype=bool)
        for i in np.flatnonzero(moved | (st == CRASHED)):
            hw_crashed[i] = self._read_back(i)
        # exits (the end of the route), then collisions among the vehicles still on the road
        exited = moved & (self.X[:, 0] >= self.inter.table[self.scenario.route, C_LTOT])
        for i in np.flatnonzero(exited):
            st[i] = EXITED
            self.road.vehicles.remove(self.vehicles[i])
            self.vehicles[i] = None
        crashed_now, fp_now = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
        hw_now = hw_crashed & (st == DRIVING)
        hl, hw = 0.5 * cfg.vehicle.length, 0.5 * cfg.vehicle.width
        _safety(st, self.pose, hw_now, hl, hw, self.nearest, crashed_now, fp_now)
        tn = (self.k + 1) * dt
        newly_fp = fp_now & ~np.isfinite(self.footprint_crash_at)
        self.footprint_crash_at[newly_fp] = tn
        newly_hw = hw_crashed & ~np.isfinite(self.highway_crash_at)
        self.highway_crash_at[newly_hw] = tn
        for i in np.flatnonzero(crashed_now | (fp_now & (st == CRASHED))):
            self.X[i, 2:] = 0.0
            self.speed[i] = 0.0
            self.vehicles[i].speed = 0.0
        power = self._power(moved, crashed_now, p_old, v_old)
        self.k += 1
        self._enter_and_diagnose(self.k, moved)
        self.f_now = np.where(moved, f, 0.0)
        return (self.X.copy(), np.where(moved, rn, 0.0), self.f_now, self.pose.copy(), st.copy(),
                self.nearest.copy(), self.est[0, :, E_FHAT].copy(), power, np.where(moved, limit, 0))

    # ------------------------------------------------------------------ pieces of a step
    def _read_back(self, i: int) -> bool:
        """Vehicle i's state from highway-env into X (along its route: p, q, p_dot, q_dot), ``speed``
        and ``pose``; returns highway-env's ``crashed`` flag."""
        veh, r = self.vehicles[i], int(self.scenario.route[i])
        if veh.speed < 0.0:  # the brakes hold (the Euler step may leave -0 or round-off)
            veh.speed = 0.0
        lanes, m = self.lane_objects[r], int(self.seg[i])
        lon, lat = lanes[m].local_coordinates(veh.position)
        while m < N_SEGMENTS - 1 and lon > lanes[m].length:
            m += 1
            lon, lat = lanes[m].local_coordinates(veh.position)
        self.seg[i] = m
        veh.lane_index, veh.lane = self.route_lanes[r][m], lanes[m]
        beta = math.atan(0.5 * math.tan(veh.action["steering"]))
        ang = veh.heading + beta - lanes[m].heading_at(lon)
        sp = float(veh.speed)
        self.X[i] = (self.offsets[r, m] + lon, lat, sp, sp * math.sin(ang))
        self.speed[i] = sp
        self.pose[i] = (veh.position[0], veh.position[1], math.atan2(math.sin(veh.heading), math.cos(veh.heading)))
        return bool(veh.crashed)

    def _power(self, moved, crashed_now, p_old, v_old) -> np.ndarray:
        """Battery power [W] of (24) over the step of every vehicle that drove in it (the kernel's
        ``integrals``, from highway-env's speed)."""
        mass, aero, roll, eta, regen, weight, grade = self._energy
        dt = self.cfg.dt
        v_new = np.where(crashed_now, v_old, self.speed)
        vm = 0.5 * (v_new + v_old)
        work = 0.5 * mass * (v_new ** 2 - v_old ** 2) + (aero * vm * vm + roll) * vm * dt
        if grade != 0.0:
            table, route = self.inter.table, self.scenario.route
            for i in np.flatnonzero(moved):
                work[i] += weight * (route_elevation(table, route[i], self.X[i, 0], grade)
                                     - route_elevation(table, route[i], p_old[i], grade))
        power = np.where(work > 0.0, work / eta, work * regen) / dt
        return np.where(moved, power, 0.0)

    def _enter_and_diagnose(self, kn: int, moved: np.ndarray) -> None:
        """The end of step kn - 1 (t = kn dt): the vehicles due by kn enter if their entry is clear
        (:func:`cavenv.simulator.entry_clear`), then every vehicle on the road or that drove measures
        its state (y = X, plus a ``sensor_bias`` fault's offset) and the fresh messages are diagnosed."""
        cfg, sc, st = self.cfg, self.scenario, self.status
        tn = kn * cfg.dt
        hl, hw = 0.5 * cfg.vehicle.length, 0.5 * cfg.vehicle.width
        fresh = moved & (st != CRASHED)
        due = (st == WAITING) & sc.present & (kn >= sc.start_step)
        for i in np.flatnonzero(due):
            if entry_clear(0, i, self.inter.table, self._route2, self._phases2, self._status2, self.pose,
                           hl + 0.5 * cfg.delta, hw, self.nearest, self._acc):
                self._place(i)
                fresh[i] = True
        send = fresh | (st == DRIVING) | (st == CRASHED)
        for i in np.flatnonzero(send):
            self.Y[i] = self.X[i]
            self.Y[i, 0] += sensor_offset(self.fault[i, 0], self.fault[i, 1], self.fault[i, 2], tn)
        kind, lam, gamma, thresh, hold, f_max = self._diag
        _diagnose_all(kind, fresh, self.Y, self.u_msg, kn, tn, self._ring, self.params.matrices, cfg.dt, lam, gamma,
                      thresh, hold, f_max, self.est, self.Pcov, self._work)

    def _place(self, i: int) -> None:
        """Put vehicle i on highway-env's road at its entry (s_0 [m] along its route, speed v_0 [m/s])."""
        r, sc = int(self.scenario.route[i]), self.scenario
        s0, v0 = float(sc.phases[i, 0, 1]), float(sc.phases[i, 0, 2])
        m = int(np.searchsorted(self.offsets[r], s0, side="right") - 1)
        lane, lon = self.lane_objects[r][m], s0 - self.offsets[r, m]
        veh = self.vehicle_cls(self.road, lane.position(lon, 0.0), lane.heading_at(lon), v0,
                               target_lane_index=self.route_lanes[r][m], target_speed=v0,
                               route=list(self.route_lanes[r][m:]))
        veh.lane_index, veh.lane = self.route_lanes[r][m], lane
        self.road.vehicles.append(veh)
        self.vehicles[i] = veh
        self.status[i] = DRIVING
        self.seg[i] = m
        self.X[i] = (s0, 0.0, v0, 0.0)
        self.speed[i] = v0
        self.pose[i] = (*lane.position(lon, 0.0), math.atan2(math.sin(lane.heading_at(lon)),
                                                            math.cos(lane.heading_at(lon))))


def run_highway(config: CAVConfig | dict | str | None = None, controller: Controller | None = None, seed: int = 0,
                scenario: Scenario | None = None, stop_when_done: bool = True,
                max_record_bytes: int | None = DEFAULT_MAX_RECORD_BYTES) -> HighwayRun:
    """Run one episode closed loop on highway-env and record it: :func:`cavenv.rollout.rollout` with
    highway-env's vehicles as the plant (module docstring).

    :param config: a :class:`CAVConfig`, a mapping, a YAML path, or None for the defaults.
    :param controller: a :class:`~cavenv.controller.Controller` (unchanged: ``act(obs)`` every
        ``decision_dt`` [s]); None means Delta r = 0 (nominal).
    :param seed: seeds the scenario draw as in ``rollout`` (the same seed gives the same scenario).
    :param scenario: use this scenario instead of drawing one.
    :param stop_when_done: end when no vehicle is waiting or driving any more.
    :param max_record_bytes: as in ``rollout``.
    :raises ValueError: for a configuration the bridge does not model (:func:`check_supported`) or a
        recording above ``max_record_bytes``.
    """
    t_wall = time.perf_counter()
    cfg = make_config(config)
    if max_record_bytes is not None and record_bytes(cfg) > max_record_bytes:
        raise ValueError(f"run_highway: the recording would take {record_bytes(cfg) / 1e9:.3g} GB, more than "
                         f"max_record_bytes = {max_record_bytes / 1e9:.3g} GB; shorten horizon or lower demand.n_max")
    bridge = HighwayBridge(cfg)
    sc = scenario if scenario is not None else build_scenario(cfg, bridge.inter, np.random.default_rng(seed))
    N, n_sub, n_dec = cfg.max_vehicles, cfg.substeps, cfg.n_steps // cfg.substeps
    if controller is not None:
        controller.reset(cfg, seed)
    name = getattr(controller, "name", "nominal") if controller is not None else "nominal"
    privileged = bool(getattr(controller, "privileged", False))
    bridge.reset(sc, seed)
    zero = np.zeros((N, 2))
    rows, drs = [], []
    for _ in range(n_dec):
        if controller is None:
            dr = zero
        else:
            view = bridge.controller_input(bridge.f_now.copy() if privileged else None)
            dr = check_delta_r(controller.act(view), N, f"{name}.act", cfg.max_delta_r)
        for _ in range(n_sub):
            rows.append(bridge.step(dr))
            drs.append(dr)
        if stop_when_done and bridge.done:
            break
    X, rn_p, f, pose, status, nearest, f_hat, power, limit = (np.stack(a) for a in zip(*rows, strict=True))
    T = len(rows)
    rn = np.zeros((T, N, 2))
    rn[..., 0] = rn_p
    moved = rn_p != 0.0  # r*_p > 0 on the road (it leads p), 0 off it, as rollout records it
    r = rn + np.where(moved[..., None], np.stack(drs), 0.0)
    traj = Trajectory(t=(np.arange(T) + 1) * cfg.dt, X=X, r=r, r_nominal=rn, f=f, f_hat=f_hat, xy=pose[..., :2],
                      heading=pose[..., 2], active=status == DRIVING, status=status, nearest=nearest, power=power,
                      limit=limit.astype(np.int8), detected_at=bridge.est[0, :, E_DETECTED].copy(),
                      route=sc.route.copy(), present=sc.present.copy(), arrival=sc.arrival.copy(),
                      config_json=json.dumps(cfg.to_dict()),
                      seed=int(seed), controller=name)
    return HighwayRun(traj, bridge.footprint_crash_at.copy(), bridge.highway_crash_at.copy(),
                      time.perf_counter() - t_wall)
