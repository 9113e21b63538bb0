"""One validated, immutable configuration for the whole simulator.

Every parameter of the plant, the intersection, the demand, the scheduler, the faults and the reward lives
in :class:`CAVConfig` (with nested groups).  Defaults are the paper's example (Sec. VI):
N = 10 CAVs, dt = 0.01 s, [T1, T2] = [0, 100] s, delta = 1.8 m, M = 30 mph = 13.4112 m/s.

A config is built from keyword arguments, a mapping (``CAVConfig.from_dict``) or a YAML
file (``CAVConfig.from_yaml``).  Nested groups may be given as mappings, and numpy scalars
(``np.float32``, ``np.int64``, ``np.bool_``) count as the Python numbers they stand for.  An
unknown key, a value of the wrong type (a bool for a number, a float for an integer) or a value
out of range raises :class:`ValueError` naming the field (with its dotted path) and what is
allowed.  Configs are frozen dataclasses: hashable, picklable and serialisable (``to_dict`` /
``config_hash``), so sweeps can key results on them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MPH = 0.44704  # [m/s] per mile per hour

FAULT_KINDS = ("bias", "ramp", "loss_of_effectiveness", "sensor_bias", "stop")
DEMAND_MODES = ("batch", "poisson")
ESTIMATORS = ("adaptive_observer", "kalman", "none")
DROP_MODELS = ("none", "bernoulli", "gilbert_elliott")
COUPLING_MODES = ("hold", "literal")
SCHEDULER_KINDS = ("fcfs", "fixed_time", "all_way_stop")
PHASE_PLANS = ("approach", "protected")
PHASES_PER_PLAN = {"approach": 4, "protected": 4}  # signal phases of each plan (cavenv.signal_plan)


def _f(default: Any, lo: float | None = None, hi: float | None = None, unit: str = "",
       doc: str = "", choices: tuple | None = None, lo_open: bool = False) -> Any:
    """A dataclass field carrying its allowed range, unit and description."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "doc": doc,
                                            "choices": choices, "lo_open": lo_open})


class _Validated:
    """Mixin: validate every field against its metadata after construction."""

    def __post_init__(self) -> None:
        _validate(self, "")


@dataclass(frozen=True)
class VehicleConfig(_Validated):
    """The per-vehicle closed loop (2) and the vehicle body (docs/design.md, note 1)."""

    kp: float = _f(1.0, 0.0, 100.0, "1/s^2", "PD position gain k_p of the tracking loop", lo_open=True)
    kd: float = _f(2.0, 0.0, 100.0, "1/s", "PD damping gain k_d of the tracking loop", lo_open=True)
    kc: float = _f(0.5, 0.0, 10.0, "1/s", "V2V velocity-coupling gain of C_ij (follower <- same-lane predecessor)")
    length: float = _f(5.0, 1.0, 20.0, "m", "vehicle length (SUMO passenger default)")
    width: float = _f(1.8, 0.5, 4.0, "m", "vehicle width (SUMO passenger default)")
    comfort_accel: float = _f(2.0, 0.1, 9.0, "m/s^2", "acceleration and deceleration of scheduled speed changes")
    lateral_accel: float = _f(3.0, 0.1, 9.0, "m/s^2", "lateral acceleration that sets the speed through a turn")
    emergency_decel: float = _f(9.0, 0.1, 15.0, "m/s^2", "deceleration of a vehicle hit by a 'stop' fault "
                                "(at most max_brake when the limits are on)")
    limits: bool = _f(True, doc="physical limits of the plant (the nonlinearity aleph(x) of (22), "
                      "cavenv.vehicle_limits): the applied acceleration within [-max_brake, max_accel] and a speed "
                      "governor at speed_limit + speed_tolerance; off: the unlimited linear plant of (2)-(5)")
    max_accel: float = _f(3.0, 0.1, 20.0, "m/s^2", "largest applied acceleration (a mid-size passenger car: "
                          "0-100 km/h in about 9 s, 3.1 m/s^2 on average)", lo_open=True)
    max_brake: float = _f(9.0, 0.1, 20.0, "m/s^2", "largest applied deceleration (emergency braking on dry "
                          "asphalt, 0.8-0.9 g; SUMO's passenger emergencyDecel 9 m/s^2)", lo_open=True)
    air_drag: bool = _f(False, doc="add the air drag -1/2 rho C_D H p_dot^2 / M of (21) (energy group's "
                        "parameters); off: the linear model (2)")


