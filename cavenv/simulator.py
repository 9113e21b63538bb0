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
coupling is on while the predecessor is on the road.  r* is sampled at the middle of the step,
so that holding it over the step follows a ramp without lag (sampled at t_k the vehicle would
settle M dt / 2 behind its plan).  Optional terms:

* air drag (21)-(22), ``vehicle.air_drag``: :math:`a^d = -\tfrac{1}{2}\sigma C_D H\,\bar v|\bar v| / M_i`
  at the mid-step speed :math:`\bar v` of the drag-free step (second order in dt);
* process noise of (20), ``noise.process_accel``: :math:`w_i = L z`, :math:`L L^T = Q_d` by
  Van Loan (:mod:`cavenv.process_noise`);
* sensor noise on the measured (and broadcast) state, ``noise.position`` / ``noise.speed``.

Then speeds are kept non-negative (``p_dot < 0`` -> 0: the brakes hold the car, DESIGN.md note
3).  Vehicles enter at their ``start_step`` (placed at the end of the step before, so a state at
step k already holds every vehicle due by k), leave (status EXITED) when ``p`` passes the end of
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
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .adaptive_observer import ObserverGains, design_observer
from .config import CAVConfig
from .counter_rng import S_PROCESS_0, S_SENSOR_0, normal_pair
from .diagnosis import EST_KALMAN, EST_NONE, EST_OBSERVER, U_C, U_DRAG, U_RP, U_RQ, diagnose, diagnosis_workspace
from .faults import fault_accel, sensor_offset
from .geometry import C_LTOT, Intersection, route_elevation, route_pose
from .group_model import DiscreteVehicle
from .kalman_estimator import KalmanGains, design_kalman
from .process_noise import noise_factor, van_loan, vehicle_matrices_noise
from .safety import rectangles_overlap
from .schedule import Scenario, setpoint_p
from .v2v_channel import (
    C_LITERAL,
    M_KIND,
    M_STEP,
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

WAITING, DRIVING, EXITED, CRASHED = 0, 1, 2, 3

# Columns of the per-vehicle accumulator filled by one call of the kernel.
A_SPEED_ERR, A_DR2, A_DELTA_TIME, A_SPEEDING_TIME, A_MIN_DIST, A_CRASHED_NOW, A_EXITED_NOW, \
    A_FAULT, A_RNOM, A_NEAREST, A_ENERGY = range(11)
N_ACC = 11

# Layout of the scalar parameter vector passed to the kernel.
P_DT, P_KP, P_KD, P_KC, P_M, P_TOL, P_DELTA, P_HL, P_HW, P_EDEC, P_RANGE, P_ESTIMATOR, P_GAMMA, P_THRESH, \
    P_HOLD, P_FMAX, P_LAMBDA, P_MASS, P_AERO, P_ROLL, P_ETA, P_REGEN, P_DRAG, P_CHANNEL, P_NOISE, \
    P_SIG_P, P_SIG_V, P_GRADE, P_WEIGHT = range(29)

_ESTIMATOR_CODES = {"none": EST_NONE, "adaptive_observer": EST_OBSERVER, "kalman": EST_KALMAN}


@dataclass(frozen=True)
class SimParams:
    """Static, derived parameters of a config: matrices and the scalar vectors."""

    cfg: CAVConfig
    inter: Intersection
    model: DiscreteVehicle
    observer: ObserverGains
    kalman: KalmanGains
    noise_L: np.ndarray   # (4, 4) factor of the process-noise covariance Q_d (Van Loan)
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
        if d.estimator == "kalman" and 3.0 * kalman.steady_fault_std >= d.threshold:
            warnings.warn(f"diagnosis.threshold: {d.threshold} m/s^2 is within 3 standard deviations of the "
                          f"Kalman estimate in steady state ({kalman.steady_fault_std:.3g} m/s^2 with this noise): "
                          "the filter never counts as settled and declares no fault; raise the threshold above "
                          f"{3.0 * kalman.steady_fault_std:.3g} m/s^2 or lower diagnosis.fault_walk", stacklevel=2)
        aero = 0.5 * e.air_density * e.drag_coefficient * e.frontal_area
        scalars = np.array([cfg.dt, v.kp, v.kd, v.kc, cfg.speed_limit, cfg.speed_tolerance,
                            cfg.delta, 0.5 * v.length, 0.5 * v.width, v.emergency_decel,
                            cfg.v2v_range, _ESTIMATOR_CODES[d.estimator], observer.gamma,
                            d.threshold, d.hold, d.f_max, d.observer_pole, e.mass, aero,
                            e.rolling_resistance * e.mass * e.gravity, e.drivetrain_efficiency,
                            e.regeneration_efficiency if e.regeneration else 0.0,
                            aero / e.mass if v.air_drag else 0.0, float(not cfg.channel_ideal),
                            float(nz.process_accel > 0.0), nz.position, nz.speed, cfg.intersection.grade,
                            e.mass * e.gravity])
        return cls(cfg, Intersection(cfg.intersection), model, observer, kalman, noise_L,
                   scalars, channel_parameters(cfg))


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
        return cls(*(np.ascontiguousarray(np.stack([getattr(s, name) for s in scenarios]))
                     for name in ("present", "route", "phases", "start_step", "pred", "fault", "key")))


@dataclass(frozen=True)
class SimState:
    """Changing state of a batch (physics step ``k`` is shared by the batch).

    ``X`` (B, N, 4) true states; ``Y`` (B, N, 4) the states as measured and broadcast (sensor
    noise and a ``sensor_bias`` fault); ``status`` (B, N).  The diagnosis of each vehicle from
    its messages (:mod:`cavenv.diagnosis`): ``X_hat`` (B, N, 4) and ``f_hat`` (B, N) [m/s^2],
    ``P`` (B, N, 5, 5) the Kalman covariance, ``y_last`` / ``s_last`` the newest message
    processed, ``alarm`` (B, N) [s] how long |f_hat| has exceeded the threshold,
    ``detected_at`` (B, N) [s] when the fault was declared (inf: not declared).  The channel
    (:mod:`cavenv.v2v_channel`; empty arrays for the ideal channel): ``ring`` (B, N, D, N_MSG)
    the messages of the last D steps, ``arrivals`` (B, N + 1, N, D), and per receiver (rows
    0..N-1 the vehicles, row N the coordinator) ``rx_s`` (send step of the newest message
    received, -1: none), ``rx_y`` its state, ``rx_new``, and the links' Gilbert-Elliott ``ge``.
    """

    k: int
    X: np.ndarray
    status: np.ndarray
    Y: np.ndarray
    X_hat: np.ndarray
    f_hat: np.ndarray
    P: np.ndarray
    y_last: np.ndarray
    s_last: np.ndarray
    alarm: np.ndarray
    detected_at: np.ndarray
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
        st = cls(0, np.zeros((B, N, 4)), np.zeros((B, N), dtype=np.int8), np.zeros((B, N, 4)),
                 np.zeros((B, N, 4)), np.zeros((B, N)), np.zeros((B, N, 5, 5)), np.zeros((B, N, 4)),
                 np.full((B, N), -1, dtype=np.int64), np.zeros((B, N)), np.full((B, N), np.inf),
                 np.zeros((B, L, D, N_MSG)), np.full((B, R, L, D), -1, dtype=np.int64),
                 np.full((B, R, L), -1, dtype=np.int64), np.zeros((B, R, L, 4)),
                 np.zeros((B, R, L), dtype=np.bool_), np.full((B, R, L), -1, dtype=np.int8))
        _start_all(*_kernel_args(params, batch, st))
        return st

    @property
    def detected(self) -> np.ndarray:
        """(B, N) bool: the vehicle's fault has been declared."""
        return np.isfinite(self.detected_at)

    def copy(self) -> SimState:
        return SimState(self.k, *(getattr(self, f.name).copy() for f in dataclasses.fields(self)[1:]))


@dataclass(frozen=True)
class Recording:
    """Per-physics-step records of one :func:`advance` call, shapes (n_sub, B, N, ...)."""

    X: np.ndarray
    f: np.ndarray
    r_nominal_p: np.ndarray
    pose: np.ndarray
    status: np.ndarray
    nearest: np.ndarray
    f_hat: np.ndarray
    power: np.ndarray


def _kernel_args(params: SimParams, batch: BatchScenario, st: SimState) -> tuple:
    m, ob, kf = params.model, params.observer, params.kalman
    return (st.k, params.scalars, params.channel, m.Phi, m.Gamma_r, m.Gamma_u, ob.L, ob.F, kf.Phi_a, kf.Q_a, kf.R,
            kf.P0, params.noise_L, params.inter.table, batch.route, batch.phases, batch.start_step, batch.pred,
            batch.fault, batch.present, batch.key, st.X, st.status, st.Y, st.X_hat, st.f_hat, st.P, st.y_last,
            st.s_last, st.alarm, st.detected_at, st.ring, st.arrivals, st.rx_s, st.rx_y, st.rx_new, st.ge)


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
    if record:
        rec = Recording(np.zeros((n_sub, B, N, 4)), np.zeros((n_sub, B, N)), np.zeros((n_sub, B, N)),
                        np.zeros((n_sub, B, N, 3)), np.zeros((n_sub, B, N), dtype=np.int8),
                        np.zeros((n_sub, B, N)), np.zeros((n_sub, B, N)), np.zeros((n_sub, B, N)))
        buffers = (rec.X, rec.f, rec.r_nominal_p, rec.pose, rec.status, rec.nearest, rec.f_hat, rec.power)
    else:
        rec = None
        buffers = _EMPTY_RECORD
    kernel = _advance_parallel if B >= 32 else _advance_serial
    kernel(n_sub, np.ascontiguousarray(delta_r, dtype=np.float64), acc, record, *buffers,
           *_kernel_args(params, batch, st))
    return dataclasses.replace(st, k=st.k + n_sub), acc, rec


_EMPTY_RECORD = (np.zeros((0, 0, 0, 4)), np.zeros((0, 0, 0)), np.zeros((0, 0, 0)),
                 np.zeros((0, 0, 0, 3)), np.zeros((0, 0, 0), dtype=np.int8), np.zeros((0, 0, 0)),
                 np.zeros((0, 0, 0)), np.zeros((0, 0, 0)))


@njit(cache=True)
def _advance_scenario(b, n_sub, dr, acc, record, rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower,
                      k0, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
                      start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
                      alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge):
    """Advance scenario b of the batch by n_sub physics steps (the module docstring), in place."""
    N = X.shape[1]
    dt, kp, kd, kc, M = par[P_DT], par[P_KP], par[P_KD], par[P_KC], par[P_M]
    tol, delta, hl, hw, edec = par[P_TOL], par[P_DELTA], par[P_HL], par[P_HW], par[P_EDEC]
    mass, aero, roll, eta, regen = par[P_MASS], par[P_AERO], par[P_ROLL], par[P_ETA], par[P_REGEN]
    grade, weight = par[P_GRADE], par[P_WEIGHT]
    c_drag, channel_on, literal = par[P_DRAG], par[P_CHANNEL] > 0.0, cpar[C_LITERAL] > 0.0
    noise_on = par[P_NOISE] > 0.0
    acc[b, :, A_MIN_DIST] = np.inf
    v_old = np.zeros(N)
    p_old = np.zeros(N)
    power = np.zeros(N)
    r_p = np.zeros(N)
    u = np.zeros(N)
    u_msg = np.zeros((N, 4))
    hold = np.zeros(N, dtype=np.bool_)
    moved = np.zeros(N, dtype=np.bool_)
    leaving = np.zeros(N, dtype=np.bool_)
    scratch = diagnosis_workspace()
    pose = np.zeros((N, 3))
    base = np.zeros((N, 4))
    nearest = np.zeros(N)
    for m in range(n_sub):
        k = k0 + m
        t = k * dt
        # 1. inputs from what the vehicle measures and receives at t (sampled and held)
        for i in range(N):
            if status[b, i] != DRIVING:
                continue
            j = pred[b, i]
            if j >= 0 and status[b, j] != DRIVING:
                j = -1
            rn = setpoint_p(phases[b], i, j, t + 0.5 * dt, kp, kd, kc)
            r_p[i] = rn + dr[b, i, 0]
            uc = 0.0
            if j >= 0:
                if not channel_on:
                    uc = kc * (Y[b, j, 2] - Y[b, i, 2])
                elif literal:  # (20): rho_ij C_ij X_j(t - tau_ij), and the diagonal term always
                    uc = kc * ((rx_y[b, i, j, 2] if rx_new[b, i, j] else 0.0) - Y[b, i, 2])
                elif rx_s[b, i, j] >= 0:  # hold the newest received state
                    uc = kc * (rx_y[b, i, j, 2] - Y[b, i, 2])
            a_cmd = kp * (r_p[i] - X[b, i, 0]) - kd * X[b, i, 2] + uc
            f, hold[i] = fault_accel(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2],
                                     fault[b, i, 3], t, a_cmd, X[b, i, 2], kp, edec)
            acc[b, i, A_FAULT] = f
            acc[b, i, A_RNOM] = rn
            rq = dr[b, i, 1]
            for c in range(4):  # the fault-free exact-ZOH step
                base[i, c] = (Phi[c, 0] * X[b, i, 0] + Phi[c, 1] * X[b, i, 1] + Phi[c, 2] * X[b, i, 2]
                              + Phi[c, 3] * X[b, i, 3] + Gr[c, 0] * r_p[i] + Gr[c, 1] * rq + Gu[c] * uc)
            u[i] = f
            if c_drag > 0.0:  # (21): drag at the mid-step speed of the drag-free step
                vm = 0.5 * (X[b, i, 2] + base[i, 2] + Gu[2] * f)
                u[i] -= c_drag * vm * abs(vm)
            u_msg[i, U_RP], u_msg[i, U_RQ], u_msg[i, U_C] = r_p[i], rq, uc
            u_msg[i, U_DRAG] = -c_drag * Y[b, i, 2] * abs(Y[b, i, 2])  # the drag the vehicle knows of
        # 2. exact ZOH update (with the process noise w_k = L z_k of (20))
        for i in range(N):
            moved[i] = status[b, i] == DRIVING
            if not moved[i]:
                continue
            x0 = X[b, i, 0]
            p_old[i] = x0
            v_old[i] = X[b, i, 2]
            if hold[i]:  # a stopped car ("stop" fault) stays where it is
                X[b, i, 2] = 0.0
                X[b, i, 3] = 0.0
            else:
                for c in range(4):
                    X[b, i, c] = base[i, c] + Gu[c] * u[i]
                if noise_on:
                    z0, z1 = normal_pair(key[b], k, i, 0, S_PROCESS_0)
                    z2, z3 = normal_pair(key[b], k, i, 1, S_PROCESS_0)
                    for c in range(4):
                        X[b, i, c] += Lnoise[c, 0] * z0 + Lnoise[c, 1] * z1 + Lnoise[c, 2] * z2 + Lnoise[c, 3] * z3
                if X[b, i, 2] < 0.0:
                    X[b, i, 2] = 0.0
                    if X[b, i, 0] < x0:
                        X[b, i, 0] = x0
            if X[b, i, 0] >= table[route[b, i], C_LTOT]:
                status[b, i] = EXITED
                acc[b, i, A_EXITED_NOW] = 1.0
        # 3. pairwise safety among vehicles on the road
        for i in range(N):
            if status[b, i] == DRIVING or status[b, i] == CRASHED:
                x, y, h = route_pose(table, route[b, i], X[b, i, 0], X[b, i, 1])
                pose[i, 0], pose[i, 1], pose[i, 2] = x, y, h
        nearest[:] = np.inf
        for i in range(N):
            si = status[b, i]
            if si != DRIVING and si != CRASHED:
                continue
            for j in range(i + 1, N):
                sj = status[b, j]
                if sj != DRIVING and sj != CRASHED:
                    continue
                dx, dy = pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d < nearest[i]:
                    nearest[i] = d
                if d < nearest[j]:
                    nearest[j] = d
                if rectangles_overlap(pose[i, 0], pose[i, 1], pose[i, 2], pose[j, 0], pose[j, 1],
                                      pose[j, 2], hl, hw):
                    for v in (i, j):
                        if status[b, v] == DRIVING:
                            status[b, v] = CRASHED
                            acc[b, v, A_CRASHED_NOW] = 1.0
                        X[b, v, 2] = 0.0
                        X[b, v, 3] = 0.0
        # 4. integrals for the reward, (12)
        for i in range(N):
            if moved[i]:
                e = (M - X[b, i, 2]) / M
                acc[b, i, A_SPEED_ERR] += e * e * dt
                acc[b, i, A_DR2] += (dr[b, i, 0] ** 2 + dr[b, i, 1] ** 2) * dt
                if nearest[i] < delta:
                    acc[b, i, A_DELTA_TIME] += dt
                if X[b, i, 2] > M + tol:
                    acc[b, i, A_SPEEDING_TIME] += dt
                if nearest[i] < acc[b, i, A_MIN_DIST]:
                    acc[b, i, A_MIN_DIST] = nearest[i]
                acc[b, i, A_NEAREST] = nearest[i]
                # (23)-(24): M v a dt over the step is the change of kinetic energy exactly, M g dh
                # (a car stopped by a collision this step spends and recovers nothing)
                v_new = X[b, i, 2] if acc[b, i, A_CRASHED_NOW] == 0.0 else v_old[i]
                vm = 0.5 * (v_new + v_old[i])
                work = 0.5 * mass * (v_new * v_new - v_old[i] * v_old[i]) + (aero * vm * vm + roll) * vm * dt
                if grade != 0.0:  # M g dh/dt dt: the change of potential energy over the step
                    work += weight * (route_elevation(table, route[b, i], X[b, i, 0], grade)
                                      - route_elevation(table, route[b, i], p_old[i], grade))
                power[i] = (work / eta if work > 0.0 else work * regen) / dt
                acc[b, i, A_ENERGY] += power[i] * dt
        # 5. vehicles whose time has come enter; everyone measures, broadcasts and is diagnosed
        for i in range(N):
            leaving[i] = acc[b, i, A_EXITED_NOW] > 0.0
        _start_step(b, k + 1, moved, leaving, u_msg, scratch, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, table,
                    route, phases, start_step, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last,
                    s_last, alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge)
        if record:
            for i in range(N):
                for c in range(4):
                    rX[m, b, i, c] = X[b, i, c]
                rf[m, b, i] = acc[b, i, A_FAULT] if moved[i] else 0.0
                rr[m, b, i] = acc[b, i, A_RNOM] if moved[i] else 0.0
                rstatus[m, b, i] = status[b, i]
                rnear[m, b, i] = nearest[i]
                rfhat[m, b, i] = f_hat[b, i]
                rpower[m, b, i] = power[i] if moved[i] else 0.0
                if status[b, i] != WAITING:  # where it is, or where it left the road
                    x, y, h = route_pose(table, route[b, i], X[b, i, 0], X[b, i, 1])
                    rpose[m, b, i, 0], rpose[m, b, i, 1], rpose[m, b, i, 2] = x, y, h


