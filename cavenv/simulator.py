r"""The batched simulator: state arrays shaped (batch, N, ·) and a pure step function.

One physics step of vehicle ``i`` on the road (exact ZOH, :mod:`cavenv.group_model`):

.. math::

    r_i = r^*_i(t_k + dt/2) + \Delta r_i,\qquad
    u^c_i = k_c (\hat{\dot p}_j - y_{\dot p, i}),\qquad
    a^{cmd}_i = k_p (r_{p,i} - p_i) - k_d \dot p_i + u^c_i,

    X_i^+ = \Phi X_i + \Gamma_r r_i + \Gamma_u (f_i + u^c_i + a^d_i) + w_i,

with f_i the fault of (2) (:mod:`cavenv.faults`), :math:`y_i` the vehicle's measured state
and :math:`\hat{\dot p}_j` its same-lane predecessor's speed as received over V2V
(:mod:`cavenv.v2v_channel`: the newest message, or in (20) read literally only a message
arriving now; the ideal channel of (4) by default, where it is j's measurement now).  The
coupling is on while the predecessor is DRIVING (:func:`cavenv.status.coupled_predecessor`;
status codes: :mod:`cavenv.status`).  With the newest message held
(``channel.coupling: hold``) a message sent at :math:`t_s < t` is carried to t along j's
plan, :math:`\hat{\dot p}_j = y_{\dot p, j}(t_s) + \dot s_j(t) - \dot s_j(t_s)` (exact
while j keeps its plan, so a delay alone changes nothing), and when nothing from j is newer
than ``channel.max_age`` the follower falls back from cooperative to autonomous following:
no coupling, and no coupling feedforward in r* either (CACC practice with stale
predecessor messages; cancelling a planned coupling term that the channel has switched off
would act like a fault of k_c times the planned speed).  r* is sampled at the middle of the step,
so that holding it over the step follows a ramp without lag (sampled at t_k the vehicle would
settle M dt / 2 behind its plan).  Optional terms:

* air drag (21)-(22), ``vehicle.air_drag``: :math:`a^d = -\tfrac{1}{2}\sigma C_D H\,\bar v|\bar v| / M_i`
  at the mid-step speed :math:`\bar v` of the drag-free step (second order in dt);
* process noise of (20), ``noise.process_accel``: :math:`w_i = L z`, :math:`L L^T = Q_d` by
  Van Loan (:mod:`cavenv.process_noise`);
* sensor noise on the measured (and broadcast) state, ``noise.position`` / ``noise.speed``.

Then speeds are kept non-negative (``p_dot < 0`` -> 0: the brakes hold the car, docs/design.md, note
3; :func:`cavenv.group_model.speed_floor` is the same rule for the estimators).  Vehicles enter
at their ``start_step`` (placed at the end of the step before, so a state at step k already
holds every vehicle due by k) if their entry is clear (:func:`entry_clear`: no footprint on the road,
a wreck included, within delta of theirs, bumper to bumper; otherwise the entry waits, with the
plan not re-timed), leave (status EXITED) when ``p`` passes the end of
the route, and stop for good (status CRASHED) when their footprint touches another's; a crashed
car stays on the road as an obstacle.

At the end of each step every vehicle on the road measures its state and broadcasts it; the
fault of each vehicle is estimated from its messages (:mod:`cavenv.diagnosis`: adaptive observer
or Kalman filter; with the ideal channel this is the on-board observer of (13)), so f_hat and
the detection flags are part of the state.

After each physics step every pair of vehicles on the road is checked: centre distance in the
plane (6) and footprint overlap (:mod:`cavenv.safety`).  Per vehicle and env step the kernel
accumulates the integrals the reward needs, and the battery energy of (23)-(24)
(:class:`~cavenv.config.EnergyConfig`; M v a dt is taken as the exact change of kinetic energy
over the step and M g dh/dt dt as that of potential energy on graded roads, the drag and
rolling terms at the mean speed).  All of it is compiled with numba;
the batch loop runs in parallel threads for large batches.  Random draws (noise, drops, delays)
are counter-based (:mod:`cavenv.counter_rng`): a pure function of the scenario's key, the step and
the vehicle, so results do not depend on the batch size or on how an episode is split into calls.

The kernel (``_advance_scenario``) runs each physics step from t = k dt as these phases, in order:

1. ``inputs``: r, u^c, a^cmd and the fault f of every driving vehicle at t (and r* at t + dt/2);
2. ``zoh_update``: the exact ZOH step with drag and process noise, the speed floor, exits;
3. ``pairwise_safety``: poses, nearest distances (6), crashes;
4. ``integrals``: the accumulators of (12) and the energy (23)-(24);
5. ``enter_and_broadcast``: entries, then measurements y and messages at t + dt;
6. the channel (:func:`cavenv.v2v_channel.channel_step`) delivers what arrives at t + dt;
7. ``diagnose_received``: the estimators on the messages that reached the coordinator;
8. ``record_step``: a row of the :class:`Recording`, when asked for.

Its scalar parameters are packed by name (:class:`KernelScalars`, read through the ``P_*``
indices), those of the channel likewise (:class:`~cavenv.v2v_channel.ChannelParameters`, ``C_*``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from .adaptive_observer import ObserverGains, design_observer
from .config import CAVConfig
from .counter_rng import S_PROCESS_0, S_SENSOR_0, normal_pair
from .diagnosis import (
    EST_KALMAN,
    EST_NONE,
    EST_OBSERVER,
    diagnose,
    diagnosis_matrices,
    diagnosis_workspace,
    new_estimators,
)
from .estimator_layout import (
    D_GR,
    D_GU,
    D_NOISE,
    D_PHI,
    E_ALARM,
    E_DETECTED,
    E_FHAT,
    E_XHAT,
    N_U,
    U_C,
    U_DRAG,
    U_LIMIT,
    U_RP,
    U_RQ,
    W_U,
    W_Y,
)
from .faults import fault_accel, sensor_offset
from .geometry import C_LTOT, Intersection, route_elevation, route_pose
from .group_model import DiscreteVehicle
from .kalman_estimator import KalmanGains, design_kalman
from .objective import objective_rate
from .process_noise import noise_factor, van_loan, vehicle_matrices_noise
from .safety import rectangles_overlap
from .schedule import Scenario, profile_eval, setpoint_p
from .status import CRASHED, DRIVING, EXITED, WAITING, coupled_predecessor, on_road
from .v2v_channel import (
    C_HISTORY,
    C_LITERAL,
    C_MAX_AGE,
    M_KIND,
    M_U,
    M_XY,
    M_Y,
    MSG_DRIVING,
    MSG_LISTENING,
    MSG_NONE,
    MSG_STANDING,
    N_MSG,
    channel_parameters,
    channel_step,
    ring_length,
)
from .vehicle_limits import (
    GOVERNED,
    GOVERNOR_TOL,
    HOLD_RELEASE,
    LIMIT_ACCEL,
    LIMIT_BRAKE,
    LIMIT_FREE,
    LIMIT_GOVERNOR,
    LIMIT_HELD,
    constant_accel,
    govern,
    limit_slab,
    saturate,
)

# Columns of the per-vehicle accumulator filled by one call of the kernel.
# A_OBJECTIVE is the integral of (12)'s integrand [m^2/s] (cavenv.objective), A_DR2 that of |Delta r|^2 [m^2 s].
# A_LIMIT_TIME and A_GOVERNOR_TIME [s] the time at an acceleration or braking limit and at the speed
# governor (cavenv.vehicle_limits), A_MAX_DECEL [m/s^2] the largest applied deceleration over a step.
# A_CAUSED_NOW is 1 for the vehicle that caused a collision of the step (pairwise_safety), besides A_CRASHED_NOW.
A_OBJECTIVE, A_DR2, A_DELTA_TIME, A_SPEEDING_TIME, A_MIN_DIST, A_CRASHED_NOW, A_EXITED_NOW, \
    A_FAULT, A_RNOM, A_NEAREST, A_ENERGY, A_LIMIT_TIME, A_GOVERNOR_TIME, A_MAX_DECEL, A_CAUSED_NOW = range(15)
N_ACC = 15


class KernelScalars(NamedTuple):
    """The kernel's scalar parameters, by name; :meth:`SimParams.from_config` packs them, in
    field order, into the float64 vector ``SimParams.scalars`` the kernel reads through the
    ``P_*`` indices."""

    dt: float               # physics step [s]
    kp: float               # position gain k_p [1/s^2]
    kd: float               # speed gain k_d [1/s]
    kc: float               # coupling gain k_c [1/s]
    speed_limit: float      # M [m/s]
    speed_tolerance: float  # speeding above M + this [m/s]
    delta: float            # safety distance delta [m]
    half_length: float      # half the vehicle length [m]
    half_width: float       # half the vehicle width [m]
    emergency_decel: float  # braking of a "stop" fault [m/s^2]
    max_accel: float        # a_max of the actuator [m/s^2] (inf: no limit)
    max_brake: float        # b_max of the actuator [m/s^2] (inf: no limit)
    governor: float         # the speed governor [m/s] (inf: none)
    estimator: float        # EST_NONE, EST_OBSERVER or EST_KALMAN (cavenv.diagnosis)
    gamma: float            # the observer's adaptation gain Gamma_f dt (cavenv.adaptive_observer)
    threshold: float        # detection threshold h on |f_hat| [m/s^2]
    hold: float             # |f_hat| > h this long declares a fault [s]
    f_max: float            # estimates saturate at +-f_max [m/s^2]
    observer_pole: float    # lambda of Phi - L_d (per step)
    mass: float             # vehicle mass M_i [kg]
    aero: float             # 1/2 sigma C_D H [kg/m]
    rolling: float          # rolling resistance C_r M g [N]
    efficiency: float       # drivetrain efficiency eta
    regeneration: float     # share of braking energy recovered (0: none)
    drag: float             # air drag in the dynamics, 1/2 sigma C_D H / M [1/m] (0: off)
    channel: float          # 1: the lossy / delayed channel, 0: the ideal one of (4)
    process_noise: float    # 1: process noise on
    sigma_p: float          # sensor noise on p and q [m]
    sigma_v: float          # sensor noise on the speeds [m/s]
    grade: float            # road grade (rise over run)
    weight: float           # M g [N]
    vartheta: float         # weight of |Delta r|^2 in (12) [1/s^2]


# indices into the scalar parameter vector, by name; every field must have exactly one
_P = {name: i for i, name in enumerate(KernelScalars._fields)}
P_DT, P_KP, P_KD, P_KC = _P["dt"], _P["kp"], _P["kd"], _P["kc"]
P_M, P_TOL, P_DELTA = _P["speed_limit"], _P["speed_tolerance"], _P["delta"]
P_HL, P_HW, P_EDEC = _P["half_length"], _P["half_width"], _P["emergency_decel"]
P_ESTIMATOR, P_GAMMA, P_THRESH, P_HOLD = _P["estimator"], _P["gamma"], _P["threshold"], _P["hold"]
P_FMAX, P_LAMBDA = _P["f_max"], _P["observer_pole"]
P_MASS, P_AERO, P_ROLL, P_ETA = _P["mass"], _P["aero"], _P["rolling"], _P["efficiency"]
P_REGEN, P_DRAG, P_CHANNEL, P_NOISE = _P["regeneration"], _P["drag"], _P["channel"], _P["process_noise"]
P_SIG_P, P_SIG_V, P_GRADE, P_WEIGHT = _P["sigma_p"], _P["sigma_v"], _P["grade"], _P["weight"]
P_VARTHETA = _P["vartheta"]
P_AMAX, P_BMAX, P_GOV = _P["max_accel"], _P["max_brake"], _P["governor"]
if sorted(v for n, v in globals().items() if n.startswith("P_")) != list(range(len(_P))):
    raise ImportError("cavenv.simulator: every field of KernelScalars needs exactly one P_* index")

_ESTIMATOR_CODES = {"none": EST_NONE, "adaptive_observer": EST_OBSERVER, "kalman": EST_KALMAN}


@dataclass(frozen=True)
class SimParams:
    """Static, derived parameters of a config: matrices (``matrices`` packs those the kernel
    uses, with the process-noise factor) and the scalar vectors."""

    cfg: CAVConfig
    inter: Intersection
    model: DiscreteVehicle
    observer: ObserverGains
    kalman: KalmanGains
    matrices: np.ndarray  # (N_SLABS, 5, 5) the plant's and the estimators' (cavenv.estimator_layout)
    scalars: np.ndarray
    channel: np.ndarray   # channel parameter vector (cavenv.v2v_channel)

    @classmethod
    def from_config(cls, cfg: CAVConfig) -> SimParams:
        v, d, e, nz = cfg.vehicle, cfg.diagnosis, cfg.energy, cfg.noise
        model = DiscreteVehicle.from_config(v, cfg.dt)
        observer = design_observer(model, d.observer_pole, d.adaptation_rate, cfg.dt)
        A, G = vehicle_matrices_noise(cfg)
        noise_L = noise_factor(van_loan(A, G, cfg.dt)[1])
        kalman = design_kalman(cfg, model)
        sigma_f = kalman.steady_fault_std() if d.estimator == "kalman" else 0.0
        if 3.0 * sigma_f >= d.threshold:
            warnings.warn(f"diagnosis.threshold: {d.threshold} m/s^2 is within 3 standard deviations of the "
                          f"Kalman estimate in steady state ({sigma_f:.3g} m/s^2 with this noise): the filter "
                          "never counts as settled and declares no fault; raise the threshold above "
                          f"{3.0 * sigma_f:.3g} m/s^2 or lower diagnosis.fault_walk", stacklevel=2)
        aero = 0.5 * e.air_density * e.drag_coefficient * e.frontal_area
        scalars = KernelScalars(
            dt=cfg.dt, kp=v.kp, kd=v.kd, kc=v.kc, speed_limit=cfg.speed_limit, speed_tolerance=cfg.speed_tolerance,
            delta=cfg.delta, half_length=0.5 * v.length, half_width=0.5 * v.width, emergency_decel=v.emergency_decel,
            max_accel=v.max_accel if v.limits else np.inf, max_brake=v.max_brake if v.limits else np.inf,
            governor=cfg.speed_limit + cfg.speed_tolerance if v.limits else np.inf,
            estimator=_ESTIMATOR_CODES[d.estimator], gamma=observer.gamma, threshold=d.threshold, hold=d.hold,
            f_max=d.f_max, observer_pole=d.observer_pole, mass=e.mass, aero=aero,
            rolling=e.rolling_resistance * e.mass * e.gravity, efficiency=e.drivetrain_efficiency,
            regeneration=e.regeneration_efficiency if e.regeneration else 0.0,
            drag=aero / e.mass if v.air_drag else 0.0, channel=float(not cfg.channel_ideal),
            process_noise=float(nz.process_accel > 0.0), sigma_p=nz.position, sigma_v=nz.speed,
            grade=cfg.intersection.grade, weight=e.mass * e.gravity, vartheta=cfg.reward.setpoint_weight)
        return cls(cfg, Intersection(cfg.intersection), model, observer, kalman,
                   diagnosis_matrices(model, observer, kalman, noise_L, limit_slab(cfg)),
                   np.array(scalars, dtype=np.float64),
                   channel_parameters(cfg))


@dataclass(frozen=True)
class BatchScenario:
    """Static arrays of a batch of scenarios, shapes (B, N, ...) (see :class:`Scenario`)."""

    present: np.ndarray
    route: np.ndarray
    phases: np.ndarray
    start_step: np.ndarray
    pred: np.ndarray
    fault: np.ndarray
    key: np.ndarray

    @classmethod
    def stack(cls, scenarios: list[Scenario]) -> BatchScenario:
        arrays = [np.ascontiguousarray(np.stack([getattr(s, name) for s in scenarios]))
                  for name in ("present", "route", "phases", "start_step", "pred", "fault")]
        return cls(*arrays, np.array([s.key for s in scenarios], dtype=np.uint64))


@dataclass(frozen=True)
class SimState:
    """Changing state of a batch (physics step ``k`` is shared by the batch).

    ``X`` (B, N, 4) true states; ``Y`` (B, N, 4) the states as measured and broadcast (sensor
    noise and a ``sensor_bias`` fault); ``status`` (B, N).  The diagnosis of each vehicle from
    its messages (:mod:`cavenv.diagnosis`), packed in ``est`` (B, N, N_EST) and read through the
    properties ``X_hat`` (B, N, 4) and ``f_hat`` (B, N) [m/s^2], ``alarm`` (B, N) [s] how long
    |f_hat| has exceeded the threshold (-1: it does not), ``detected_at`` (B, N) [s] when the
    fault was declared (inf: not declared); ``P`` (B, N, 5, 5) the Kalman covariance.  The
    channel (:mod:`cavenv.v2v_channel`; empty arrays, and a ring of one unused slot, for the
    ideal channel): ``ring`` (B, N, D, N_MSG) the messages of the last D steps, ``arrivals``
    (B, N + 1, D, N), and per receiver (rows 0..N-1 the vehicles, row N the coordinator)
    ``rx_s`` (send step of the newest message received, -1: none), ``rx_y`` its state,
    ``rx_new``, and the links' Gilbert-Elliott ``ge``.
    """

    k: int | np.ndarray  # the physics step: shared by the batch, or (B,) per scenario (cavenv.vector_env)
    X: np.ndarray
    status: np.ndarray
    Y: np.ndarray
    est: np.ndarray
    P: np.ndarray
    ring: np.ndarray
    arrivals: np.ndarray
    rx_s: np.ndarray
    rx_y: np.ndarray
    rx_new: np.ndarray
    ge: np.ndarray

    @classmethod
    def initial(cls, params: SimParams, batch: BatchScenario) -> SimState:
        """Step 0, with the vehicles due at t = 0 already on the road (and their first messages)."""
        B, N = batch.present.shape
        if params.cfg.channel_ideal:
            D, R, L = 1, 0, 0
        else:
            D, R, L = ring_length(params.cfg), N + 1, N
        st = cls(0, np.zeros((B, N, 4)), np.zeros((B, N), dtype=np.int8), np.zeros((B, N, 4)), new_estimators(B, N),
                 np.zeros((B, N, 5, 5)), np.zeros((B, N, D, N_MSG)), np.full((B, R, D, L), -1, dtype=np.int64),
                 np.full((B, R, L), -1, dtype=np.int64), np.zeros((B, R, L, 4)),
                 np.zeros((B, R, L), dtype=np.bool_), np.full((B, R, L), -1, dtype=np.int8))
        advance_serial(0, True, np.zeros((B, N, 2)), np.zeros((B, N, N_ACC)), EMPTY_RECORD,
                        *_kernel_args(params, batch, st))
        return st

    @property
    def X_hat(self) -> np.ndarray:
        return self.est[..., E_XHAT:E_XHAT + 4]

    @property
    def f_hat(self) -> np.ndarray:
        return self.est[..., E_FHAT]

    @property
    def alarm(self) -> np.ndarray:
        return self.est[..., E_ALARM]

    @property
    def detected_at(self) -> np.ndarray:
        return self.est[..., E_DETECTED]

    @property
    def detected(self) -> np.ndarray:
        """(B, N) bool: the vehicle's fault has been declared."""
        return np.isfinite(self.detected_at)

    def arrays(self) -> tuple:
        """The state's arrays, in field order (everything but k)."""
        return (self.X, self.status, self.Y, self.est, self.P, self.ring, self.arrivals, self.rx_s, self.rx_y,
                self.rx_new, self.ge)

    def copy(self) -> SimState:
        return SimState(self.k, *(a.copy() for a in self.arrays()))

    def at_step(self, k: int | np.ndarray) -> SimState:
        """This state's arrays (shared, not copied) at step ``k``: the state :func:`advance` returns.
        Built without the frozen dataclass's field-by-field ``__init__`` (12 ``object.__setattr__``, 4 µs:
        the env makes one every step)."""
        new = object.__new__(SimState)
        new.__dict__.update(self.__dict__)
        new.__dict__["k"] = k
        return new