@dataclass(frozen=True)
class IntersectionConfig(_Validated):
    """Geometry of the 4-way intersection (right-hand traffic)."""

    lanes: int = _f(1, 1, 4, "", "lanes per direction on each road")
    lane_width: float = _f(3.5, 2.0, 5.0, "m", "lane width")
    corner_radius: float = _f(8.0, 0.0, 50.0, "m",
                              "kerb radius: the crossing box is lanes*lane_width + this on each side")
    approach_length: float = _f(200.0, 50.0, 2000.0, "m", "length of each approach up to the crossing box")
    exit_length: float = _f(100.0, 10.0, 2000.0, "m", "length of each exit road; an agent leaves at its end")
    grade: float = _f(0.0, -0.3, 0.3, "", "rise over run of every approach towards the box (exits fall "
                      "away at the same grade); enters the energy (24) only")


@dataclass(frozen=True)
class DemandConfig(_Validated):
    """Which vehicles appear, where and when (nominal set-points r* come from the scheduler)."""

    mode: str = _f("batch", choices=DEMAND_MODES,
                   doc="'batch': vehicles on the approaches at t = 0 (paper, Sec. VI); 'poisson': arrivals")
    n_min: int = _f(10, 1, 4096, "", "batch mode: fewest vehicles in an episode (Sec. VII.A: N is random)")
    n_max: int = _f(10, 1, 4096, "", "batch mode: most vehicles in an episode; poisson mode: cap on arrivals")
    rate: float = _f(0.05, 0.0, 2.0, "veh/s", "poisson mode: arrival rate per approach", lo_open=True)
    turn_probs: tuple = _f((0.6, 0.2, 0.2), doc="probabilities of (straight, left, right)")
    batch_gap: float = _f(25.0, 6.0, 500.0, "m", "batch mode: smallest gap between vehicles in one lane at t = 0")


@dataclass(frozen=True)
class FaultConfig(_Validated):
    """One entry of the fault schedule: f_i of (2) for ``vehicle`` from ``onset`` on.

    Kinds (f in [m/s^2], entering through E_i = [0, 0, 1, 0]^T):
      bias                  f = magnitude
      ramp                  f = magnitude * min((t - onset) / duration, 1)   (incipient)
      loss_of_effectiveness f = -magnitude * a_cmd, magnitude in [0, 1] the lost share
      sensor_bias           the vehicle measures and broadcasts p + magnitude [m]; its loop
                            then acts as f = -k_p * magnitude
      stop                  an accident: brakes at emergency_decel and stays stopped
    """

    vehicle: int = _f(0, 0, 255, "", "index of the faulty vehicle")
    onset: float = _f(10.0, 0.0, 1e6, "s", "time the fault starts")
    kind: str = _f("bias", choices=FAULT_KINDS, doc="fault kind")
    magnitude: float = _f(-0.5, -50.0, 50.0, "m/s^2 (m for sensor_bias, share for loss)", "size of the fault")
    duration: float = _f(5.0, 0.0, 1e6, "s", "ramp: time to reach full magnitude", lo_open=True)


