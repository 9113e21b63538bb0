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

with :math:`H = [I_4\ 0]`.  When a message is missing the update is skipped (predict only),
so P grows over a gap and the next measurement is weighted accordingly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import CAVConfig
from .group_model import DiscreteVehicle
from .process_noise import van_loan, vehicle_matrices_noise


@dataclass(frozen=True)
class KalmanGains:
    """Constant matrices of the filter (module docstring)."""

    Phi_a: np.ndarray  # (5, 5)
    Q_a: np.ndarray    # (5, 5)
    R: np.ndarray      # (4,) diagonal of R
    P0: np.ndarray     # (5, 5) prior covariance at a vehicle's first message
    steady_fault_std: float  # [m/s^2] sqrt(P_ff) of the filter in steady state, a message every step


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
    return KalmanGains(np.ascontiguousarray(Phi_a), Q_a, R, P0, _steady_fault_std(Phi_a, Q_a, R, P0))


def _steady_fault_std(Phi_a: np.ndarray, Q_a: np.ndarray, R: np.ndarray, P0: np.ndarray) -> float:
    """sqrt(P_ff) the Riccati recursion settles at with a measurement every step."""
    P = P0.copy()
    for _ in range(100_000):
        M = Phi_a @ P @ Phi_a.T + Q_a
        K = M[:, :4] @ np.linalg.inv(M[:4, :4] + np.diag(R))
        P_new = M - K @ M[:4, :]
        if np.allclose(P_new, P, rtol=1e-10, atol=1e-16):
            break
        P = P_new
    return float(np.sqrt(P_new[4, 4]))


@njit(cache=True, inline="always")
def kalman_predict(Phi_a, Q_a, Gr, Gu, z, P, r_p, r_q, u_in, tmp):
    """Prediction of the module docstring, in place; ``u_in`` = u^c + a^d [m/s^2]; ``tmp`` (5, 5)."""
    z_new = np.empty(5)
    for c in range(5):
        acc = 0.0
        for m in range(5):
            acc += Phi_a[c, m] * z[m]
        if c < 4:
            acc += Gr[c, 0] * r_p + Gr[c, 1] * r_q + Gu[c] * u_in
        z_new[c] = acc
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


@njit(cache=True, inline="always")
def kalman_update(z, P, y, R):
    """Measurement update of the module docstring (Joseph form), in place."""
    S = np.empty((4, 4))
    for c in range(4):
        for m in range(4):
            S[c, m] = P[c, m] + (R[c] if c == m else 0.0)
    Si = np.linalg.inv(S)
    K = np.zeros((5, 4))
    for c in range(5):
        for m in range(4):
            acc = 0.0
            for n in range(4):
                acc += P[c, n] * Si[n, m]
            K[c, m] = acc
    innov = np.empty(4)
    for c in range(4):
        innov[c] = y[c] - z[c]
    for c in range(5):
        for m in range(4):
            z[c] += K[c, m] * innov[m]
    IKH = np.eye(5)
    for c in range(5):
        for m in range(4):
            IKH[c, m] -= K[c, m]
    T = IKH @ P
    Pn = T @ IKH.T
    for c in range(5):
        for m in range(5):
            acc = 0.0
            for n in range(4):
                acc += K[c, n] * R[n] * K[m, n]
            Pn[c, m] += acc
    for c in range(5):
        for m in range(5):
            P[c, m] = 0.5 * (Pn[c, m] + Pn[m, c])
