r"""Kalman-filter fault estimator (VII.B): the state augmented with f as a random walk.

For one vehicle, with the exact ZOH model of the plant (:class:`~cavenv.group_model.DiscreteVehicle`),
:math:`z = [X; f]` ([m, m, m/s, m/s, m/s^2]) and the measured state :math:`y = X + v`:

.. math::

    z_{k+1} = \Phi_a z_k + \Gamma_a u_k + w_k,\qquad
    \Phi_a = \begin{bmatrix}\Phi & \Gamma_u\\ 0 & 1\end{bmatrix},\quad
    \Gamma_a u_k = \begin{bmatrix}\Gamma_r r_k + \Gamma_u (u^c_k + a^{d}_k)\\ 0\end{bmatrix},

    w_k \sim N(0, Q_a),\ Q_a = \mathrm{diag}(Q_d,\ q_f^2\,dt),\qquad
    v_k \sim N(0, R),\ R = \mathrm{diag}(\sigma_p^2, \sigma_p^2, \sigma_v^2, \sigma_v^2),

with :math:`Q_d` the process noise of (20) by Van Loan (:mod:`cavenv.process_noise`),
:math:`q_f` the random-walk intensity ``diagnosis.fault_walk`` [m/s^2/sqrt(s)], :math:`a^d` the
known air drag and :math:`\sigma_p, \sigma_v` the sensor noise (floored by
``min_position_std`` / ``min_speed_std`` so that R > 0).  Each step:

.. math::

    \text{predict:}\quad \hat z^- = \Phi_a \hat z + \Gamma_a u,\qquad P^- = \Phi_a P \Phi_a^T + Q_a

    \text{update:}\quad S = H P^- H^T + R,\quad K = P^- H^T S^{-1},\quad
    \hat z = \hat z^- + K (y - H \hat z^-),\quad P = (I - K H) P^- (I - K H)^T + K R K^T

with :math:`H = [I_4\ 0]`; the predicted state passes through the plant's limits, governor and
speed floor (:func:`cavenv.vehicle_limits.limit_prediction`: a car at its brake limit or the
governor is predicted as the plant moves it, a stopped car does not
roll back), a projection of the estimate onto the states the plant can reach.  After a step the
vehicle's message reports at a limit (the fault then does not act on it) the update leaves f
alone: the gain's f row is set to 0, so f_hat and P_ff hold (the covariance is still propagated
with the linear model).  When a message is missing the update is skipped (predict only),
so P grows over a gap and the next measurement is weighted accordingly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import CAVConfig
from .group_model import DiscreteVehicle
from .process_noise import van_loan, vehicle_matrices_noise
from .vehicle_limits import limit_prediction


@dataclass(frozen=True)
class KalmanGains:
    """Constant matrices of the filter (module docstring)."""

    Phi_a: np.ndarray  # (5, 5)
    Q_a: np.ndarray    # (5, 5)
    R: np.ndarray      # (4,) diagonal of R
    P0: np.ndarray     # (5, 5) prior covariance at a vehicle's first message
    period: int        # steps between two messages of a vehicle (the beacon period)

    def steady_fault_std(self) -> float:
        """sqrt(P_ff) [m/s^2] the Riccati recursion settles at (just after an update) with a
        message every ``period`` steps and none lost."""
        P = self.P0.copy()
        for n in range(100_000):
            M = P
            for _ in range(self.period):
                M = self.Phi_a @ M @ self.Phi_a.T + self.Q_a
            K = M[:, :4] @ np.linalg.inv(M[:4, :4] + np.diag(self.R))
            P_new = M - K @ M[:4, :]
            if n % 20 == 0 and np.allclose(P_new, P, rtol=1e-10, atol=1e-16):
                break
            P = P_new
        return float(np.sqrt(P_new[4, 4]))


def design_kalman(cfg: CAVConfig, model: DiscreteVehicle) -> KalmanGains:
    """The filter's matrices for ``cfg`` (the plant's noise levels, with floors)."""
    d, nz = cfg.diagnosis, cfg.noise
    A, G = vehicle_matrices_noise(cfg)
    _, Qd = van_loan(A, G, cfg.dt)
    Phi_a = np.eye(5)
    Phi_a[:4, :4] = model.Phi
    Phi_a[:4, 4] = model.Gamma_u
    Q_a = np.zeros((5, 5))
    Q_a[:4, :4] = Qd
    Q_a[4, 4] = d.fault_walk ** 2 * cfg.dt
    sp, sv = max(nz.position, d.min_position_std), max(nz.speed, d.min_speed_std)
    R = np.array([sp * sp, sp * sp, sv * sv, sv * sv])
    P0 = np.diag(np.concatenate([R, [d.initial_fault_std ** 2]]))
    return KalmanGains(np.ascontiguousarray(Phi_a), Q_a, R, P0, max(1, round(cfg.channel.beacon_period / cfg.dt)))


@njit(cache=True)
def kalman_predict(Phi_a, Q_a, Gr, Gu, dm, z, P, r_p, r_q, u_c, a_d, code, tmp):
    """Prediction of the module docstring, in place; ``u_c`` the coupling and ``a_d`` the drag
    [m/s^2]; ``dm`` the packed matrices whose ``D_LIM`` slab holds the plant's limits and ``code``
    the limit that bound the step (:func:`cavenv.vehicle_limits.limit_prediction`); ``tmp`` is
    (6, 5) scratch space.  Returns
    whether a limit masks the fault on this step (:func:`kalman_update` then holds f_hat)."""
    z_new = tmp[5]
    for c in range(5):
        acc = 0.0
        for m in range(5):
            acc += Phi_a[c, m] * z[m]
        if c < 4:
            acc += Gr[c, 0] * r_p + Gr[c, 1] * r_q + Gu[c] * (u_c + a_d)
        z_new[c] = acc
    masked = limit_prediction(z_new, z[0], z[2], code, a_d, dm)
    z[:] = z_new
    for c in range(5):  # tmp = Phi_a P
        for m in range(5):
            acc = 0.0
            for n in range(5):
                acc += Phi_a[c, n] * P[n, m]
            tmp[c, m] = acc
    for c in range(5):  # P = tmp Phi_a^T + Q_a
        for m in range(5):
            acc = Q_a[c, m]
            for n in range(5):
                acc += tmp[c, n] * Phi_a[m, n]
            P[c, m] = acc
    return masked


@njit(cache=True)
def kalman_update(z, P, y, R, work, hold_f=False):
    """Measurement update of the module docstring (Joseph form), in place; ``work`` is
    (KALMAN_WORK_ROWS, 5) scratch space.  S = H P H^T + R (4 x 4, symmetric positive
    definite) is inverted through its Cholesky factor.  With ``hold_f`` (a limit masked the
    fault over the prediction) the gain's f row is 0: f_hat and its variance keep their predicted
    values (the Joseph form stays exact for any gain)."""
    S, K, IKH, T = work[0:4, :4], work[4:9, :4], work[9:14, :], work[14:19, :]
    Lc, innov = work[19:23, :4], work[23, :4]
    for c in range(4):
        for m in range(4):
            S[c, m] = P[c, m] + (R[c] if c == m else 0.0)
    for c in range(4):  # S = Lc Lc^T
        for m in range(c + 1):
            acc = S[c, m]
            for n in range(m):
                acc -= Lc[c, n] * Lc[m, n]
            Lc[c, m] = np.sqrt(acc) if c == m else acc / Lc[m, m]
        for m in range(c + 1, 4):
            Lc[c, m] = 0.0
    for c in range(5):  # K = P H^T S^-1: solve S K_c^T = (P H^T)_c^T row by row
        for m in range(4):  # forward: Lc w = p
            acc = P[c, m]
            for n in range(m):
                acc -= Lc[m, n] * K[c, n]
            K[c, m] = acc / Lc[m, m]
        for m in range(3, -1, -1):  # back: Lc^T k = w
            acc = K[c, m]
            for n in range(m + 1, 4):
                acc -= Lc[n, m] * K[c, n]
            K[c, m] = acc / Lc[m, m]
    if hold_f:
        for m in range(4):
            K[4, m] = 0.0
    for c in range(4):
        innov[c] = y[c] - z[c]
    for c in range(5):
        for m in range(4):
            z[c] += K[c, m] * innov[m]
    for c in range(5):  # I - K H
        for m in range(5):
            IKH[c, m] = (1.0 if c == m else 0.0) - (K[c, m] if m < 4 else 0.0)
    for c in range(5):  # T = (I - K H) P
        for m in range(5):
            acc = 0.0
            for n in range(5):
                acc += IKH[c, n] * P[n, m]
            T[c, m] = acc
    for c in range(5):  # P = T (I - K H)^T + K R K^T, symmetric
        for m in range(c + 1):
            acc = 0.0
            for n in range(5):
                acc += T[c, n] * IKH[m, n]
            for n in range(4):
                acc += K[c, n] * R[n] * K[m, n]
            P[c, m] = acc
            P[m, c] = acc