# columns of a recording: X (4), the fault f, r*_p, the plane pose (3), status, the nearest
# distance, f_hat, the battery power and the limit that bound the step (cavenv.vehicle_limits LIMIT_*)
R_X, R_F, R_RNOM, R_POSE, R_STATUS, R_NEAR, R_FHAT, R_POWER, R_LIMIT = 0, 4, 5, 6, 9, 10, 11, 12, 13
N_REC = 14


@dataclass(frozen=True)
class Recording:
    """Per-physics-step records of one :func:`advance` call, ``data`` (n_sub, B, N, N_REC);
    the properties give X (4), f, r_nominal_p, pose (3), status, nearest, f_hat, power and limit."""

    data: np.ndarray

    X = property(lambda self: self.data[..., R_X:R_X + 4])
    f = property(lambda self: self.data[..., R_F])
    r_nominal_p = property(lambda self: self.data[..., R_RNOM])
    pose = property(lambda self: self.data[..., R_POSE:R_POSE + 3])
    status = property(lambda self: self.data[..., R_STATUS].astype(np.int8))
    nearest = property(lambda self: self.data[..., R_NEAR])
    f_hat = property(lambda self: self.data[..., R_FHAT])
    power = property(lambda self: self.data[..., R_POWER])
    limit = property(lambda self: self.data[..., R_LIMIT].astype(np.int8))