@dataclass(frozen=True)
class DiagnosisConfig(_Validated):
    """On-board fault diagnosis (:mod:`cavenv.adaptive_observer`): estimation and detection."""

    estimator: str = _f("adaptive_observer", choices=ESTIMATORS, doc="fault estimator run on every vehicle")
    observer_pole: float = _f(0.0, 0.0, 0.999999, "", "eigenvalue lambda of Phi - L_d (per step, [0, 1))")
    adaptation_rate: float = _f(2.5, 0.0, 1e6, "1/s", "Gamma_f of the adaptive law; stable in "
                                "(0, 2 (1 + observer_pole) / dt)", lo_open=True)
    threshold: float = _f(0.1, 0.0, 100.0, "m/s^2", "detection threshold h on |f_hat|", lo_open=True)
    hold: float = _f(0.1, 0.0, 100.0, "s", "|f_hat| > h must hold this long before a fault is declared")
    f_max: float = _f(50.0, 0.0, 1e4, "m/s^2", "estimates are saturated at +-f_max (a car held by a "
                      "'stop' fault has an unbounded equivalent fault)", lo_open=True)
    fault_walk: float = _f(0.1, 0.0, 1e3, "m/s^2/sqrt(s)", "kalman: intensity of the random walk that models "
                           "f (VII.B); larger tracks faster and is noisier", lo_open=True)
    initial_fault_std: float = _f(1.0, 0.0, 1e3, "m/s^2", "kalman: prior standard deviation of f", lo_open=True)
    min_position_std: float = _f(1e-4, 0.0, 1e3, "m", "kalman: floor of the assumed position noise (keeps "
                                 "the filter well posed without sensor noise)", lo_open=True)
    min_speed_std: float = _f(1e-4, 0.0, 1e3, "m/s", "kalman: floor of the assumed speed noise", lo_open=True)


@dataclass(frozen=True)
class ChannelConfig(_Validated):
    """The V2V channel of (20) (:mod:`cavenv.v2v_channel`): packet drops, delays and range.

    Every vehicle broadcasts its measured state every ``beacon_period`` (every physics step by
    default); each directed link (and the uplink to the diagnosing coordinator) drops and delays
    its messages independently.  The defaults are the ideal channel of (4): nothing dropped, no
    delay.
    """

    drop_model: str = _f("none", choices=DROP_MODELS,
                         doc="'none'; 'bernoulli': independent drops; 'gilbert_elliott': bursty drops")
    drop_rate: float = _f(0.0, 0.0, 0.99, "", "mean share of messages dropped (gilbert_elliott: the "
                          "stationary mean)")
    burst_length: float = _f(5.0, 1.0, 1e6, "messages", "gilbert_elliott: mean length of a bad spell")
    loss_good: float = _f(0.0, 0.0, 1.0, "", "gilbert_elliott: drop probability in the good state")
    loss_bad: float = _f(1.0, 0.0, 1.0, "", "gilbert_elliott: drop probability in the bad state")
    beacon_period: float = _f(0.0, 0.0, 10.0, "s", "time between two messages of a vehicle (a multiple of dt; "
                              "0: every physics step, the continuous coupling of (4); 0.1: 10 Hz beacons)")
    delay: float = _f(0.0, 0.0, 10.0, "s", "smallest delay tau of a message (a multiple of dt)")
    delay_jitter: float = _f(0.0, 0.0, 10.0, "s", "the delay is uniform over [delay, delay + "
                             "delay_jitter] in steps of dt (0: fixed delay)")
    coupling: str = _f("hold", choices=COUPLING_MODES,
                       doc="'hold': C_ij acts on the newest received state; 'literal': (20), rho_ij "
                           "C_ij X_j(t - tau_ij), zero in a step without an arriving message")
    max_age: float = _f(1.0, 0.0, 1e4, "s", "a vehicle is forgotten when its newest message is older",
                        lo_open=True)


@dataclass(frozen=True)
class NoiseConfig(_Validated):
    """Process noise sigma_i dw of (20) and sensor noise (:mod:`cavenv.process_noise`)."""

    process_accel: float = _f(0.0, 0.0, 100.0, "m/s^2/sqrt(Hz)", "intensity of white acceleration noise on "
                              "both axes (discretised exactly by Van Loan's method)")
    position: float = _f(0.0, 0.0, 100.0, "m", "standard deviation of the measured position p, q")
    speed: float = _f(0.0, 0.0, 100.0, "m/s", "standard deviation of the measured speeds")