@njit(cache=True)
def _start_step(b, k, moved, leaving, u_msg, scratch, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, table, route,
                phases, start_step, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last, alarm,
                detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge):
    """At step k: entries, measurements y_k, the messages of step k and the diagnosis of them.

    A message is diagnosed when its sender moved over the last step (or has just entered);
    a crashed car keeps broadcasting its (standing) state but is not diagnosed.  ``leaving``
    marks the vehicles that left the road during the current env step.
    """
    N = X.shape[1]
    dt = par[P_DT]
    kind, gamma, thresh, hold_time, f_max = int(par[P_ESTIMATOR]), par[P_GAMMA], par[P_THRESH], par[P_HOLD], \
        par[P_FMAX]
    sig_p, sig_v = par[P_SIG_P], par[P_SIG_V]
    channel_on = par[P_CHANNEL] > 0.0
    t = k * dt
    for i in range(N):
        fresh = moved[i]
        if status[b, i] == WAITING and present[b, i] and k >= start_step[b, i]:
            status[b, i] = DRIVING  # enter at (s_0, 0, v_0, 0)
            X[b, i, 0] = phases[b, i, 0, 1]
            X[b, i, 1] = 0.0
            X[b, i, 2] = phases[b, i, 0, 2]
            X[b, i, 3] = 0.0
            fresh = True
        on_road = status[b, i] == DRIVING or status[b, i] == CRASHED
        if not (on_road or fresh):
            if channel_on:  # a vehicle that left during this env step still listens
                ring[b, i, k % ring.shape[2], M_KIND] = MSG_LISTENING if leaving[i] else MSG_NONE
            continue
        for c in range(4):
            Y[b, i, c] = X[b, i, c]
        Y[b, i, 0] += sensor_offset(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], t)
        if sig_p > 0.0 or sig_v > 0.0:
            z0, z1 = normal_pair(key[b], k, i, 0, S_SENSOR_0)
            z2, z3 = normal_pair(key[b], k, i, 1, S_SENSOR_0)
            Y[b, i, 0] += sig_p * z0
            Y[b, i, 1] += sig_p * z1
            Y[b, i, 2] += sig_v * z2
            Y[b, i, 3] += sig_v * z3
        if not channel_on:
            if fresh:
                diagnose(kind, b, i, k, t, Y[b, i], u_msg[i], ring[b, :0, 0], Phi, Gr, Gu, Lobs, Fobs, gamma,
                         Phi_a, Q_a, Rkf, P0, dt, thresh, hold_time, f_max,
                         X_hat, f_hat, Pcov, y_last, s_last, alarm, detected_at, scratch)
            continue
        slot = k % ring.shape[2]
        ring[b, i, slot, M_KIND] = MSG_DRIVING if fresh else MSG_STANDING
        for c in range(4):
            ring[b, i, slot, M_Y + c] = Y[b, i, c]
            ring[b, i, slot, M_U + c] = u_msg[i, c]
        x, y, _ = route_pose(table, route[b, i], Y[b, i, 0], Y[b, i, 1])
        ring[b, i, slot, M_XY], ring[b, i, slot, M_XY + 1] = x, y
        ring[b, i, slot, M_STEP] = k
    if not channel_on:
        return
    channel_step(b, k, cpar, key[b], ring, arrivals, rx_s, rx_y, rx_new, ge)
    D = ring.shape[2]
    for j in range(N):  # the coordinator (receiver row N) diagnoses what reached it
        if rx_new[b, N, j] and ring[b, j, rx_s[b, N, j] % D, M_KIND] == MSG_DRIVING:
            slot = rx_s[b, N, j] % D
            diagnose(kind, b, j, rx_s[b, N, j], t, ring[b, j, slot, M_Y:M_Y + 4], ring[b, j, slot, M_U:M_U + 4],
                     ring[b, j], Phi, Gr, Gu, Lobs, Fobs, gamma, Phi_a, Q_a, Rkf, P0, dt, thresh, hold_time, f_max,
                     X_hat, f_hat, Pcov, y_last, s_last, alarm, detected_at, scratch)