def _kernel_args(params: SimParams, batch: BatchScenario, st: SimState) -> tuple:
    if isinstance(st.k, np.ndarray) and st.k.ndim:
        k0 = np.ascontiguousarray(st.k, dtype=np.int64)
    else:  # shared by the batch
        k0 = np.empty(batch.present.shape[0], dtype=np.int64)
        k0[:] = st.k
    return (k0, params.scalars, params.channel, params.matrices, params.inter.table, batch.route, batch.phases,
            batch.start_step, batch.pred, batch.fault, batch.present, batch.key, st.X, st.status, st.Y, st.est, st.P,
            st.ring, st.arrivals, st.rx_s, st.rx_y, st.rx_new, st.ge)


def advance(params: SimParams, batch: BatchScenario, state: SimState, delta_r: np.ndarray,
            n_sub: int, record: bool = False, inplace: bool = False) -> tuple[SimState, np.ndarray, Recording | None]:
    """Advance ``n_sub`` physics steps with the set-point increments held; a pure function.

    :param delta_r: (B, N, 2) [m] set-point increments, held over the ``n_sub`` steps.
    :param inplace: reuse the arrays of ``state`` for the new state (saves the copies when the
        caller owns the state and drops the old one, as the env does).
    :returns: the new state, the accumulator (B, N, N_ACC) of this call, and the per-step
        recording when ``record`` is true.
    """
    B, N = batch.present.shape
    st = state if inplace else state.copy()
    acc = np.zeros((B, N, N_ACC))
    rec = Recording(np.zeros((n_sub, B, N, N_REC))) if record else None
    kernel = _advance_parallel if B >= 32 else advance_serial
    kernel(n_sub, False, np.ascontiguousarray(delta_r, dtype=np.float64), acc,
           rec.data if record else EMPTY_RECORD, *_kernel_args(params, batch, st))
    return st.at_step(st.k + n_sub), acc, rec


