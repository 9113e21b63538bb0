r"""Fault diagnosis of one vehicle from its messages: estimation, then detection.

Every vehicle broadcasts, for each physics step s, the message
:math:`(y_s, u_{s-1})`: its measured state :math:`y_s = X_s + v_s` and the inputs it applied
over the step that led there, :math:`u = (r_p, r_q, u^c, a^d)` (set-point [m], coupling and
known drag accelerations [m/s^2]).  Vehicle j's fault is estimated from the messages that reach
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

The inputs of the missing steps come with message s, which repeats the inputs of the last
:data:`~cavenv.v2v_channel.INPUT_HISTORY` steps; over a longer gap the oldest of them is held.
Estimates are saturated at ±f_max.

**Detection.** The vehicle is declared faulty once :math:`|\hat f| > h` has held for ``hold``
seconds of message time; ``detected_at`` is the (arrival) time of the deciding message.  The
Kalman filter also needs its estimate to have settled, :math:`3\sqrt{P_{ff}} < h` (its first
updates after a vehicle appears carry the prior's uncertainty and swing widely).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .adaptive_observer import observer_correct, observer_predict
from .kalman_estimator import KALMAN_WORK_ROWS, kalman_predict, kalman_update
from .v2v_channel import M_STEP, M_U

EST_NONE, EST_OBSERVER, EST_KALMAN = 0, 1, 2

# columns of an input record u
U_RP, U_RQ, U_C, U_DRAG = range(4)


@njit(cache=True)
def diagnosis_workspace():
    """Scratch space of :func:`diagnose` (allocated once per kernel call, not per message)."""
    return np.zeros((8 + KALMAN_WORK_ROWS, 5))


@njit(cache=True)
def diagnose(kind, b, j, s, t_arrival, y, u, hist, Phi, Gr, Gu, L, F, gamma, Phi_a, Q_a, R, P0,
             dt, thresh, hold_time, f_max, X_hat, f_hat, Pcov, y_last, s_last, alarm, detected_at, work):
    """Process message s (``y`` (4,), ``u`` (4,) of step s - 1) of vehicle j of scenario b.

    ``hist`` (D, N_MSG) is the sender's ring of messages (:mod:`cavenv.v2v_channel`; an empty
    array with the ideal channel, where there are no gaps): slot (m + 1) % D holds the input
    of step m if its step stamp says so.  The arrays
    X_hat (B, N, 4), f_hat, Pcov (B, N, 5, 5), y_last (B, N, 4), s_last (B, N) int64, alarm and
    detected_at hold the estimator of every vehicle and are updated in place; ``work`` is
    scratch space (:func:`diagnosis_workspace`).
    """
    if kind == EST_NONE:
        return
    if s_last[b, j] < 0:  # first message: start at the measurement, f_hat = 0
        for c in range(4):
            X_hat[b, j, c] = y[c]
            y_last[b, j, c] = y[c]
        f_hat[b, j] = 0.0
        Pcov[b, j] = P0
        s_last[b, j] = s
        return
    if s <= s_last[b, j]:
        return
    s0 = s_last[b, j]
    D = hist.shape[0]
    xh = X_hat[b, j]
    x_pred, z, tmp = work[0, :4], work[1, :], work[2:8, :]
    if kind == EST_KALMAN:
        for c in range(4):
            z[c] = xh[c]
        z[4] = f_hat[b, j]
    # the input of step m travels with message m + 1; message s repeats those of its history
    m_first = s0  # the first step of the gap whose input message s still has
    while m_first < s - 1 and not (D > 0 and hist[(m_first + 1) % D, M_STEP] == m_first + 1):
        m_first += 1
    for m in range(s0, s):
        mm = max(m, m_first)  # before the history: hold its oldest input
        um = u if mm == s - 1 else hist[(mm + 1) % D, M_U:M_U + 4]
        u_in = um[U_C] + um[U_DRAG]
        if kind == EST_OBSERVER:
            y_m = y_last[b, j] if m == s0 else xh  # y = x_hat: no correction (predict only)
            observer_predict(Phi, Gr, Gu, L, xh, y_m, um[U_RP], um[U_RQ], f_hat[b, j], u_in, x_pred)
            if m < s - 1:
                for c in range(4):
                    xh[c] = x_pred[c]
        else:
            kalman_predict(Phi_a, Q_a, Gr, Gu, z, Pcov[b, j], um[U_RP], um[U_RQ], u_in, tmp)
    if kind == EST_OBSERVER:
        f_hat[b, j] = min(max(observer_correct(F, gamma, x_pred, y, f_hat[b, j]), -f_max), f_max)
        for c in range(4):
            xh[c] = x_pred[c]
    else:
        kalman_update(z, Pcov[b, j], y, R, work[8:])
        z[4] = min(max(z[4], -f_max), f_max)
        for c in range(4):
            xh[c] = z[c]
        f_hat[b, j] = z[4]
    for c in range(4):
        y_last[b, j, c] = y[c]
    s_last[b, j] = s
    settled = kind != EST_KALMAN or 9.0 * Pcov[b, j, 4, 4] < thresh * thresh
    if abs(f_hat[b, j]) > thresh and settled:
        alarm[b, j] += (s - s0) * dt
        if alarm[b, j] >= hold_time - 1e-9 and not np.isfinite(detected_at[b, j]):
            detected_at[b, j] = t_arrival
    else:
        alarm[b, j] = 0.0