@njit(cache=True)
def _advance_serial(n_sub, dr, acc, record, rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower,
                    k0, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
                    start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
                    alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge):
    for b in range(X.shape[0]):
        _advance_scenario(b, n_sub, dr, acc, record, rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower,
                          k0, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
                          start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
                          alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge)


# A separate function, not the same one compiled twice: numba's cache keys entries by function,
# and two dispatchers of one function would load each other's (serial / parallel) machine code.
@njit(cache=True, parallel=True)
def _advance_parallel(n_sub, dr, acc, record, rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower,
                      k0, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
                      start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
                      alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge):
    for b in prange(X.shape[0]):
        _advance_scenario(b, n_sub, dr, acc, record, rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower,
                          k0, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
                          start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
                          alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge)


@njit(cache=True)
def _start_all(k, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, Lnoise, table, route, phases,
               start_step, pred, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last, s_last,
               alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge):
    N = X.shape[1]
    moved = np.zeros(N, dtype=np.bool_)
    u_msg = np.zeros((N, 4))
    scratch = diagnosis_workspace()
    for b in range(X.shape[0]):
        _start_step(b, k, moved, moved, u_msg, scratch, par, cpar, Phi, Gr, Gu, Lobs, Fobs, Phi_a, Q_a, Rkf, P0, table, route,
                    phases, start_step, fault, present, key, X, status, Y, X_hat, f_hat, Pcov, y_last,
                    s_last, alarm, detected_at, ring, arrivals, rx_s, rx_y, rx_new, ge)


