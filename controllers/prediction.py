r"""Closed-form prediction of the CAV group over a window, for the FTC optimiser.

Over the window :math:`[t_0, t_0 + S h]` sampled every h = ``decision_dt`` (n = h / dt physics
steps per sample) the plant's own group model (4), the exact ZOH at dt of
:func:`cavenv.group_model.group_discrete` with the coupling sampled every physics step, gives

.. math::

    x_{k+1} = A_d x_k + B_d \big(r^*(t_k + \tfrac12 dt) + S\,\Delta r_{k}\big) + E_d \hat f,

stepped at every physics step k (so that :math:`x_{s+1} = A_d^n x_s + \sum_{m<n} A_d^{n-1-m}
B_d\, r_{s,m} + \dots` per sample), so that :math:`x_s = x^{nom}_s + G_s z`, with
:math:`\Delta r` piecewise constant over K equal sub-intervals (the paper's zero-order-hold
approximation of (12), Sec. V.C; they cover ``horizon`` rounded down to a multiple of K samples,
and an optional ``tail`` after it holds the last one), S placing the longitudinal increments of
the tuned vehicles into :math:`r`, and :math:`z` the stacked increments (K blocks of n_tuned;
the first may be shorter, ``elapsed`` samples of it having passed: the block grid of a plan
under way, so that the plan continued is a z).  r* enters at every physics mid-step, as in the
simulator (its planned acceleration switches fall between samples), so without noise, drag,
channel effects and the plant's limits this is the plant exactly: over 10 s windows within 0.3
mm and 0.3 mm/s (tested; sampling r* once per 0.1 s sample was 5 cm and 0.1 m/s off after 2 s).
``x_nom`` and the sensitivity ``G`` (S+1, n, 4, K n_tuned) are computed by one recursion each
over the physics steps (:func:`_window_kernel`, per vehicle: the group matrices are block
diagonal plus the one-way coupling to the predecessor, so a step costs O(n) and the sensitivity
O(n_aff K n_tuned)): no per-candidate simulation inside the optimiser.  The fault estimates are
held constant over the window.  The coupling graph changes inside the window as the plant's
does: a follower's coupling (and its feedforward in r*) switches off at the first sample where
its predecessor is predicted past the end of its route (it has left), so the model of sample s
is that of the couplings on at s.  ``on_road`` marks the samples at which a vehicle may still be
on its route under some plan within the bounds (its lowest reachable position has not passed the
route's end); after that its rows mean nothing (the plant has removed it).  The coupling
switches use the nominal prediction.

**Which vehicles.**  ``active`` selects the vehicles predicted, ``tuned`` those whose
increments are unknowns.  A predicted vehicle whose coupled predecessor is not predicted is
taken as uncoupled and without the coupling's feedforward, i.e. as if its predecessor drove
exactly its reserved profile (the feedforward cancels the planned coupling term,
:func:`cavenv.schedule.setpoint_p`); the FTC predicts every predecessor of a predicted
vehicle, so this only happens when the predecessor is off the road.  Only the *affected*
vehicles, the tuned ones and their coupled followers (transitively, within the predicted set),
have non-zero rows of G: the coupling is one-way (a follower reacts to its predecessor), so
nothing else moves with z.  Vehicles being released (``release``, not tuned) get the known
increments :math:`\Delta r_{p,j}(t_0 + s h) = \mathrm{sgn}(d_j)\max(|d_j| - \rho\, s h, 0)`
[m] of the FTC's stand-down ramp at rate :math:`\rho` = ``release_rate`` [m/s] in their set-points.

**Vehicles that enter inside the window.**  A predicted vehicle whose reserved start lies after t0
(it waits off the map) enters as the plant lets it (:mod:`cavenv.simulator`): at its start step,
at its entry state :math:`(s_0, 0, v_0, 0)` of the reservation, and from then on it is stepped as
any other; until then it stands off the road (``on_road`` False, its rows of G and commands 0) and
no coupling to it is on.  It is never tuned (a set-point change reaches it only through the
coupling once it follows a tuned car).  The plant lets it in only if the entry is clear, so the
prediction is the plant's while no plan holds a car on the entry (a prediction that puts it onto a
car is a contact that plan would cause).  Without them a plan that held a car back near its entry
did not see the follower reserved to enter behind it at the approach speed
(``sample_draw(20261224, 567)`` of the safety sweep).

**Multiplicative faults.**  A faulty car given a ``loss`` m (identified by
:mod:`cavftc.controllers.effectiveness`) is predicted with the fault
:math:`f = \hat f - m\, a^{cmd}`, :math:`a^{cmd} = k_p (r_p - p) - k_d \dot p + u^c` its loop's
command at the start of each physics step, held over the step as the plant holds it
(:func:`cavenv.faults.fault_accel`); ``f_hat`` is then the additive rest.  The loop stays linear in
the states, so x and G keep their form: the car's input gains the term :math:`-m\, a^{cmd}` and its
sensitivity :math:`-m\, \partial a^{cmd} / \partial z`.  Exact against the plant with that fault,
linear and limited (tested).  (Held constant, the estimate of a car that has lost 90 % of its
actuator is +14 m/s^2 while it brakes and -17 m/s^2 while it accelerates: predicted with the first,
the car ran ahead of its plan, and the FTC moved the car behind it into the space it then failed to
clear.)

**A standing faulty car** (declared faulty, speed at most ``STANDING`` at t0) is predicted to stay
where it stands, in both predictions below: the observer learns nothing about a car the speed floor
holds, so its estimate is only what it had converged to when the car stopped, and with it held the
loop would drive the car off as soon as :math:`k_p (r^*_p - p)` beat :math:`|\hat f|` (a ``stop``
fault grows to hold it: at 14.5 s of ``sample_draw(4242, 719)`` of the safety sweep the prediction had
the stopped car drive off at 1.5 m/s within 0.5 s; it stood until the end).

**The plant's limits** (:mod:`cavenv.vehicle_limits`).  The plant applies
:math:`\mathrm{sat}_{[-b_{max}, a_{max}]}(a)` of the command
:math:`a = k_p (r_p - p) - k_d \dot p + u^c + \hat f` (with :math:`u^c = k_c(\dot p_{pred} - \dot p)`
while coupled) and its governor keeps :math:`\dot p \le M`; both are nonlinear, and the
prediction above is the linear loop.  It is kept linear (the optimiser's problem stays a
least squares in z), and the commands are predicted with it: ``a_nom`` (S n, n_aff) and
``Ga`` (S n, n_aff, K n_tuned) give the command of every affected vehicle at every physics
step, :math:`a = a^{nom} + G_a z`, evaluated, like the plant's limiter, at the start of the
step.  While every command is inside :math:`[-b_{max}, a_{max}]`, the speed inside
:math:`[0, M]` (the floor and the governor do not act) the limited plant *is* the linear one,
so on a plan that keeps those rows (the FTC's constraint rows,
:mod:`cavftc.controllers.collaborative_ftc`) this prediction is the plant's, limits included.
Vehicles whose rows z cannot change are not limited by the FTC's plans; their prediction is
the linear one.

**The limited plant, for checking plans** (:meth:`WindowPrediction.limited_states`).  When no
plan keeps every row (a fault has eaten into a gap, or the plan in force already needs more
than the actuators give), the linear prediction of a plan is no longer the plant's: a car asked
for more than a_max lags it, and the error grows over the window.  So the FTC's supervisor judges
the few candidate plans it chooses between on the plant's own nonlinear step, simulated with
the same inputs: at every physics step the command
:math:`a = k_p (r_p - p) - k_d \dot p + u^c + \hat f` at its start; inside
:math:`[-b_{max}, a_{max}]` the exact ZOH step of the linear loop, outside it the exact step at
constant acceleration at the bound (:func:`cavenv.vehicle_limits.constant_accel`); then the
governor at M + tolerance (:func:`cavenv.vehicle_limits.govern`), the speed floor, and the brake
hold of a standing car (:data:`cavenv.vehicle_limits.HOLD_RELEASE`), as :mod:`cavenv.simulator`
steps the plant (without noise and drag).  On a plan that keeps the rows it equals the linear
prediction (tested).  The coupling switches are the nominal prediction's, as above.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from cavenv.config import CAVConfig, IntersectionConfig
from cavenv.geometry import C_LTOT, Intersection
from cavenv.group_model import DiscreteVehicle
from cavenv.schedule import plan_setpoints
from cavenv.vehicle_limits import HOLD_RELEASE, constant_accel, govern, saturate

# [m/s] a received speed at most this is a standing car's (sensor noise of 1 cm/s included)
STANDING = 0.1


@dataclass(frozen=True)
class WindowPrediction:
    """Prediction of the active vehicles ``idx`` over the window (see module docstring)."""

    idx: np.ndarray      # (n,) global indices of the vehicles predicted
    tuned: np.ndarray    # (m,) positions in ``idx`` of the vehicles whose set-points are tuned
    t: np.ndarray        # (S+1,) sample times [s]
    x_nom: np.ndarray    # (S+1, n, 4) prediction with Delta r = 0 (the releases included)
    G: np.ndarray        # (S+1, n, 4, K*m) sensitivity of x to z
    block: np.ndarray    # (S+1,) sub-interval index of each sample (the one starting there)
    K: int
    block_dt: float      # length of one sub-interval [s]
    per: int             # samples per sub-interval
    on_road: np.ndarray  # (S+1, n) bool: has entered and may still be on its route at the sample (predict_window)
    affected: np.ndarray  # (n_aff,) positions in ``idx`` of the vehicles z moves (tuned and their followers)
    a_nom: np.ndarray    # (S*n_sub, n_aff) their commands a [m/s^2] at every physics step for z = 0
    Ga: np.ndarray       # (S*n_sub, n_aff, K*m) sensitivity of the commands to z [1/s^2]
    a_on_road: np.ndarray  # (S*n_sub, n_aff) bool: on_road at the sample of the physics step
    plant: tuple = field(repr=False, compare=False, default=())  # the inputs of limited_states

    def states(self, z: np.ndarray) -> np.ndarray:
        """Predicted states (S+1, n, 4) for stacked increments z (K*m,)."""
        return self.x_nom + self.G @ z

    def accel(self, z: np.ndarray) -> np.ndarray:
        """Predicted commands a (S*n_sub, n_aff) [m/s^2] of the affected vehicles (before the
        plant's limiter) for stacked increments z."""
        return self.a_nom + self.Ga @ z

    def limited_states(self, z: np.ndarray) -> np.ndarray:
        """States (S+1, n, 4) for stacked increments z (K*m,) on the limited plant (module
        docstring): the same inputs, stepped through the actuator limits, the governor, the speed
        floor and the brake hold."""
        Z = np.reshape(z, (self.K, len(self.tuned)))
        return self.limited_states_of(Z[self.block[:-1]])

    def limited_states_of(self, dr: np.ndarray) -> np.ndarray:
        """:meth:`limited_states` for increments of the tuned vehicles given per sample, ``dr``
        (S, m) [m] (held over each sample, as the FTC applies them), e.g. a stand-down ramp."""
        return _limited_kernel(*self.plant, np.ascontiguousarray(dr, dtype=np.float64))


def reserved_after(start: np.ndarray, t0: float, dt: float) -> np.ndarray:
    """Which vehicles, of reserved start times ``start`` [s] (their profiles' first rows; inf: absent), are
    reserved to start after ``t0`` [s]: not on the road yet, they enter at their start step (by more than
    half a physics step ``dt`` [s] after t0, so a start on t0's own step is not later)."""
    return np.isfinite(start) & (start > t0 + 0.5 * dt)


def predict_window(cfg: CAVConfig, t0: float, X: np.ndarray, active: np.ndarray, pred: np.ndarray,
                   plan: np.ndarray, f_hat: np.ndarray, faulty: np.ndarray, horizon: float, K: int,
                   present: np.ndarray | None = None, *, route: np.ndarray, tail: float = 0.0,
                   tuned: np.ndarray | None = None, release: np.ndarray | None = None,
                   release_rate: float = 0.0, bound: float | None = None,
                   loss: np.ndarray | None = None, elapsed: int = 0) -> WindowPrediction:
    """Predict the ``active`` vehicles over ``horizon`` [s] from states X (N, 4) at t0 [s]; those
    reserved to start after t0 from their entry (module docstring; their rows of X are not read).

    :param route: (N,) route of each vehicle: a coupling ends when the predecessor leaves its
        route (module docstring).
    :param tail: predict this much longer [s], with the last block's increments held.
    :param faulty: (N,) bool, vehicles whose estimate f_hat enters as a fault and whose
        set-points are not tuned (17b).
    :param tuned: (N,) bool, the vehicles whose increments are the unknowns z (only the
        predicted, healthy ones count); None: every predicted healthy vehicle.
    :param release: (N,) [m] increments now of predicted, untuned vehicles that ramp to 0 at
        ``release_rate`` [m/s] (module docstring); None: none.
    :param bound: [m] the bound on |z| the plans keep (``on_road``); None: ``max_delta_r``.
    :param loss: (N,) the share of its command a ``faulty`` vehicle's actuator is predicted to lose
        (module docstring, "Multiplicative faults"); its ``f_hat`` is then the additive rest.  None: 0.
    :param elapsed: samples of the first sub-interval that lie before t0 (0 <= elapsed < its
        samples): blocks keep the grid of a plan made ``elapsed`` samples (plus whole blocks) ago.
    """
    h = cfg.decision_dt
    S, per = window_grid(h, horizon, K, tail)
    if not 0 <= elapsed < per:
        raise ValueError(f"elapsed: {elapsed} is not in [0, {per}) (samples of one sub-interval)")
    idx = np.flatnonzero(active)
    n = len(idx)
    local = np.full(len(active), -1, dtype=np.int64)
    local[idx] = np.arange(n)
    pred_local = np.where(pred[idx] >= 0, local[np.maximum(pred[idx], 0)], -1)
    # a vehicle reserved to start after t0 enters at its start step, at its entry state (module docstring)
    start = plan[idx, 0, 0]
    later = reserved_after(start, t0, cfg.dt)
    enter_row = np.zeros(n, dtype=np.int64)
    enter_row[later] = np.round(start[later] / cfg.dt).astype(np.int64) - int(round(t0 / cfg.dt))
    X0 = np.array(X[idx], dtype=np.float64)
    X0[later] = 0.0
    X0[later, 0], X0[later, 2] = plan[idx[later], 0, 1], plan[idx[later], 0, 2]
    want = active & ~faulty if tuned is None else (tuned & active & ~faulty)
    want[idx[later]] = False
    tuned_pos = np.flatnonzero(want[idx])
    t = t0 + h * np.arange(S + 1)
    # r* at the middle of every physics step, as the simulator does (no ramp lag), with the
    # coupling feedforward while the coupling is on (the predecessor is driving), else without
    pred_now = np.where((pred >= 0) & active[np.maximum(pred, 0)], pred, -1)
    who = active if present is None else present
    n_sub = cfg.substeps
    t_fine = (t[:-1, None] + cfg.dt * (np.arange(n_sub) + 0.5)).ravel()  # the plant's mid-steps
    rs_on = plan_setpoints(cfg, plan, pred_now, who, t_fine)[:, idx].reshape(S, n_sub, n, 2)
    rs_off = plan_setpoints(cfg, plan, np.full_like(pred_now, -1), who, t_fine)[:, idx].reshape(S, n_sub, n, 2)
    dr_known = np.zeros((S, n))
    if release is not None and release_rate > 0:
        d = np.where(want[idx] | faulty[idx], 0.0, release[idx])
        dr_known = np.sign(d)[None] * np.maximum(np.abs(d)[None] - release_rate * h * np.arange(S)[:, None], 0.0)
    length = route_lengths(cfg.intersection)[route[idx]]
    f_in = np.where(faulty[idx], f_hat[idx], 0.0)
    loss_in = np.zeros(n) if loss is None else np.where(faulty[idx], loss[idx], 0.0)
    # a declared faulty car that stands is predicted to stay there (module docstring)
    held = faulty[idx] & (X[idx, 2] <= STANDING)
    # affected: the tuned vehicles and, transitively, their coupled followers among the predicted
    aff = np.zeros(n, dtype=bool)
    aff[tuned_pos] = True
    aff = with_followers(aff, pred_local, np.ones(n, dtype=bool))
    affected = np.flatnonzero(aff)
    aff_pos = np.full(n, -1, dtype=np.int64)
    aff_pos[affected] = np.arange(len(affected))
    block = np.minimum((np.arange(S + 1) + elapsed) // per, K - 1)  # the last block goes on over the tail
    d = DiscreteVehicle.from_config(cfg.vehicle, cfg.dt)
    v = cfg.vehicle
    x, G, a_nom, Ga = _window_kernel(X0, pred_local, length, np.ascontiguousarray(rs_on),
                                     np.ascontiguousarray(rs_off), f_in, dr_known, d.Phi, d.Gamma_r, d.Gamma_u,
                                     v.kp, v.kd, v.kc, tuned_pos.astype(np.int64), block.astype(np.int64), K,
                                     aff_pos, len(affected), held, loss_in, enter_row)
    # on the road while a plan may still hold it there: it has entered, and the lowest position any
    # increments within +-bound give (positions grow with every increment) has not passed the route's end
    lowest = x[:, :, 0] - (cfg.max_delta_r if bound is None else bound) * np.abs(G[:, :, 0, :]).sum(axis=-1)
    on_road = (lowest < length) & (n_sub * np.arange(S + 1)[:, None] >= enter_row[None])
    a_on = np.repeat(on_road[:-1][:, affected], n_sub, axis=0)
    if v.limits:
        a_max, b_max, v_gov = v.max_accel, v.max_brake, cfg.speed_limit + cfg.speed_tolerance
    else:
        a_max = b_max = v_gov = np.inf
    plant = (X0, pred_local, length, x[:, :, 0].copy(),
             np.ascontiguousarray(rs_on), np.ascontiguousarray(rs_off), f_in, dr_known, d.Phi, d.Gamma_r,
             d.Gamma_u, v.kp, v.kd, v.kc, tuned_pos.astype(np.int64), cfg.dt, float(a_max), float(b_max),
             float(v_gov), bool(v.limits), held, loss_in, enter_row)
    return WindowPrediction(idx, tuned_pos, t, x, G, block, K, per * h, per, on_road, affected, a_nom, Ga, a_on,
                            plant)


def window_grid(h: float, horizon: float, K: int, tail: float = 0.0) -> tuple[int, int]:
    """(S, per): the samples of the window + tail and the samples of one of its K sub-intervals,
    for samples every h [s]: ``horizon`` [s] rounded down to a multiple of K samples (at least K),
    then ``tail`` [s]."""
    S = max(K, int(round(horizon / h)))
    S -= S % K
    return S + int(round(tail / h)), S // K


@njit(cache=True, inline="always")
def _zoh_step(Phi, Gr, Gu, cur, nxt, i, rp, rq, u):
    """The exact ZOH step of vehicle i of the linear loop, into ``nxt[i]``:
    x+ = Phi x + Gamma_r (r_p, r_q) + Gamma_u u, u the coupling and fault [m/s^2]."""
    for c in range(4):
        acc = Gr[c, 0] * rp + Gr[c, 1] * rq + Gu[c] * u
        for e in range(4):
            acc += Phi[c, e] * cur[i, e]
        nxt[i, c] = acc


@njit(cache=True)
def _window_kernel(x0, pred_local, length, rs_on, rs_off, f_in, dr_known, Phi, Gr, Gu, kp, kd, kc, tuned, block,
                   K, aff_pos, n_aff, held, loss, enter_row):
    """x_nom (S+1, n, 4), G (S+1, n, 4, K m), and the commands a_nom (S n_sub, n_aff), Ga
    (S n_sub, n_aff, K m) of the affected vehicles, stepping the group model (module
    docstring) physics step by physics step.  Column k m + j of z is a unit longitudinal
    increment of tuned vehicle ``tuned[j]`` over block k.  The ``held`` vehicles stand where they
    are (their rows of G and their commands are 0), and so does a vehicle until its ``enter_row``
    (the physics step from t0 at which it enters).  A vehicle with ``loss[i]`` > 0 loses that share of
    its command, held over each physics step as the plant does (:func:`cavenv.faults.fault_accel`)."""
    S, n_sub, n, _ = rs_on.shape
    m = tuned.shape[0]
    nz = K * m
    x = np.zeros((S + 1, n, 4))
    G = np.zeros((S + 1, n, 4, nz))
    a_nom = np.zeros((S * n_sub, n_aff))
    Ga = np.zeros((S * n_sub, n_aff, nz))
    col_of = np.full(n, -1, dtype=np.int64)  # tuned position -> j
    for j in range(m):
        col_of[tuned[j]] = j
    cur = x0.copy()
    nxt = np.empty_like(cur)
    dcur = np.zeros((n, 4, nz))
    dnxt = np.zeros((n, 4, nz))
    cp = np.empty(n, dtype=np.int64)
    x[0] = cur
    for s in range(S):
        for i in range(n):  # the nominal prediction decides the coupling switches
            j = pred_local[i]
            cp[i] = j if j >= 0 and x[s, j, 0] < length[j] and s * n_sub >= enter_row[j] else -1
        k_blk = block[s]
        for sub in range(n_sub):
            row = s * n_sub + sub
            for i in range(n):
                if held[i] or row < enter_row[i]:  # standing, or waiting at its entry state
                    nxt[i, 0], nxt[i, 1] = cur[i, 0], cur[i, 1]
                    nxt[i, 2], nxt[i, 3] = (0.0, 0.0) if held[i] else (cur[i, 2], cur[i, 3])
                    dnxt[i] = 0.0
                    continue
                j = cp[i]
                rp = (rs_on[s, sub, i, 0] if j >= 0 else rs_off[s, sub, i, 0]) + dr_known[s, i]
                rq = rs_on[s, sub, i, 1] if j >= 0 else rs_off[s, sub, i, 1]
                u = f_in[i]
                uc = kc * (cur[j, 2] - cur[i, 2]) if j >= 0 else 0.0
                u += uc
                if loss[i] != 0.0:
                    u -= loss[i] * (kp * (rp - cur[i, 0]) - kd * cur[i, 2] + uc)
                _zoh_step(Phi, Gr, Gu, cur, nxt, i, rp, rq, u)
                ai = aff_pos[i]
                if ai >= 0:
                    a_nom[row, ai] = kp * (rp - cur[i, 0]) - kd * cur[i, 2] + u
                    jt = col_of[i]
                    for col in range(nz):
                        du = 0.0
                        if j >= 0:
                            du = kc * (dcur[j, 2, col] - dcur[i, 2, col])
                        dr = 1.0 if (jt >= 0 and col == k_blk * m + jt) else 0.0
                        if loss[i] != 0.0:
                            du -= loss[i] * (kp * (dr - dcur[i, 0, col]) - kd * dcur[i, 2, col] + du)
                        for c in range(4):
                            acc = Gr[c, 0] * dr + Gu[c] * du
                            for e in range(4):
                                acc += Phi[c, e] * dcur[i, e, col]
                            dnxt[i, c, col] = acc
                        Ga[row, ai, col] = kp * (dr - dcur[i, 0, col]) - kd * dcur[i, 2, col] + du
            cur, nxt = nxt, cur
            dcur, dnxt = dnxt, dcur
        x[s + 1] = cur
        G[s + 1] = dcur
    return x, G, a_nom, Ga


@njit(cache=True)
def _limited_kernel(x0, pred_local, length, p_nom, rs_on, rs_off, f_in, dr_known, Phi, Gr, Gu, kp, kd, kc, tuned,
                    dt, a_max, b_max, v_gov, hold_on, held, loss, enter_row, dr_tuned):
    """States (S+1, n, 4) of the limited plant (module docstring) under the increments
    ``dr_tuned`` (S, m) [m] of the tuned vehicles: the inputs of :func:`_window_kernel`, with the
    coupling switches of the nominal positions ``p_nom`` (S+1, n); the ``held`` vehicles, and the
    others until their ``enter_row``, stand where they are; ``loss`` as in :func:`_window_kernel`."""
    S, n_sub, n, _ = rs_on.shape
    m = tuned.shape[0]
    col_of = np.full(n, -1, dtype=np.int64)
    for j in range(m):
        col_of[tuned[j]] = j
    x = np.zeros((S + 1, n, 4))
    cur = x0.copy()
    nxt = np.empty_like(cur)
    cp = np.empty(n, dtype=np.int64)
    x[0] = cur
    for s in range(S):
        for i in range(n):
            j = pred_local[i]
            cp[i] = j if j >= 0 and p_nom[s, j] < length[j] and s * n_sub >= enter_row[j] else -1
        for sub in range(n_sub):
            for i in range(n):
                if held[i] or s * n_sub + sub < enter_row[i]:
                    nxt[i, 0], nxt[i, 1] = cur[i, 0], cur[i, 1]
                    nxt[i, 2], nxt[i, 3] = (0.0, 0.0) if held[i] else (cur[i, 2], cur[i, 3])
                    continue
                j = cp[i]
                rp = (rs_on[s, sub, i, 0] if j >= 0 else rs_off[s, sub, i, 0]) + dr_known[s, i]
                if col_of[i] >= 0:
                    rp += dr_tuned[s, col_of[i]]
                rq = rs_on[s, sub, i, 1] if j >= 0 else rs_off[s, sub, i, 1]
                u = f_in[i]
                uc = kc * (cur[j, 2] - cur[i, 2]) if j >= 0 else 0.0
                u += uc
                if loss[i] != 0.0:
                    u -= loss[i] * (kp * (rp - cur[i, 0]) - kd * cur[i, 2] + uc)
                _zoh_step(Phi, Gr, Gu, cur, nxt, i, rp, rq, u)
                p0, v0 = cur[i, 0], cur[i, 2]
                a = kp * (rp - p0) - kd * v0 + u
                if hold_on and v0 <= 0.0 and min(a, a_max) <= HOLD_RELEASE:  # standing on its brakes
                    nxt[i, 0], nxt[i, 2] = p0, 0.0
                    continue
                if a > a_max:
                    nxt[i, 0], nxt[i, 2] = constant_accel(p0, v0, a_max, dt)
                elif a < -b_max:
                    nxt[i, 0], nxt[i, 2] = constant_accel(p0, v0, -b_max, dt)
                p1, v1, _ = govern(nxt[i, 0], nxt[i, 2], p0, v0, v_gov, dt)
                nxt[i, 0], nxt[i, 2] = p1, v1
                if nxt[i, 2] < 0.0:  # the speed floor
                    nxt[i, 2] = 0.0
                    if nxt[i, 0] < p0:
                        nxt[i, 0] = p0
            cur, nxt = nxt, cur
        x[s + 1] = cur
    return x


@functools.lru_cache(maxsize=16)
def route_lengths(intersection: IntersectionConfig) -> np.ndarray:
    """(R,) total length [m] of every route (approach, box, exit): past it a vehicle has left."""
    out = Intersection(intersection).table[:, C_LTOT].copy()
    out.setflags(write=False)
    return out


def advanced_by_age(cfg: CAVConfig, X: np.ndarray, age: np.ndarray | None, r_p: np.ndarray,
                    f_hat: np.ndarray) -> np.ndarray:
    r"""The received states X (N, 4) [m, m, m/s, m/s], each sent ``age`` [s] ago, carried forward to
    now: at the loop's command at sending, :math:`a = k_p (r_p - p) - k_d \dot p + \hat f` [m/s^2]
    (``r_p`` [m] the set-point applied now, the coupling term left out), limited to
    :math:`[-b_{max}, a_{max}]` and held over the age (constant acceleration, exactly; a car that
    brakes to a standstill stays there, the governor caps the speed at M + tolerance, both as
    the plant does), and the lateral state at its speed.  Rows with no age, age 0, nothing
    received (inf) or a standing car (p_dot <= ``STANDING``) are returned as they are.  On a
    lossy channel the newest message of a car can be 0.1-0.3 s old, 1-4 m behind where it is at
    M: predicted from the stale state, a plan put a tuned car into a crossing one
    (``sample_draw(20261218, 280)`` of the safety sweep)."""
    if age is None:
        return X
    # a standing car is left where it stands: its brakes hold it unless the drive asks for more than
    # HOLD_RELEASE, and a declared faulty one's estimate says nothing about it (the observer learns nothing
    # from a car the speed floor holds), so its drive would be taken to lift it while the fault holds it
    # (standing: slower than STANDING, which the sensor noise of a standing car's speed stays below)
    tau = np.where(np.isfinite(age) & (X[:, 2] > STANDING), np.maximum(age, 0.0), 0.0)
    if not np.any(tau > 0.0):
        return X
    v = cfg.vehicle
    a = v.kp * (r_p - X[:, 0]) - v.kd * X[:, 2] + f_hat
    out = X.copy()
    out[:, 1] = X[:, 1] + X[:, 3] * tau
    _carried(out, a, tau, v.max_accel, v.max_brake, cfg.speed_limit + cfg.speed_tolerance, v.limits)
    return out


@njit(cache=True)
def _carried(X, a, tau, a_max, b_max, v_max, limits):
    """Rows of X (in place) ``tau`` [s] on at the command ``a`` [m/s^2], through the limits
    (:mod:`cavenv.vehicle_limits`) if ``limits``: saturated, constant acceleration to a
    standstill, the governor."""
    for i in range(X.shape[0]):
        if tau[i] > 0.0:
            p0, v0 = X[i, 0], X[i, 2]
            ai = saturate(a[i], a_max, b_max)[0] if limits else a[i]
            p, v = constant_accel(p0, v0, ai, tau[i])
            if limits:
                p, v, _ = govern(p, v, p0, v0, v_max, tau[i])
            X[i, 0], X[i, 2] = p, v


def with_predecessors(mask: np.ndarray, pred: np.ndarray, active: np.ndarray) -> np.ndarray:
    """``mask`` (N,) bool with the coupled predecessors (``pred``, -1: none) of its vehicles,
    transitively, among the ``active`` ones: a follower's prediction needs its predecessor's."""
    out = mask & active
    while True:
        j = pred[out]
        j = j[j >= 0]
        j = j[active[j] & ~out[j]]
        if len(j) == 0:
            return out
        out[j] = True


def with_followers(mask: np.ndarray, pred: np.ndarray, active: np.ndarray) -> np.ndarray:
    """``mask`` (N,) bool with the ``active`` vehicles coupled to one of its vehicles as followers
    (``pred``, -1: none), transitively: a predecessor's change reaches them through the coupling."""
    out = mask & active
    while True:
        j = np.flatnonzero(active & ~out & (pred >= 0) & out[np.maximum(pred, 0)])
        if len(j) == 0:
            return out
        out[j] = True
