r"""The batched simulator: state arrays shaped (batch, N, ·) and a pure step function.

One physics step of vehicle ``i`` on the road (exact ZOH, :mod:`cavenv.group_model`):

.. math::

    r_i = r^*_i(t_k + dt/2) + \Delta r_i,\qquad
    u^c_i = \rho_{ij} k_c (\dot p_j - \dot p_i),\qquad
    a^{cmd}_i = k_p (r_{p,i} - p_i) - k_d \dot p_i + u^c_i,

    X_i^+ = \Phi X_i + \Gamma_r r_i + \Gamma_u (f_i + u^c_i),

with f_i the fault of (2) (:mod:`cavenv.faults`); r* is sampled at the middle of the step, so
that holding it over the step follows a ramp without lag (sampled at t_k the vehicle would
settle M dt / 2 behind its plan).  Then speeds are kept non-negative
(``p_dot < 0`` -> 0: the brakes hold the car, DESIGN.md note 3).  ``rho_ij = 1`` while the
predecessor ``j`` is on the road.  Vehicles enter at their ``start_step`` (placed at the end
of the step before, so a state at step k already holds every vehicle due by k), leave (status
EXITED) when ``p`` passes the end of the route, and stop for good (status CRASHED) when their
footprint touches another's; a crashed car stays on the road as an obstacle.

Every vehicle on the road runs its adaptive observer (:mod:`cavenv.adaptive_observer`) on its
measured state inside the same step, so f_hat and the detection flags are part of the state.

After each physics step every pair of vehicles on the road is checked: centre distance in the
plane (6) and footprint overlap (:mod:`cavenv.safety`).  Per vehicle and env step the kernel
accumulates the integrals the reward needs, and the battery energy of (23)-(24)
(:class:`~cavenv.config.EnergyConfig`; M v a dt is taken as the exact change of kinetic energy
over the step, the drag and rolling terms at the mean speed).  All of it is compiled with numba; the batch loop
runs in parallel threads for large batches.  Nothing here draws random numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .adaptive_observer import ObserverGains, design_observer, observer_correct
from .config import CAVConfig
from .faults import fault_accel, sensor_offset
from .geometry import C_LTOT, Intersection, route_pose
from .group_model import DiscreteVehicle
from .safety import rectangles_overlap
from .schedule import Scenario, setpoint_p

WAITING, DRIVING, EXITED, CRASHED = 0, 1, 2, 3

# Columns of the per-vehicle accumulator filled by one call of the kernel.
A_SPEED_ERR, A_DR2, A_DELTA_TIME, A_SPEEDING_TIME, A_MIN_DIST, A_CRASHED_NOW, A_EXITED_NOW, \
    A_FAULT, A_RNOM, A_NEAREST, A_ENERGY = range(11)
N_ACC = 11

# Layout of the scalar parameter vector passed to the kernel.
P_DT, P_KP, P_KD, P_KC, P_M, P_TOL, P_DELTA, P_HL, P_HW, P_EDEC, P_RANGE, P_DIAG_ON, P_GAMMA, P_THRESH, \
    P_HOLD, P_FMAX, P_LAMBDA, P_MASS, P_AERO, P_ROLL, P_ETA, P_REGEN = range(22)


@dataclass(frozen=True)
class SimParams:
    """Static, derived parameters of a config: matrices and the scalar vector."""

    cfg: CAVConfig
    inter: Intersection
    model: DiscreteVehicle
    observer: ObserverGains
    scalars: np.ndarray

    @classmethod
    def from_config(cls, cfg: CAVConfig) -> SimParams:
        v, d, e = cfg.vehicle, cfg.diagnosis, cfg.energy
        model = DiscreteVehicle.from_config(v, cfg.dt)
        observer = design_observer(model, d.observer_pole, d.adaptation_rate, cfg.dt)
        scalars = np.array([cfg.dt, v.kp, v.kd, v.kc, cfg.speed_limit, cfg.speed_tolerance,
                            cfg.delta, 0.5 * v.length, 0.5 * v.width, v.emergency_decel,
                            cfg.v2v_range, float(d.estimator == "adaptive_observer"), observer.gamma,
                            d.threshold, d.hold, d.f_max, d.observer_pole, e.mass,
                            0.5 * e.air_density * e.drag_coefficient * e.frontal_area,
                            e.rolling_resistance * e.mass * e.gravity, e.drivetrain_efficiency,
                            e.regeneration_efficiency if e.regeneration else 0.0])
        return cls(cfg, Intersection(cfg.intersection), model, observer, scalars)


@dataclass(frozen=True)
class BatchScenario:
    """Static arrays of a batch of scenarios, shapes (B, N, ...) (see :class:`Scenario`)."""

    present: np.ndarray
    route: np.ndarray
    phases: np.ndarray
    start_step: np.ndarray
    pred: np.ndarray
    fault: np.ndarray

    @classmethod
    def stack(cls, scenarios: list[Scenario]) -> BatchScenario:
        return cls(*(np.ascontiguousarray(np.stack([getattr(s, name) for s in scenarios]))
                     for name in ("present", "route", "phases", "start_step", "pred", "fault")))


@dataclass(frozen=True)
class SimState:
    """Changing state of a batch (physics step ``k`` is shared by the batch).

    ``X`` (B, N, 4) true states; ``status`` (B, N); the on-board diagnosis of each vehicle:
    ``X_hat`` (B, N, 4) and ``f_hat`` (B, N) [m/s^2] of the adaptive observer, ``alarm``
    (B, N) [s] how long |f_hat| has exceeded the threshold, ``detected_at`` (B, N) [s] the
    time the fault was declared (inf: not declared).
    """

    k: int
    X: np.ndarray
    status: np.ndarray
    X_hat: np.ndarray
    f_hat: np.ndarray
    alarm: np.ndarray
    detected_at: np.ndarray

    @classmethod
    def initial(cls, batch: BatchScenario) -> SimState:
        """Step 0, with the vehicles due at t = 0 already on the road."""
        B, N = batch.present.shape
        X, status = np.zeros((B, N, 4)), np.zeros((B, N), dtype=np.int8)
        X_hat = np.zeros((B, N, 4))
        _enter_all(0, batch.present, batch.start_step, batch.phases, X, status, X_hat)
        return cls(0, X, status, X_hat, np.zeros((B, N)), np.zeros((B, N)), np.full((B, N), np.inf))

    @property
    def detected(self) -> np.ndarray:
        """(B, N) bool: the vehicle's fault has been declared."""
        return np.isfinite(self.detected_at)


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
    arrays = (state.X, state.status, state.X_hat, state.f_hat, state.alarm, state.detected_at)
    X, status, X_hat, f_hat, alarm, detected_at = arrays if inplace else (a.copy() for a in arrays)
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
    m, ob = params.model, params.observer
    kernel(n_sub, state.k, params.scalars, m.Phi, m.Gamma_r, m.Gamma_u, ob.F, params.inter.table,
           batch.route, batch.phases, batch.start_step, batch.pred, batch.fault, batch.present,
           np.ascontiguousarray(delta_r, dtype=np.float64), X, status, X_hat, f_hat, alarm, detected_at, acc,
           record, *buffers)
    return SimState(state.k + n_sub, X, status, X_hat, f_hat, alarm, detected_at), acc, rec