@dataclass(frozen=True)
class EnergyConfig(_Validated):
    """Power and energy (23)-(25) of each vehicle (Flow's EV power model, docs/design.md, parameters).

    Wheel power P = M v a + 1/2 rho C_D H v^3 + M g dh/dt + C_r M g v (24), with the route
    elevation h of ``intersection.grade`` (flat roads by default); the battery supplies P / eta
    when P > 0 and recovers eta_regen |P| when P < 0 (0 without regeneration).
    """

    mass: float = _f(1663.0, 1.0, 1e5, "kg", "vehicle mass M_i")
    frontal_area: float = _f(2.4, 0.0, 50.0, "m^2", "projected area H")
    drag_coefficient: float = _f(0.24, 0.0, 5.0, "", "air resistance coefficient C_D")
    rolling_resistance: float = _f(0.007, 0.0, 1.0, "", "rolling resistance coefficient d_i")
    air_density: float = _f(1.225, 0.0, 10.0, "kg/m^3", "air density sigma")
    gravity: float = _f(9.807, 0.0, 100.0, "m/s^2", "gravity g")
    drivetrain_efficiency: float = _f(0.9, 0.0, 1.0, "", "battery-to-wheel efficiency eta (assumed)", lo_open=True)
    regeneration: bool = _f(True, doc="recover braking energy")
    regeneration_efficiency: float = _f(0.6, 0.0, 1.0, "", "share of negative wheel power recovered (assumed)")


@dataclass(frozen=True)
class RewardConfig(_Validated):
    """Weights of the per-agent reward built from J of (12) plus safety penalties."""

    objective_weight: float = _f(1.0, 0.0, 1e6, "", "weight of J of (12) divided by M^2 (cavenv.objective): "
                                 "at this weight the speed term is the integral of ((M - p_dot)/M)^2")
    setpoint_weight: float = _f(0.01, 0.0, 1e6, "1/s^2", "vartheta of (12): weight of |dr|^2 against (M - p_dot)^2")
    delta_penalty: float = _f(10.0, 0.0, 1e6, "1/s", "penalty per second closer than delta to another vehicle")
    collision_penalty: float = _f(100.0, 0.0, 1e6, "", "one-off penalty of the vehicle that causes a collision "
                                  "(cavenv.episode: the one later in the reservation order)")
    victim_share: float = _f(0.5, 0.0, 1.0, "", "share of collision_penalty paid by the other vehicle of a collision")
    speeding_penalty: float = _f(1.0, 0.0, 1e6, "1/s", "penalty per second faster than M + speed_tolerance")
    energy_weight: float = _f(0.0, 0.0, 1e6, "1/kJ", "weight of the battery energy of (26) (0: reward of (12))")