EMPTY_RECORD = np.zeros((0, 0, 0, N_REC))  # a recording of no steps: advance_serial records nothing


@njit(cache=True)
def _advance_scenario(b, n_sub, start, dr, acc, rec, k0, par, cpar, dm, table, route, phases, start_step, pred, fault,
                      present, key, X, status, Y, est, Pcov, ring, arrivals, rx_s, rx_y, rx_new, ge):
    r"""Advance scenario b of the batch by n_sub physics steps (the module docstring), in place;
    ``rec`` (n_sub, B, N, N_REC) records every step unless it is empty.  With ``start``, first
    the end of a step for step k0[b] alone (the initial state: :meth:`SimState.initial`);
    ``k0`` (B,) holds each scenario's physics step (they differ after per-scenario resets).

    A step is the sequence of phases in the loop at the end, like the steps of VMAS's
    ``World.step``; each phase is an inner function whose docstring says what it reads and
    writes.  They are closures rather than module-level functions with array arguments: numba
    inlines both, but it counts the references to every array argument of an inlined function,
    and in a phase that calls :func:`~cavenv.schedule.setpoint_p`, :func:`entry_clear` or an
    estimator its pruner cannot remove that counting (two atomic operations per array and call),
    which made the kernel 1.4 to 3 times slower; a closure reads this function's arrays.  For
    the same reason the phases branch on scalars read before the branch (``drove = moved[i]``)
    rather than on array elements read in the condition.
    """
    N = X.shape[1]
    record = rec.shape[0] > 0
    dt, kp, kd, kc, M = par[P_DT], par[P_KP], par[P_KD], par[P_KC], par[P_M]
    tol, delta, hl, hw, edec = par[P_TOL], par[P_DELTA], par[P_HL], par[P_HW], par[P_EDEC]
    mass, aero, roll, eta, regen = par[P_MASS], par[P_AERO], par[P_ROLL], par[P_ETA], par[P_REGEN]
    grade, weight, vartheta = par[P_GRADE], par[P_WEIGHT], par[P_VARTHETA]
    a_max, b_max, v_gov = par[P_AMAX], par[P_BMAX], par[P_GOV]
    limits_on = b_max < np.inf  # vehicle.limits (off: the linear plant, bounds infinite)
    c_drag, channel_on, literal = par[P_DRAG], par[P_CHANNEL] > 0.0, cpar[C_LITERAL] > 0.0
    noise_on = par[P_NOISE] > 0.0
    sig_p, sig_v = par[P_SIG_P], par[P_SIG_V]
    max_age = cpar[C_MAX_AGE] + 1e-9
    kind, gamma, thresh, hold_time = int(par[P_ESTIMATOR]), par[P_GAMMA], par[P_THRESH], par[P_HOLD]
    f_max, lam = par[P_FMAX], par[P_LAMBDA]
    history = int(cpar[C_HISTORY]) if channel_on else 0
    D = ring.shape[2]
    pred_b, status_b = pred[b], status[b]  # this scenario's rows
    # per-vehicle work arrays, over the steps of this call: r_p the held set-point r_p [m];
    # base the fault-free ZOH step; u the input that enters through Gamma_u on top of it,
    # f + a^d [m/s^2]; u_msg the inputs a message carries (cavenv.estimator_layout U_*); hold a
    # "stop" fault holds the car; moved drove in this step; p_old, v_old p [m] and p_dot [m/s]
    # before it; power the battery power [W]; pose (x [m], y [m], heading [rad]) of the vehicles
    # on the road; nearest the centre distance [m] to the nearest other one; fresh sends a
    # diagnosable message; limit the LIMIT_* code of the step (cavenv.vehicle_limits) and a_lim the
    # acceleration at the bound [m/s^2] while an actuator limit binds
    r_p, u, p_old, v_old, power = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N)
    limit, a_lim = np.zeros(N, dtype=np.int8), np.zeros(N)
    base, u_msg, pose, nearest = np.zeros((N, 4)), np.zeros((N, N_U)), np.zeros((N, 3)), np.full(N, np.inf)
    hold, moved = np.zeros(N, dtype=np.bool_), np.zeros(N, dtype=np.bool_)
    fresh = np.zeros(N, dtype=np.bool_)
    scratch = diagnosis_workspace()
    y_msg, u_in_msg = scratch[W_Y, :4], scratch[W_U, :N_U]  # the message diagnose reads
    acc[b, :, A_MIN_DIST] = np.inf

    def coupling(i, k):
        r"""The coupling input :math:`u^c_i = k_c (\hat{\dot p}_j - y_{\dot p, i})` [m/s^2] of
        driving vehicle i at t = k dt, and the vehicle j it is coupled to (-1: none, then
        :math:`u^c_i = 0`).  j is the driving predecessor
        (:func:`cavenv.status.coupled_predecessor`); :math:`\hat{\dot p}_j` [m/s] is, with the
        ideal channel, j's measured speed now; with ``channel.coupling: literal`` (20) that in a
        message arriving now (none: 0, the term of i's own speed stays); with ``hold`` that in
        the newest message, carried from its send time t_s to t along j's plan, and j = -1
        (autonomous following, no feedforward either) when it is older than
        ``channel.max_age``."""
        j = coupled_predecessor(pred_b, status_b, i)
        uc = 0.0
        if j >= 0:
            if not channel_on:
                uc = kc * (Y[b, j, 2] - Y[b, i, 2])
            elif literal:  # (20): rho_ij C_ij X_j(t - tau_ij), and the diagonal term always
                uc = kc * ((rx_y[b, i, j, 2] if rx_new[b, i, j] else 0.0) - Y[b, i, 2])
            elif rx_s[b, i, j] >= 0 and (k - rx_s[b, i, j]) * dt <= max_age:  # hold the newest
                v_j = rx_y[b, i, j, 2]
                if rx_s[b, i, j] < k:  # carried to t along j's plan (exact while j keeps it)
                    v_j += (profile_eval(phases[b, j], k * dt)[1]
                            - profile_eval(phases[b, j], rx_s[b, i, j] * dt)[1])
                uc = kc * (v_j - Y[b, i, 2])
            else:  # nothing fresh from j: autonomous following of the plan, no feedforward
                j = -1
        return uc, j

    def inputs(k):
        r"""Phase 1: the inputs of every driving vehicle, from what it measures and receives at
        t = k dt [s], held over the step.  The coupling :math:`u^c` [m/s^2] (:func:`coupling`);
        the set-point :math:`r_p = r^*_p(t + dt/2) + \Delta r_p` [m] (``r_p``; r*_p into
        ``acc[A_RNOM]``), :math:`r_q = \Delta r_q` [m]; the command
        :math:`a^{cmd} = k_p (r_p - p) - k_d \dot p + u^c` [m/s^2] and from it the fault f
        [m/s^2] of (2) (``acc[A_FAULT]``; ``hold``: a "stop" fault holds the car); the
        fault-free exact ZOH step :math:`\Phi X + \Gamma_r r + \Gamma_u u^c` (``base``) and the
        input on top of it, :math:`f + a^d` (``u``, with the air drag (21) at the mid-step speed
        of the drag-free step); the inputs the vehicle's message will carry (``u_msg``, with the
        drag of its measured speed)."""
        t = k * dt
        for i in range(N):
            if status[b, i] != DRIVING:
                continue
            uc, j = coupling(i, k)
            rn = setpoint_p(phases[b], i, j, t + 0.5 * dt, kp, kd, kc)
            r_p[i] = rn + dr[b, i, 0]
            a_cmd = kp * (r_p[i] - X[b, i, 0]) - kd * X[b, i, 2] + uc
            f, hold[i] = fault_accel(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], fault[b, i, 3], t, a_cmd,
                                     X[b, i, 2], kp, edec)
            acc[b, i, A_FAULT] = f
            acc[b, i, A_RNOM] = rn
            a_lim[i], limit[i] = saturate(a_cmd + f, a_max, b_max)
            if limits_on and X[b, i, 2] <= 0.0 and a_lim[i] <= HOLD_RELEASE:  # standing: the brakes hold
                limit[i] = LIMIT_HELD
            u_msg[i, U_LIMIT] = limit[i]  # the vehicle knows what its own limits do
            rq = dr[b, i, 1]
            for c in range(4):  # the fault-free exact-ZOH step
                acc_c = dm[D_GR, c, 0] * r_p[i] + dm[D_GR, c, 1] * rq + dm[D_GU, 0, c] * uc
                for n in range(4):
                    acc_c += dm[D_PHI, c, n] * X[b, i, n]
                base[i, c] = acc_c
            u[i] = f
            if c_drag > 0.0:  # (21): drag at the mid-step speed of the drag-free step
                vm = 0.5 * (X[b, i, 2] + base[i, 2] + dm[D_GU, 0, 2] * f)
                u[i] -= c_drag * vm * abs(vm)
                if limit[i] != LIMIT_FREE:  # or of the step at the bound
                    vm = X[b, i, 2] + 0.5 * a_lim[i] * dt
                    a_lim[i] -= c_drag * vm * abs(vm)
            u_msg[i, U_RP], u_msg[i, U_RQ], u_msg[i, U_C] = r_p[i], rq, uc
            u_msg[i, U_DRAG] = -c_drag * Y[b, i, 2] * abs(Y[b, i, 2])  # the drag the vehicle knows of

    def zoh_update(k):
        r"""Phase 2: the exact ZOH step of every driving vehicle,
        :math:`X^+ = \text{base} + \Gamma_u u + w_k`, with the process noise
        :math:`w_k = L z_k` of (20) (``noise.process_accel``); a car held by a "stop" fault stays
        where it is, and so does a standing car its brakes hold (``LIMIT_HELD``: speed 0 and an
        applied acceleration <= HOLD_RELEASE, :mod:`cavenv.vehicle_limits`), the noise included.
        While an actuator limit binds (``limit``), p and p_dot follow the exact step at constant
        acceleration ``a_lim`` instead (:func:`cavenv.vehicle_limits.constant_accel`), and so does a
        step whose command is inside the limits at t_k but whose linear step would leave them (its
        mean acceleration, drag aside, beyond -b_max or a_max: the command drifts within the step),
        at the bound it would cross, with that limit in the message;
        then the process noise (a disturbance outside the actuator limits), the speed governor
        at M + tolerance (:func:`~cavenv.vehicle_limits.govern`: it holds the speed whatever pushed
        it, so speeding is impossible), and speeds are floored at 0 (p does not go back).  A vehicle
        whose p [m] passes the end of its route exits (``acc[A_EXITED_NOW]``).  Sets ``moved`` and
        ``p_old``, ``v_old`` (p [m] and p_dot [m/s] before the step), and the applied deceleration
        into ``acc[A_MAX_DECEL]``."""
        for i in range(N):
            drives = status[b, i] == DRIVING
            moved[i] = drives
            if not drives:
                continue
            x0 = X[b, i, 0]
            p_old[i] = x0
            v_old[i] = X[b, i, 2]
            held = hold[i]
            if held:  # a stopped car ("stop" fault) stays where it is
                X[b, i, 2] = 0.0
                X[b, i, 3] = 0.0
            elif limit[i] == LIMIT_HELD:  # standing on its brakes: nothing moves it along its route
                X[b, i, 1], X[b, i, 3] = base[i, 1], base[i, 3]
                X[b, i, 2] = 0.0
            else:
                for c in range(4):
                    X[b, i, c] = base[i, c] + dm[D_GU, 0, c] * u[i]
                if limit[i] != LIMIT_FREE:
                    X[b, i, 0], X[b, i, 2] = constant_accel(x0, v_old[i], a_lim[i], dt)
                elif limits_on:  # a command inside the limits at t_k that leaves them within the step
                    a_mean = (X[b, i, 2] - v_old[i]) / dt
                    vm = v_old[i] + 0.5 * a_mean * dt
                    d = c_drag * vm * abs(vm)  # the drag's share of it (not the actuator's)
                    if a_mean + d < -b_max or a_mean + d > a_max:
                        limit[i] = LIMIT_BRAKE if a_mean + d < -b_max else LIMIT_ACCEL
                        u_msg[i, U_LIMIT] = limit[i]
                        a_bound = (-b_max if limit[i] == LIMIT_BRAKE else a_max) - d
                        X[b, i, 0], X[b, i, 2] = constant_accel(x0, v_old[i], a_bound, dt)
                if noise_on:  # a disturbance outside the actuator limits (the governor holds the speed, below)
                    z0, z1 = normal_pair(key[b], k, i, 0, S_PROCESS_0)
                    z2, z3 = normal_pair(key[b], k, i, 1, S_PROCESS_0)
                    for c in range(4):
                        X[b, i, c] += (dm[D_NOISE, c, 0] * z0 + dm[D_NOISE, c, 1] * z1 + dm[D_NOISE, c, 2] * z2
                                       + dm[D_NOISE, c, 3] * z3)
                p1, v1, cut = govern(X[b, i, 0], X[b, i, 2], x0, v_old[i], v_gov, dt)
                X[b, i, 0], X[b, i, 2] = p1, v1
                if cut > 0.0:  # the message says so (the estimators hold f_hat) however small the cut
                    u_msg[i, U_LIMIT] += GOVERNED
                    if cut > GOVERNOR_TOL:  # the metrics count it when it is more than round-off
                        limit[i] = LIMIT_GOVERNOR
                if X[b, i, 2] < 0.0:
                    X[b, i, 2] = 0.0
                    if X[b, i, 0] < x0:
                        X[b, i, 0] = x0
            decel = (v_old[i] - X[b, i, 2]) / dt
            if decel > acc[b, i, A_MAX_DECEL]:
                acc[b, i, A_MAX_DECEL] = decel
            if X[b, i, 0] >= table[route[b, i], C_LTOT]:
                status[b, i] = EXITED
                acc[b, i, A_EXITED_NOW] = 1.0

    def pairwise_safety():
        """Phase 3: every pair of vehicles on the road (driving or crashed) after the step.
        Plane poses into ``pose`` [m, m, rad], the centre distance (6) to the nearest other into
        ``nearest`` [m]; a pair whose footprints overlap (:func:`cavenv.safety.rectangles_overlap`
        with half length and width [m]) crashes: status CRASHED (``acc[A_CRASHED_NOW]`` for a car
        that was driving), speeds set to 0.  Its **cause** (``acc[A_CAUSED_NOW]``) is the vehicle of
        the pair that was driving and is later in the reservation order (the slots are numbered by
        free-flow arrival at the box, the FCFS order, :func:`cavenv.schedule.build_scenario`; under
        a signalized reference scheduler that is the arrival order, not the signal's): the follower that runs into
        its leader, the car that enters a conflict before the one reserved ahead of it has cleared
        it, any car that runs into a wreck; the other is the victim."""
        for i in range(N):
            if on_road(status[b, i]):
                x, y, h = route_pose(table, route[b, i], X[b, i, 0], X[b, i, 1])
                pose[i, 0], pose[i, 1], pose[i, 2] = x, y, h
        nearest[:] = np.inf
        hit = False
        for i in range(N):
            if not on_road(status[b, i]):
                continue
            for j in range(i + 1, N):
                if not on_road(status[b, j]):
                    continue
                dx, dy = pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]
                d2 = dx * dx + dy * dy  # squared until after the pairs (sqrt is monotone and correctly
                if d2 < nearest[i]:  # rounded: the root of the smallest square is the smallest root)
                    nearest[i] = d2
                if d2 < nearest[j]:
                    nearest[j] = d2
                if rectangles_overlap(pose[i, 0], pose[i, 1], pose[i, 2], pose[j, 0], pose[j, 1], pose[j, 2], hl,
                                      hw):
                    hit = True
                    cause = j if status[b, j] == DRIVING else i  # j > i: j is reserved after i
                    if status[b, cause] == DRIVING:
                        acc[b, cause, A_CAUSED_NOW] = 1.0
                    for v in (i, j):
                        if status[b, v] == DRIVING:
                            acc[b, v, A_CRASHED_NOW] = 1.0
                        X[b, v, 2] = 0.0
                        X[b, v, 3] = 0.0
        for i in range(N):
            nearest[i] = np.sqrt(nearest[i])
        if hit:  # after every pair: a car in several collisions of the step is judged as driving
            for i in range(N):
                if status[b, i] == DRIVING and acc[b, i, A_CRASHED_NOW] == 1.0:
                    status[b, i] = CRASHED

    def integrals():
        r"""Phase 4: the integrals over the step of every vehicle that drove in it, into ``acc``:
        the integrand of (12), :math:`(M - \dot p)^2 + \vartheta |\Delta r|^2`, times dt [m^2/s]
        (A_OBJECTIVE, :func:`cavenv.objective.objective_rate`) and :math:`|\Delta r|^2 dt`
        [m^2 s] (A_DR2); the time [s] closer than delta to another vehicle (A_DELTA_TIME) and
        above M + tolerance (A_SPEEDING_TIME); the smallest and the last nearest distance [m]
        (A_MIN_DIST, A_NEAREST); and the battery energy [J] of (23)-(24) (A_ENERGY; the power
        [W] into ``power``) from the wheel work
        :math:`\tfrac{1}{2} M (v_+^2 - v_-^2) + (\tfrac{1}{2}\sigma C_D H \bar v^2 + C_r M g)\,\bar v\,dt
        + M g (h_+ - h_-)` at the mean speed :math:`\bar v` (a car stopped by a collision this
        step spends and recovers nothing), drawn through eta or recovered at the regeneration
        efficiency."""
        for i in range(N):
            drove = moved[i]
            if not drove:
                continue
            dr2 = dr[b, i, 0] ** 2 + dr[b, i, 1] ** 2
            acc[b, i, A_OBJECTIVE] += objective_rate(X[b, i, 2], dr2, M, vartheta) * dt
            acc[b, i, A_DR2] += dr2 * dt
            near, v_now, v_before = nearest[i], X[b, i, 2], v_old[i]
            if near < delta:
                acc[b, i, A_DELTA_TIME] += dt
            if v_now > M + tol:
                acc[b, i, A_SPEEDING_TIME] += dt
            lim = limit[i]
            if lim == LIMIT_GOVERNOR:
                acc[b, i, A_GOVERNOR_TIME] += dt
            elif lim == LIMIT_ACCEL or lim == LIMIT_BRAKE:
                acc[b, i, A_LIMIT_TIME] += dt
            if near < acc[b, i, A_MIN_DIST]:
                acc[b, i, A_MIN_DIST] = near
            acc[b, i, A_NEAREST] = near
            # (23)-(24): M v a dt over the step is the change of kinetic energy exactly, M g dh
            v_new = v_now if acc[b, i, A_CRASHED_NOW] == 0.0 else v_before
            vm = 0.5 * (v_new + v_before)
            work = 0.5 * mass * (v_new * v_new - v_before * v_before) + (aero * vm * vm + roll) * vm * dt
            if grade != 0.0:  # M g dh/dt dt: the change of potential energy over the step
                work += weight * (route_elevation(table, route[b, i], X[b, i, 0], grade)
                                  - route_elevation(table, route[b, i], p_old[i], grade))
            power[i] = (work / eta if work > 0.0 else work * regen) / dt
            acc[b, i, A_ENERGY] += power[i] * dt

    def enter_and_broadcast(kn):
        r"""Phase 5, at the end of the step (t = kn dt [s]): the vehicles due by step kn enter at
        (s_0, 0, v_0, 0) if their entry is clear (:func:`entry_clear`, the footprints lengthened
        by delta / 2 [m] each way); then every vehicle on the road, and every one that drove in
        this step, measures its state,
        :math:`y = X + (\text{sensor bias}, 0, 0, 0) + (\sigma_p z_0, \sigma_p z_1, \sigma_v z_2,
        \sigma_v z_3)` into ``Y`` [m, m, m/s, m/s], and (with the channel) puts its message into
        the send ring ``ring[b, i, kn % D]``: MSG_DRIVING (diagnosable, ``fresh``) or
        MSG_STANDING (a wreck); a vehicle that left during this env step only listens, from
        where it left (MSG_LISTENING)."""
        tn = kn * dt
        for i in range(N):
            left, drove, s = acc[b, i, A_EXITED_NOW] > 0.0, moved[i], status[b, i]
            due = present[b, i] and kn >= start_step[b, i]
            fresh[i] = drove and s != CRASHED  # a car stopped by a collision is no data
            if s == WAITING and due:
                if entry_clear(b, i, table, route, phases, status, pose, hl + 0.5 * delta, hw, nearest, acc):
                    status[b, i] = DRIVING  # enter at (s_0, 0, v_0, 0)
                    X[b, i, 0] = phases[b, i, 0, 1]
                    X[b, i, 1] = 0.0
                    X[b, i, 2] = phases[b, i, 0, 2]
                    X[b, i, 3] = 0.0
                    fresh[i] = True
            sends = fresh[i]
            if not (on_road(status[b, i]) or sends):
                if channel_on:  # a vehicle that left during this env step still listens, where it left
                    slot = kn % D
                    ring[b, i, slot, M_KIND] = MSG_LISTENING if left else MSG_NONE
                    if left:  # a listener's position is read by the channel; MSG_NONE's is not
                        x, y, _ = route_pose(table, route[b, i], Y[b, i, 0], Y[b, i, 1])
                        ring[b, i, slot, M_XY], ring[b, i, slot, M_XY + 1] = x, y
                continue
            for c in range(4):
                Y[b, i, c] = X[b, i, c]
            bias = sensor_offset(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], tn)
            Y[b, i, 0] += bias
            if sig_p > 0.0 or sig_v > 0.0:
                z0, z1 = normal_pair(key[b], kn, i, 0, S_SENSOR_0)
                z2, z3 = normal_pair(key[b], kn, i, 1, S_SENSOR_0)
                Y[b, i, 0] += sig_p * z0
                Y[b, i, 1] += sig_p * z1
                Y[b, i, 2] += sig_v * z2
                Y[b, i, 3] += sig_v * z3
            if channel_on:
                slot = kn % D
                ring[b, i, slot, M_KIND] = MSG_DRIVING if sends else MSG_STANDING
                for c in range(4):
                    ring[b, i, slot, M_Y + c] = Y[b, i, c]
                for c in range(N_U):
                    ring[b, i, slot, M_U + c] = u_msg[i, c]
                x, y, _ = route_pose(table, route[b, i], Y[b, i, 0], Y[b, i, 1])
                ring[b, i, slot, M_XY], ring[b, i, slot, M_XY + 1] = x, y

    def diagnose_received(kn):
        """Phase 6, after the channel has delivered step kn's messages: the diagnosing
        coordinator (receiver row N) runs each vehicle's estimator
        (:func:`cavenv.diagnosis.diagnose`: adaptive observer or Kalman filter, on the state y
        and the inputs u of the message) on the diagnosable message that reached it now,
        updating ``est`` (x_hat, f_hat [m/s^2], alarm and detection times [s]) and ``Pcov``.
        With the ideal channel that is every fresh vehicle's measurement now."""
        tn = kn * dt
        for j in range(N):
            if channel_on:
                s_msg = rx_s[b, N, j]
                arrived, msg_kind = rx_new[b, N, j], ring[b, j, s_msg % D, M_KIND]
                if not (arrived and msg_kind == MSG_DRIVING):
                    continue
                for c in range(4):
                    y_msg[c] = ring[b, j, s_msg % D, M_Y + c]
                for c in range(N_U):
                    u_in_msg[c] = ring[b, j, s_msg % D, M_U + c]
            else:
                sent = fresh[j]
                if not sent:
                    continue
                s_msg = kn
                for c in range(4):
                    y_msg[c] = Y[b, j, c]
                for c in range(N_U):
                    u_in_msg[c] = u_msg[j, c]
            diagnose(kind, b, j, s_msg, tn, ring, history, dm, dt, lam, gamma, thresh, hold_time, f_max, est, Pcov,
                     scratch)

    def record_step(m):
        """Phase 7: row m of the recording (:class:`Recording`): X, the fault f [m/s^2], r*_p
        [m], the plane pose [m, m, rad] (where it is, or where it left the road), status, the
        nearest distance [m], f_hat [m/s^2] and the battery power [W] (f, r*_p and the power
        are 0 for a vehicle that did not drive in the step)."""
        for i in range(N):
            drove, s = moved[i], status[b, i]
            for c in range(4):
                rec[m, b, i, R_X + c] = X[b, i, c]
            rec[m, b, i, R_F] = acc[b, i, A_FAULT] if drove else 0.0
            rec[m, b, i, R_RNOM] = acc[b, i, A_RNOM] if drove else 0.0
            rec[m, b, i, R_STATUS] = s
            rec[m, b, i, R_NEAR] = nearest[i]
            rec[m, b, i, R_FHAT] = est[b, i, E_FHAT]
            rec[m, b, i, R_POWER] = power[i] if drove else 0.0
            rec[m, b, i, R_LIMIT] = limit[i] if drove else 0
            if s != WAITING:  # where it is, or where it left the road
                x, y, h = route_pose(table, route[b, i], X[b, i, 0], X[b, i, 1])
                rec[m, b, i, R_POSE], rec[m, b, i, R_POSE + 1], rec[m, b, i, R_POSE + 2] = x, y, h

    for m in range(-1 if start else 0, n_sub):
        k = k0[b] + m  # the step from t = k dt to t = (k + 1) dt (k0: each scenario's own step)
        if m >= 0:
            inputs(k)
            zoh_update(k)
            pairwise_safety()
            integrals()
        enter_and_broadcast(k + 1)
        if channel_on:
            channel_step(b, k + 1, cpar, key[b], ring, arrivals, rx_s, rx_y, rx_new, ge)
        diagnose_received(k + 1)
        if record and m >= 0:
            record_step(m)