_EMPTY_RECORD = (np.zeros((0, 0, 0, 4)), np.zeros((0, 0, 0)), np.zeros((0, 0, 0)),
                 np.zeros((0, 0, 0, 3)), np.zeros((0, 0, 0), dtype=np.int8), np.zeros((0, 0, 0)),
                 np.zeros((0, 0, 0)), np.zeros((0, 0, 0)))


@njit(cache=True)
def _advance_scenario(b, n_sub, k0, par, Phi, Gr, Gu, Fobs, table, route, phases, start_step, pred, fault,
                      present, dr, X, status, X_hat, f_hat, alarm, detected_at, acc, record,
                      rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower):
    """Advance scenario b of the batch by n_sub physics steps (the module docstring), in place."""
    N = X.shape[1]
    dt, kp, kd, kc, M = par[P_DT], par[P_KP], par[P_KD], par[P_KC], par[P_M]
    tol, delta, hl, hw, edec = par[P_TOL], par[P_DELTA], par[P_HL], par[P_HW], par[P_EDEC]
    diag_on, gamma, thresh, hold_time = par[P_DIAG_ON] > 0.0, par[P_GAMMA], par[P_THRESH], par[P_HOLD]
    f_max, lam = par[P_FMAX], par[P_LAMBDA]
    mass, aero, roll, eta, regen = par[P_MASS], par[P_AERO], par[P_ROLL], par[P_ETA], par[P_REGEN]
    acc[b, :, A_MIN_DIST] = np.inf
    v_old = np.zeros(N)
    power = np.zeros(N)
    r_p = np.zeros(N)
    u = np.zeros(N)
    hold = np.zeros(N, dtype=np.bool_)
    moved = np.zeros(N, dtype=np.bool_)
    pose = np.zeros((N, 3))
    ymeas = np.zeros(4)
    x_pred = np.zeros((N, 4))
    base = np.zeros((N, 4))
    nearest = np.zeros(N)
    for m in range(n_sub):
        k = k0 + m
        t = k * dt
        # 1. inputs from the states at t (coupling sampled and held)
        for i in range(N):
            if status[b, i] != DRIVING:
                continue
            j = pred[b, i]
            if j >= 0 and status[b, j] != DRIVING:
                j = -1
            rn = setpoint_p(phases[b], i, j, t + 0.5 * dt, kp, kd, kc)
            r_p[i] = rn + dr[b, i, 0]
            uc = kc * (X[b, j, 2] - X[b, i, 2]) if j >= 0 else 0.0
            a_cmd = kp * (r_p[i] - X[b, i, 0]) - kd * X[b, i, 2] + uc
            f, hold[i] = fault_accel(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2],
                                     fault[b, i, 3], t, a_cmd, X[b, i, 2], kp, edec)
            acc[b, i, A_FAULT] = f
            acc[b, i, A_RNOM] = rn
            rq = dr[b, i, 1]
            for c in range(4):  # the fault-free exact-ZOH step, shared by plant and observer
                base[i, c] = (Phi[c, 0] * X[b, i, 0] + Phi[c, 1] * X[b, i, 1] + Phi[c, 2] * X[b, i, 2]
                              + Phi[c, 3] * X[b, i, 3] + Gr[c, 0] * r_p[i] + Gr[c, 1] * rq + Gu[c] * uc)
            u[i] = f
            if diag_on:
                # observer prediction from the measured y_k = X + off e_1 (adaptive_observer):
                # Phi x_hat + L (y - x_hat) + ... = Phi y - lam (y - x_hat) + Gr r + Gu (f_hat + u_c)
                off = sensor_offset(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], t)
                for c in range(4):
                    y_c = X[b, i, c] + (off if c == 0 else 0.0)
                    x_pred[i, c] = (base[i, c] + Phi[c, 0] * off + Gu[c] * f_hat[b, i]
                                    - lam * (y_c - X_hat[b, i, c]))
        # 2. exact ZOH update
        for i in range(N):
            moved[i] = status[b, i] == DRIVING
            if not moved[i]:
                continue
            x0 = X[b, i, 0]
            v_old[i] = X[b, i, 2]
            if hold[i]:  # a stopped car ("stop" fault) stays where it is
                X[b, i, 2] = 0.0
                X[b, i, 3] = 0.0
            else:
                for c in range(4):
                    X[b, i, c] = base[i, c] + Gu[c] * u[i]
                if X[b, i, 2] < 0.0:
                    X[b, i, 2] = 0.0
                    if X[b, i, 0] < x0:
                        X[b, i, 0] = x0
            if diag_on:  # ... and adapts f_hat on the innovation of y_{k+1}
                off = sensor_offset(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], t + dt)
                for c in range(4):
                    ymeas[c] = X[b, i, c]
                ymeas[0] += off
                f_hat[b, i] = min(max(observer_correct(Fobs, gamma, x_pred[i], ymeas, f_hat[b, i]), -f_max), f_max)
                for c in range(4):
                    X_hat[b, i, c] = x_pred[i, c]
                if abs(f_hat[b, i]) > thresh:
                    alarm[b, i] += dt
                    if alarm[b, i] >= hold_time - 1e-9 and not np.isfinite(detected_at[b, i]):
                        detected_at[b, i] = t + dt
                else:
                    alarm[b, i] = 0.0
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
                # (23)-(24): M v a dt over the step is the change of kinetic energy exactly
                # (a car stopped by a collision this step spends and recovers nothing)
                v_new = X[b, i, 2] if acc[b, i, A_CRASHED_NOW] == 0.0 else v_old[i]
                vm = 0.5 * (v_new + v_old[i])
                work = 0.5 * mass * (v_new * v_new - v_old[i] * v_old[i]) + (aero * vm * vm + roll) * vm * dt
                power[i] = (work / eta if work > 0.0 else work * regen) / dt
                acc[b, i, A_ENERGY] += power[i] * dt
        # 5. vehicles whose time has come enter at the start of their route
        _enter(b, k + 1, present, start_step, phases, X, status, X_hat)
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
def _advance_serial(n_sub, k0, par, Phi, Gr, Gu, Fobs, table, route, phases, start_step, pred, fault,
                    present, dr, X, status, X_hat, f_hat, alarm, detected_at, acc, record,
                    rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower):
    for b in range(X.shape[0]):
        _advance_scenario(b, n_sub, k0, par, Phi, Gr, Gu, Fobs, table, route, phases, start_step, pred, fault,
                          present, dr, X, status, X_hat, f_hat, alarm, detected_at, acc, record,
                          rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower)


