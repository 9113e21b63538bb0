r"""Fault diagnosis of one vehicle from its messages: estimation, then detection.

Every vehicle broadcasts, for each physics step s, the message
:math:`(y_s, u_{s-1})`: its measured state :math:`y_s = X_s + v_s` and the inputs it applied
over the step that led there, :math:`u = (r_p, r_q, u^c, a^d, \ell)` (set-point [m], coupling and
known drag accelerations [m/s^2], and the physical limit :math:`\ell` that bound the step,
:mod:`cavenv.vehicle_limits`).  Vehicle j's fault is estimated from the messages that reach
the diagnoser over the channel (:mod:`cavenv.v2v_channel`; with the ideal channel every
message arrives at once and this is the on-board observer of (13)).  A message older than the
newest one processed is discarded.  After a gap (messages sent at ``s_last + 1 .. s - 1``
missing) the estimator predicts over the gap and updates once:

* **adaptive observer** (:mod:`cavenv.adaptive_observer`): the step from ``s_last`` uses the
  correction :math:`L_d (y_{s_{last}} - \hat x)`, the others predict only
  (:math:`\hat x^- = \Phi \hat x + \Gamma_r r + \Gamma_u(\hat f + u^c + a^d)`, f_hat held), and
  :math:`\hat f \mathrel{+}= \gamma F (y_s - \hat x^-)` once at s;
* **Kalman filter** (:mod:`cavenv.kalman_estimator`): predict over every step of the gap, one
  update with :math:`y_s`.

Both predict a step the message reports at a physical limit as the plant moved it
(:mod:`cavenv.vehicle_limits`), and hold f_hat over it: the fault does not act there.

The inputs of the missing steps come with message s, which repeats the inputs of the last
:data:`~cavenv.v2v_channel.INPUT_HISTORY` steps (or one beacon period, if longer).  A gap
longer than that cannot be predicted over: the estimator then restarts its state at
:math:`y_s`, keeps f_hat (the Kalman filter widens its variance by the random walk over the
gap) and does not update f on that message.  Estimates are saturated at ±f_max.

**Detection.** The vehicle is declared faulty once :math:`|\hat f| > h` has held for ``hold``
seconds of message time, counted from the first message above h (``alarm``: -1 while
below); ``detected_at`` is the (arrival) time of the deciding message.  The
Kalman filter also needs its estimate to have settled, :math:`3\sqrt{P_{ff}} < h` (its first
updates after a vehicle appears carry the prior's uncertainty and swing widely).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .adaptive_observer import ObserverGains, observer_correct, observer_predict
from .estimator_layout import (
    D_F,
    D_GR,
    D_GU,
    D_LIM,
    D_NOISE,
    D_P0,
    D_PHI,
    D_PHIA,
    D_QA,
    D_R,
    E_ALARM,
    E_DETECTED,
    E_FHAT,
    E_SLAST,
    E_XHAT,
    E_YLAST,
    KALMAN_WORK_ROWS,
    N_EST,
    N_SLABS,
    N_U,
    N_WORK,
    U_C,
    U_DRAG,
    U_LIMIT,
    U_RP,
    U_RQ,
    W_KALMAN,
    W_PRED,
    W_TMP,
    W_U,
    W_Y,
    W_Z,
)
from .group_model import DiscreteVehicle
from .kalman_estimator import KalmanGains, kalman_predict, kalman_update
from .v2v_channel import M_U, N_MSG
from .vehicle_limits import LIMIT_FREE, limit_slab

EST_NONE, EST_OBSERVER, EST_KALMAN = 0, 1, 2


def diagnosis_matrices(model: DiscreteVehicle, observer: ObserverGains, kalman: KalmanGains | None = None,
                       noise_L: np.ndarray | None = None, limits: np.ndarray | None = None) -> np.ndarray:
    """Phi, Gamma_r, Gamma_u, F (adaptive observer), Phi_a, Q_a, R, P0 (Kalman filter), the
    process-noise factor and the plant's limits (:func:`cavenv.vehicle_limits.limit_slab`) in one
    array (:mod:`cavenv.estimator_layout`), so that the kernel and :func:`diagnose` take few
    arguments; the Kalman and noise slabs stay 0 without them, the limits infinite."""
    dm = np.zeros((N_SLABS, 5, 5))
    dm[D_LIM] = limit_slab(None) if limits is None else limits
    dm[D_PHI, :4, :4] = model.Phi
    dm[D_GR, :4, :2] = model.Gamma_r
    dm[D_GU, 0, :4] = model.Gamma_u
    dm[D_F, 0, :4] = observer.F
    if kalman is not None:
        dm[D_PHIA] = kalman.Phi_a
        dm[D_QA] = kalman.Q_a
        dm[D_R, 0, :4] = kalman.R
        dm[D_P0] = kalman.P0
    if noise_L is not None:
        dm[D_NOISE, :4, :4] = noise_L
    return dm


def new_estimators(B: int, N: int) -> np.ndarray:
    """The estimator state (B, N, N_EST) before any message: nothing processed, no alarm, no
    fault declared."""
    est = np.zeros((B, N, N_EST))
    est[..., E_SLAST] = est[..., E_ALARM] = -1.0
    est[..., E_DETECTED] = np.inf
    return est


@njit(cache=True)
def diagnosis_workspace():
    """Scratch space of :func:`diagnose` (allocated once per kernel call, not per message)."""
    return np.zeros((N_WORK, 5))


@njit(cache=True, inline="always")
def diagnose(kind, b, j, s, t_arrival, ring, history, dm, dt, lam, gamma, thresh, hold_time, f_max, est, Pcov,
             work):
    """Process message s of vehicle j of scenario b: y = ``work[W_Y, :4]``, u (of step s - 1)
    = ``work[W_U, :4]``.

    ``ring`` (B, N, D, N_MSG) holds the messages sent (:mod:`cavenv.v2v_channel`; unused with
    the ideal channel, where there are no gaps): slot (m + 1) % D of the sender holds the input
    of step m, which message s repeats for the ``history`` steps before it.  ``dm`` holds the
    matrices (:func:`diagnosis_matrices`); ``est`` (B, N, N_EST) and ``Pcov`` (B, N, 5, 5) the
    estimator of every vehicle, updated in place; ``work`` is scratch space
    (:func:`diagnosis_workspace`).  The adaptive observer indexes the arrays directly (no
    views: this runs for every vehicle and step).
    """
    if kind == EST_NONE:
        return
    if est[b, j, E_SLAST] < 0:  # first message: start at the measurement, f_hat = 0
        for c in range(4):
            est[b, j, E_XHAT + c] = work[W_Y, c]
            est[b, j, E_YLAST + c] = work[W_Y, c]
        est[b, j, E_FHAT] = 0.0
        Pcov[b, j] = dm[D_P0]
        est[b, j, E_SLAST] = s
        return
    s0 = int(est[b, j, E_SLAST])
    if s <= s0:
        return
    # the input of step m travels with message m + 1, and message s repeats those of the
    # `history` steps before it: a gap longer than that cannot be bridged
    if s - 1 - s0 > history:
        for c in range(4):  # resynchronise at y_s, keep f_hat; the alarm starts afresh
            est[b, j, E_XHAT + c] = work[W_Y, c]
            est[b, j, E_YLAST + c] = work[W_Y, c]
        if kind == EST_KALMAN:
            f_var = Pcov[b, j, 4, 4] + (s - s0) * dm[D_QA, 4, 4]
            Pcov[b, j] = dm[D_P0]
            Pcov[b, j, 4, 4] = f_var
        est[b, j, E_SLAST] = s
        est[b, j, E_ALARM] = -1.0
        return
    D = ring.shape[2]
    masked = False  # a physical limit hides the fault on a step of the prediction: hold f_hat
    if kind == EST_KALMAN:
        z, tmp = work[W_Z, :], work[W_TMP:W_TMP + 6, :]
        for c in range(4):
            z[c] = est[b, j, E_XHAT + c]
        z[4] = est[b, j, E_FHAT]
    for m in range(s0, s):  # predict over the steps s0 .. s - 1
        if m == s - 1:
            rp, rq, uc, ad = work[W_U, U_RP], work[W_U, U_RQ], work[W_U, U_C], work[W_U, U_DRAG]
            code = int(work[W_U, U_LIMIT])
        else:  # inside a gap: the input repeated by message s
            slot = (m + 1) % D
            rp, rq = ring[b, j, slot, M_U + U_RP], ring[b, j, slot, M_U + U_RQ]
            uc, ad = ring[b, j, slot, M_U + U_C], ring[b, j, slot, M_U + U_DRAG]
            code = int(ring[b, j, slot, M_U + U_LIMIT])
        if kind == EST_OBSERVER:
            masked |= observer_predict(dm, est, b, j, m == s0, lam, rp, rq, uc, ad, code, work)
            if m < s - 1:
                for c in range(4):
                    est[b, j, E_XHAT + c] = work[W_PRED, c]
        else:
            masked |= kalman_predict(dm[D_PHIA], dm[D_QA], dm[D_GR], dm[D_GU, 0], dm, z, Pcov[b, j], rp, rq, uc, ad,
                                     code, tmp)
    if kind == EST_OBSERVER:
        f_new = est[b, j, E_FHAT] if masked else observer_correct(dm, gamma, work, est[b, j, E_FHAT])
        for c in range(4):
            est[b, j, E_XHAT + c] = work[W_PRED, c]
    else:
        kalman_update(z, Pcov[b, j], work[W_Y, :4], dm[D_R, 0], work[W_KALMAN:W_KALMAN + KALMAN_WORK_ROWS], masked)
        f_new = z[4]
        for c in range(4):
            est[b, j, E_XHAT + c] = z[c]
    est[b, j, E_FHAT] = min(max(f_new, -f_max), f_max)
    for c in range(4):
        est[b, j, E_YLAST + c] = work[W_Y, c]
    est[b, j, E_SLAST] = s
    settled = kind != EST_KALMAN or 9.0 * Pcov[b, j, 4, 4] < thresh * thresh
    if abs(est[b, j, E_FHAT]) > thresh and settled:  # exceeding since the first such message
        alarm = est[b, j, E_ALARM]
        alarm = 0.0 if alarm < 0.0 else alarm + (s - s0) * dt
        est[b, j, E_ALARM] = alarm
        if alarm >= hold_time - 1e-9 and not np.isfinite(est[b, j, E_DETECTED]):
            est[b, j, E_DETECTED] = t_arrival
    else:
        est[b, j, E_ALARM] = -1.0


def run_observer(model: DiscreteVehicle, gains: ObserverGains, y: np.ndarray, r: np.ndarray,
                 u_c: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the adaptive observer offline (the kernel's :func:`diagnose`, one vehicle, every
    message received) over measurements ``y`` (T, 4) and set-points ``r`` (T, 2), with coupling
    inputs ``u_c`` (T,) [m/s^2].

    Returns (x_hat (T, 4), f_hat (T,)), where index k is the estimate after measurement k.
    """
    T = y.shape[0]
    u_c = np.zeros(T) if u_c is None else u_c
    dm, est = diagnosis_matrices(model, gains), new_estimators(1, 1)
    Pcov, work, ring = np.zeros((1, 1, 5, 5)), diagnosis_workspace(), np.zeros((1, 1, 1, N_MSG))
    xh, fh = np.zeros((T, 4)), np.zeros(T)
    for k in range(T):
        work[W_Y, :4] = y[k]
        if k > 0:
            work[W_U, :N_U] = (r[k - 1, 0], r[k - 1, 1], u_c[k - 1], 0.0, LIMIT_FREE)
        diagnose(EST_OBSERVER, 0, 0, k, k, ring, 0, dm, 1.0, gains.lam, gains.gamma, np.inf, 1.0, np.inf, est, Pcov,
                 work)
        xh[k], fh[k] = est[0, 0, E_XHAT:E_XHAT + 4], est[0, 0, E_FHAT]
    return xh, fh