@njit(cache=True, inline="always")
def entry_clear(b, i, table, route, phases, status, pose, half_length, half_width, nearest, acc):
    """May vehicle i of scenario b enter now?  Only if its footprint at the entry point,
    lengthened to ``half_length`` [m] each way (half a car + delta / 2), touches no vehicle on
    the road (driving or a wreck; the others lengthened the same, so bumpers stay delta
    apart; a car in the next lane does not count).  If it enters, its pose goes into ``pose``
    and the centre distances into ``nearest`` and the accumulator ``acc``, so that the
    distance metrics see the step it entered on."""
    x0, y0, h0 = route_pose(table, route[b, i], phases[b, i, 0, 1], 0.0)
    d_min = np.inf
    for j in range(status.shape[1]):
        if j != i and on_road(status[b, j]):
            if rectangles_overlap(x0, y0, h0, pose[j, 0], pose[j, 1], pose[j, 2], half_length, half_width):
                return False
            d_min = min(d_min, np.sqrt((pose[j, 0] - x0) ** 2 + (pose[j, 1] - y0) ** 2))
    pose[i, 0], pose[i, 1], pose[i, 2] = x0, y0, h0
    nearest[i] = d_min
    acc[b, i, A_NEAREST] = d_min
    acc[b, i, A_MIN_DIST] = min(acc[b, i, A_MIN_DIST], d_min)
    for j in range(status.shape[1]):
        if j != i and on_road(status[b, j]):
            d = np.sqrt((pose[j, 0] - x0) ** 2 + (pose[j, 1] - y0) ** 2)
            nearest[j] = min(nearest[j], d)
            acc[b, j, A_MIN_DIST] = min(acc[b, j, A_MIN_DIST], d)
    return True