@dataclass(frozen=True)
class SchedulerConfig(_Validated):
    """Which scheduler makes the nominal set-points r* (:mod:`cavenv.schedule`, :mod:`cavenv.signal_plan`).

    ``fcfs`` is the conflict-aware first-come-first-served reservation of the non-signalized
    intersection (the paper's setting); ``fixed_time`` (a fixed-time traffic light) and
    ``all_way_stop`` are signalized references for the same demand.  The other fields are read
    only by the kind they name.
    """

    kind: str = _f("fcfs", choices=SCHEDULER_KINDS,
                   doc="'fcfs': conflict-aware FCFS reservation; 'fixed_time': fixed-time traffic light; "
                       "'all_way_stop': every vehicle stops at the stop line, first stopped first to go")
    phase_plan: str = _f("approach", choices=PHASE_PLANS,
                         doc="fixed_time: 'approach': one phase per approach (N, E, S, W); 'protected': "
                             "NS straight+right, NS left, EW straight+right, EW left")
    cycle: float | None = _f(None, 10.0, 600.0, "s", "fixed_time: cycle length; null: Webster's optimum "
                             "(1.5 L + 5) / (1 - Y), clipped to [30, 120] s (and to at least L + 1 s per phase)")
    green_split: tuple = _f((), doc="fixed_time: share of the cycle's effective green (cycle - lost time) of "
                            "each phase, in plan order, each in (0, 1], summing to 1; empty: proportional to "
                            "the critical flow ratios y = q / s")
    amber: float = _f(3.0, 0.0, 10.0, "s", "fixed_time: amber after each green")
    all_red: float = _f(2.0, 0.0, 20.0, "s", "fixed_time: all-red after each amber")
    saturation_flow: float = _f(0.5, 0.0, 5.0, "veh/s", "fixed_time: saturation flow s of one lane (Webster's "
                                "y = q / s); a lane's vehicles enter the box at least 1 / s apart", lo_open=True)
    stop_time: float = _f(1.0, 0.0, 30.0, "s", "all_way_stop: shortest standstill at the stop line")

    def __post_init__(self) -> None:
        if self.cycle is not None and (isinstance(self.cycle, bool)
                                       or not isinstance(self.cycle, (int, float, np.number))):
            raise ValueError(f"cycle: expected null (Webster's cycle) or a number [s], got {self.cycle!r}")
        if self.cycle is not None:
            if not math.isfinite(self.cycle):
                raise ValueError(f"cycle: expected null (Webster's cycle) or a finite number [s], got {self.cycle!r}")
            object.__setattr__(self, "cycle", float(self.cycle))
        _validate(self, "")
        split = self.green_split
        n = PHASES_PER_PLAN[self.phase_plan]
        if split:
            if len(split) != n or any(isinstance(g, bool) or not isinstance(g, (int, float)) or not 0.0 < g <= 1.0
                                      for g in split) or not math.isclose(sum(split), 1.0, abs_tol=1e-9):
                raise ValueError(f"green_split: {split!r}; expected {n} shares (one per phase of phase_plan "
                                 f"{self.phase_plan!r}), each in (0, 1], summing to 1, or an empty list")
        if self.cycle is not None:
            lost = n * (self.amber + self.all_red)
            if self.cycle < lost + n * 1.0:
                raise ValueError(f"cycle: {self.cycle} s leaves less than 1 s of green per phase after the lost "
                                 f"time {lost:g} s = {n} phases x (amber {self.amber:g} s + all_red "
                                 f"{self.all_red:g} s); expected at least {lost + n:g} s")