def received_states(state: SimState, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """What the coordinator has received: states (B, N, 4) and their ages (B, N) [s] (inf:
    nothing received yet).  With the ideal channel these are the measured states, age 0."""
    if state.rx_s.shape[1] == 0:
        age = np.where(state.status > 0, 0.0, np.inf)
        return state.Y.copy(), age
    s = state.rx_s[:, -1]
    age = np.where(s >= 0, (state.k - s) * dt, np.inf)
    return state.rx_y[:, -1].copy(), age


def current_setpoints(params: SimParams, batch: BatchScenario, state: SimState) -> np.ndarray:
    """Nominal r* (B, N, 2) [m] at the state's time, with the coupling that is on now."""
    out = np.zeros(batch.present.shape + (2,))
    v = params.cfg.vehicle
    _current_setpoints(state.k * params.cfg.dt, batch.phases, batch.pred, state.status, v.kp, v.kd, v.kc, out)
    return out


@njit(cache=True)
def _current_setpoints(t, phases, pred, status, kp, kd, kc, out):
    for b in range(status.shape[0]):
        for i in range(status.shape[1]):
            if status[b, i] == DRIVING:
                j = pred[b, i]
                if j >= 0 and status[b, j] != DRIVING:
                    j = -1
                out[b, i, 0] = setpoint_p(phases[b], i, j, t, kp, kd, kc)