@njit(cache=True)
def advance_serial(n_sub, start, dr, acc, rec, k0, par, cpar, dm, table, route, phases, start_step, pred, fault,
                   present, key, X, status, Y, est, Pcov, ring, arrivals, rx_s, rx_y, rx_new, ge):
    """The kernel of :func:`advance` for small batches, one scenario after the other on one thread (the
    arguments of :func:`_advance_scenario`; ``rec`` :data:`EMPTY_RECORD` records nothing).  The env view's
    step calls it directly with the arguments it holds for an episode (:class:`cavenv.episode.SingleScenarioStep`)."""
    for b in range(X.shape[0]):
        _advance_scenario(b, n_sub, start, dr, acc, rec, k0, par, cpar, dm, table, route, phases, start_step, pred,
                          fault, present, key, X, status, Y, est, Pcov, ring, arrivals, rx_s, rx_y, rx_new, ge)


# A separate function, not the same one compiled twice: numba's cache keys entries by function,
# and two dispatchers of one function would load each other's (serial / parallel) machine code.
@njit(cache=True, parallel=True)
def _advance_parallel(n_sub, start, dr, acc, rec, k0, par, cpar, dm, table, route, phases, start_step, pred, fault,
                      present, key, X, status, Y, est, Pcov, ring, arrivals, rx_s, rx_y, rx_new, ge):
    for b in prange(X.shape[0]):
        _advance_scenario(b, n_sub, start, dr, acc, rec, k0, par, cpar, dm, table, route, phases, start_step, pred,
                          fault, present, key, X, status, Y, est, Pcov, ring, arrivals, rx_s, rx_y, rx_new, ge)