@dataclass(frozen=True)
class CAVConfig:
    """The full configuration; defaults are the paper's example (Sec. VI)."""

    dt: float = _f(0.01, 1e-4, 1.0, "s", "physics step (exact zero-order-hold discretisation)")
    decision_dt: float = _f(0.1, 1e-4, 10.0, "s", "env step: actions are held this long (a multiple of dt)")
    horizon: float = _f(100.0, 0.01, 1e5, "s", "episode length T2 - T1")
    delta: float = _f(1.8, 0.0, 50.0, "m", "safe distance between vehicle centres, (6)", lo_open=True)
    speed_limit: float = _f(30 * MPH, 1.0, 60.0, "m/s", "speed limit M, (8)")
    speed_tolerance: float = _f(0.05, 0.0, 10.0, "m/s", "speeding is p_dot > M + this")
    max_delta_r: float = _f(30.0, 0.0, 1e5, "m", "bound on each component of the set-point increment "
                            "|dr| (env actions and rollout controllers are clipped to it)", lo_open=True)
    n_neighbors: int = _f(4, 0, 64, "", "K nearest received vehicles in an observation")
    observation_version: int = _f(0, choices=(0, 1), doc="layout of the agents' observation "
                                  "(cavenv.observations): 0 that of cavftc_v0; 1 that of cavftc_v1 (a stopped "
                                  "flag per neighbour, route features of the virtual lanes)")
    v2v_range: float = _f(150.0, 0.0, 1e5, "m", "V2V communication range")
    schedule_dt: float = _f(0.05, 0.005, 1.0, "s", "time grid on which the scheduler checks conflicts")
    schedule_margin: float = _f(1.0, 0.0, 20.0, "m", "extra clearance around footprints in the scheduler")
    warmup: float = _f(0.0, 0.0, 1e5, "s", "traffic metrics: warm-up before the analysis period [warmup, end of "
                       "the recording]; delay averages the vehicles arriving in it, throughput counts its exits")
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    intersection: IntersectionConfig = field(default_factory=IntersectionConfig)
    demand: DemandConfig = field(default_factory=DemandConfig)
    diagnosis: DiagnosisConfig = field(default_factory=DiagnosisConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    faults: tuple = field(default=(), metadata={"doc": "fault schedule: a tuple of FaultConfig"})

    def __post_init__(self) -> None:
        for key, cls in _NESTED.items():  # nested groups may be given as mappings
            value = getattr(self, key)
            if isinstance(value, Mapping):
                object.__setattr__(self, key, _build(cls, value, f"{key}."))
        if isinstance(self.faults, (list, tuple)):  # fault entries may be given as mappings
            object.__setattr__(self, "faults", tuple(
                v if isinstance(v, FaultConfig) else _build(FaultConfig, v, f"faults[{k}].")
                for k, v in enumerate(self.faults)))
        _validate(self, "")
        ratio = self.decision_dt / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ValueError(f"decision_dt: {self.decision_dt} s is not a multiple of dt = {self.dt} s")
        if self.horizon < self.decision_dt:
            raise ValueError(f"horizon: {self.horizon} s is shorter than decision_dt = {self.decision_dt} s")
        if self.warmup >= self.horizon:
            raise ValueError(f"warmup: {self.warmup:g} s leaves no analysis period in horizon = {self.horizon:g} s; "
                             "expected warmup < horizon")
        steps = self.horizon / self.decision_dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(f"horizon: {self.horizon} s is not a multiple of decision_dt = {self.decision_dt} s")
        d = self.demand
        if d.mode == "batch" and d.n_min > d.n_max:
            raise ValueError(f"demand.n_min: {d.n_min} is larger than demand.n_max = {d.n_max}")
        probs = d.turn_probs
        if len(probs) != 3 or any(isinstance(p, bool) or not isinstance(p, (int, float)) or p < 0 for p in probs) \
                or not math.isclose(sum(probs), 1.0, abs_tol=1e-9):
            raise ValueError(f"demand.turn_probs: {probs!r}; expected three non-negative numbers "
                             "(straight, left, right) summing to 1")
        seen: dict[int, int] = {}
        for k, fc in enumerate(self.faults):
            if fc.vehicle in seen:
                raise ValueError(f"faults[{k}].vehicle: vehicle {fc.vehicle} already has a fault "
                                 f"(faults[{seen[fc.vehicle]}]); one fault per vehicle")
            seen[fc.vehicle] = k
            if fc.vehicle >= d.n_max:
                raise ValueError(f"faults[{k}].vehicle: {fc.vehicle} but there are at most "
                                 f"demand.n_max = {d.n_max} vehicles (0 .. {d.n_max - 1})")
            if fc.kind == "loss_of_effectiveness" and not 0.0 <= fc.magnitude <= 1.0:
                raise ValueError(f"faults[{k}].magnitude: {fc.magnitude} for loss_of_effectiveness; "
                                 "expected the lost share in [0, 1]")
        rate_hi = 2.0 * (1.0 + self.diagnosis.observer_pole) / self.dt
        if self.diagnosis.adaptation_rate >= rate_hi:
            raise ValueError(f"diagnosis.adaptation_rate: {self.diagnosis.adaptation_rate} 1/s makes the adaptive "
                             f"observer unstable at dt = {self.dt} s; the stable range is (0, {rate_hi:g}) 1/s "
                             "= (0, 2 (1 + observer_pole) / dt)")
        ch = self.channel
        for name in ("delay", "delay_jitter", "beacon_period"):
            steps = getattr(ch, name) / self.dt
            if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
                raise ValueError(f"channel.{name}: {getattr(ch, name)} s is not a multiple of dt = {self.dt} s")
        if ch.drop_model == "gilbert_elliott":
            if not ch.loss_good <= ch.drop_rate <= ch.loss_bad or ch.loss_good >= ch.loss_bad:
                raise ValueError(f"channel.drop_rate: {ch.drop_rate} is not attainable by a Gilbert-Elliott "
                                 f"channel with loss_good = {ch.loss_good} < loss_bad = {ch.loss_bad}; "
                                 "expected loss_good <= drop_rate <= loss_bad")
            share_bad = (ch.drop_rate - ch.loss_good) / (ch.loss_bad - ch.loss_good)
            if share_bad >= 1.0 or share_bad / (1.0 - share_bad) / ch.burst_length > 1.0:
                raise ValueError(f"channel.burst_length: {ch.burst_length} messages is too short for "
                                 f"drop_rate = {ch.drop_rate}: the good-to-bad probability would exceed 1")
        if self.delta >= self.vehicle.length + self.schedule_margin + 50.0:
            raise ValueError(f"delta: {self.delta} m is not attainable with the vehicle geometry")

    # ------------------------------------------------------------------ properties
    @property
    def n_steps(self) -> int:
        """Physics steps in an episode."""
        return int(round(self.horizon / self.dt))

    @property
    def substeps(self) -> int:
        """Physics steps per env (decision) step."""
        return int(round(self.decision_dt / self.dt))

    @property
    def channel_ideal(self) -> bool:
        """True for the ideal channel of (4): every message arrives at once."""
        ch = self.channel
        return ch.drop_model == "none" and ch.delay == 0.0 and ch.delay_jitter == 0.0 and \
            ch.beacon_period <= self.dt

    @property
    def max_vehicles(self) -> int:
        """Size of the vehicle axis (PettingZoo's possible_agents)."""
        return self.demand.n_max

    # ------------------------------------------------------------------ I/O
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CAVConfig:
        """Build from a (nested) mapping; unknown keys raise ``ValueError``."""
        return _build(cls, data, "")

    @classmethod
    def from_yaml(cls, path: str | Path) -> CAVConfig:
        """Build from a YAML file (a mapping at the top); errors in it raise ``ValueError`` naming it.

        Plain YAML only (no tags such as ``!!python/...``); numbers in exponent notation without a
        dot or an exponent sign (``1e-2``, ``2.5e3``) are floats, as in YAML 1.2."""
        import yaml

        try:
            data = yaml.load(Path(path).read_bytes(), Loader=_yaml_loader()) or {}  # a SafeLoader
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            what = getattr(exc, "problem", None) or str(exc)
            if isinstance(exc, yaml.constructor.ConstructorError):
                what += " (config files take plain YAML values: no tags such as !!python/...)"
            raise ValueError(f"{path}: not valid YAML{where}: {what}") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"{path}: expected a mapping of config keys at the top, got {type(data).__name__}")
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    def to_dict(self) -> dict:
        """A plain nested dict (tuples become lists) that ``from_dict`` reads back."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def replace(self, **changes: Any) -> CAVConfig:
        """A copy with top-level fields changed (nested groups may be mappings)."""
        data = self.to_dict()
        for key, value in changes.items():
            if dataclasses.is_dataclass(value):
                value = json.loads(json.dumps(dataclasses.asdict(value)))
            elif key in _NESTED and isinstance(value, Mapping) and isinstance(data.get(key), dict):
                value = {**data[key], **value}  # a partial group changes only the keys given
            elif key == "faults":
                value = [json.loads(json.dumps(dataclasses.asdict(v))) if dataclasses.is_dataclass(v) else v
                         for v in value]
            data[key] = value
        return CAVConfig.from_dict(data)

    def config_hash(self) -> str:
        """A stable 16-hex-digit key of the full configuration."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def check_int(name: str, value: Any, lo: int, optional: bool = False) -> int | None:
    """``value`` as an int >= ``lo`` (None passes when ``optional``); ``ValueError`` naming ``name``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        kind = "None or an integer" if optional else "an integer"
        raise ValueError(f"{name}: expected {kind} >= {lo}, got {value!r}")
    return int(value)


def make_config(config: CAVConfig | Mapping[str, Any] | str | Path | None = None,
                **overrides: Any) -> CAVConfig:
    """Accept a config, a mapping, a YAML path or nothing (defaults), then apply overrides."""
    if config is None:
        cfg = CAVConfig()
    elif isinstance(config, CAVConfig):
        cfg = config
    elif isinstance(config, Mapping):
        cfg = CAVConfig.from_dict(config)
    elif isinstance(config, (str, Path)):
        cfg = CAVConfig.from_yaml(config)
    else:
        raise ValueError(f"config: expected a CAVConfig, a mapping or a YAML path, got {type(config).__name__}")
    return cfg.replace(**overrides) if overrides else cfg


# ---------------------------------------------------------------------- internals
_NESTED = {"vehicle": VehicleConfig, "intersection": IntersectionConfig,
           "demand": DemandConfig, "diagnosis": DiagnosisConfig, "energy": EnergyConfig, "channel": ChannelConfig,
           "noise": NoiseConfig, "reward": RewardConfig, "scheduler": SchedulerConfig}


@functools.cache
def _yaml_loader() -> type:
    """PyYAML's SafeLoader, also reading ``1e-2``-style numbers as floats.

    PyYAML implements YAML 1.1, whose floats need a dot and a signed exponent: it reads ``1e-2``
    and ``1.0e5`` as strings.  This adds the exponent forms of the YAML 1.2 core schema."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                                 re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
                                 list("-+0123456789."))
    return Loader