# A separate function, not the same one compiled twice: numba's cache keys entries by function,
# and two dispatchers of one function would load each other's (serial / parallel) machine code.
@njit(cache=True, parallel=True)
def _advance_parallel(n_sub, k0, par, Phi, Gr, Gu, Fobs, table, route, phases, start_step, pred, fault,
                      present, dr, X, status, X_hat, f_hat, alarm, detected_at, acc, record,
                      rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower):
    for b in prange(X.shape[0]):
        _advance_scenario(b, n_sub, k0, par, Phi, Gr, Gu, Fobs, table, route, phases, start_step, pred, fault,
                          present, dr, X, status, X_hat, f_hat, alarm, detected_at, acc, record,
                          rX, rf, rr, rpose, rstatus, rnear, rfhat, rpower)


@njit(cache=True)
def _enter(b, k, present, start_step, phases, X, status, X_hat):
    """Vehicles of scenario b due by step k enter at (s_0, 0, v_0, 0); their observer starts there."""
    for i in range(X.shape[1]):
        if status[b, i] == WAITING and present[b, i] and k >= start_step[b, i]:
            status[b, i] = DRIVING
            X[b, i, 0] = phases[b, i, 0, 1]
            X[b, i, 1] = 0.0
            X[b, i, 2] = phases[b, i, 0, 2]
            X[b, i, 3] = 0.0
            for c in range(4):
                X_hat[b, i, c] = X[b, i, c]


@njit(cache=True)
def _enter_all(k, present, start_step, phases, X, status, X_hat):
    for b in range(X.shape[0]):
        _enter(b, k, present, start_step, phases, X, status, X_hat)


def measured_states(batch: BatchScenario, state: SimState, dt: float) -> np.ndarray:
    """States (B, N, 4) as the vehicles measure and broadcast them (a ``sensor_bias`` offsets p)."""
    X = state.X.copy()
    _offset_measured(X, batch.fault, state.k * dt)
    return X


@njit(cache=True)
def _offset_measured(X, fault, t):
    for b in range(X.shape[0]):
        for i in range(X.shape[1]):
            X[b, i, 0] += sensor_offset(fault[b, i, 0], fault[b, i, 1], fault[b, i, 2], t)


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