def received_states(state: SimState, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """What the coordinator has received: states (B, N, 4) and their ages (B, N) [s] (inf:
    nothing received yet).  With the ideal channel these are the measured states, age 0."""
    if state.rx_s.shape[1] == 0:
        age = np.where(state.status != WAITING, 0.0, np.inf)
        return state.Y.copy(), age
    s = state.rx_s[:, -1]
    age = np.where(s >= 0, (np.reshape(state.k, (-1, 1)) - s) * dt, np.inf)
    return state.rx_y[:, -1].copy(), age


def current_setpoints(params: SimParams, batch: BatchScenario, state: SimState) -> np.ndarray:
    """Nominal r* (B, N, 2) [m] at the state's time, with the coupling that is on now."""
    out = np.zeros(batch.present.shape + (2,))
    v = params.cfg.vehicle
    t = np.broadcast_to(np.asarray(state.k, dtype=np.int64), batch.present.shape[:1]) * params.cfg.dt
    _current_setpoints(t, batch.phases, batch.pred, state.status, v.kp, v.kd, v.kc, out)
    return out


@njit(cache=True)
def _current_setpoints(t, phases, pred, status, kp, kd, kc, out):
    for b in range(status.shape[0]):
        for i in range(status.shape[1]):
            if status[b, i] == DRIVING:
                j = coupled_predecessor(pred[b], status[b], i)
                out[b, i, 0] = setpoint_p(phases[b], i, j, t[b], kp, kd, kc)