def _plain(value: np.generic) -> Any:
    """A numpy scalar as the Python value it stands for (``np.int64(3)`` -> 3, ``np.bool_`` -> bool).

    A numpy float becomes the float of the shortest decimal that it prints as, the number it was
    written as: ``np.float32(0.01)`` -> 0.01 rather than its binary value 0.009999999776..."""
    if isinstance(value, np.floating):
        return float(np.format_float_positional(value, unique=True))
    return value.item()


def _build(cls: type, data: Any, path: str) -> Any:
    where = path.rstrip(".") or "config"
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a mapping of keys, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed keys are {sorted(names)}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if cls is CAVConfig and key in _NESTED and not dataclasses.is_dataclass(value):
            value = _build(_NESTED[key], value, f"{path}{key}.")
        elif cls is CAVConfig and key == "faults":
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{path}faults: expected a list of fault entries, got {type(value).__name__}")
            value = tuple(v if isinstance(v, FaultConfig) else _build(FaultConfig, v, f"{path}faults[{k}].")
                          for k, v in enumerate(value))
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except ValueError as exc:
        if path and not str(exc).startswith(path):
            raise ValueError(f"{path}{exc}") from None
        raise


def _validate(obj: Any, path: str) -> None:
    """Check every field of a config dataclass against its type and metadata."""
    for f in dataclasses.fields(obj):
        name = f"{path}{f.name}"
        value = getattr(obj, f.name)
        if isinstance(value, np.generic):  # a numpy scalar counts as the Python number it stands for
            value = _plain(value)
            object.__setattr__(obj, f.name, value)
        meta = f.metadata
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.name in _NESTED and isinstance(obj, CAVConfig):
            if not isinstance(value, _NESTED[f.name]):
                raise ValueError(f"{name}: expected a {_NESTED[f.name].__name__} or a mapping, got {value!r}")
            continue
        if f.name == "faults" and isinstance(obj, CAVConfig):
            if not isinstance(value, tuple) or not all(isinstance(v, FaultConfig) for v in value):
                raise ValueError(f"{name}: expected a tuple of FaultConfig, got {value!r}")
            continue
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{name}: expected true or false, got {value!r}")
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name}: expected an integer, got {value!r}")
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name}: expected a number [{meta.get('unit', '')}], got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number, got {value!r}")
            object.__setattr__(obj, f.name, float(value))
            value = float(value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError(f"{name}: expected a string, got {value!r}")
        elif isinstance(default, tuple):
            if not isinstance(value, tuple):
                raise ValueError(f"{name}: expected a list, got {value!r}")
            value = tuple(_plain(v) if isinstance(v, np.generic) else v for v in value)
            object.__setattr__(obj, f.name, value)
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise ValueError(f"{name}: {value!r} is not one of {list(choices)}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and isinstance(value, (int, float)):
            unit = f" {meta['unit']}" if meta.get("unit") else ""
            bad_lo = value <= lo if meta.get("lo_open") else value < lo
            if bad_lo or value > hi:
                left = "(" if meta.get("lo_open") else "["
                raise ValueError(f"{name}: {value}{unit} is out of range; expected a value in "
                                 f"{left}{lo}, {hi}]{unit}")
