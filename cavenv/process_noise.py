r"""Process noise :math:`\sigma_i\, d\omega` of (20), discretised exactly (Van Loan, IEEE TAC 23(3), 1978).

For :math:`dX = A X\,dt + G\,d\omega` with unit-intensity Wiener :math:`\omega`, the noise
accumulated over one step, :math:`w_k = \int_0^{dt} e^{A s} G\, d\omega`, is Gaussian with

.. math::

    Q_d = \int_0^{dt} e^{A s} G G^T e^{A^T s}\, ds,\qquad
    \exp\!\left(\begin{bmatrix} -A & G G^T \\ 0 & A^T \end{bmatrix} dt\right)
      = \begin{bmatrix} \cdot & \Phi^{-1} Q_d \\ 0 & \Phi^T \end{bmatrix},

so :math:`Q_d = \Phi\,(\Phi^{-1} Q_d)` from one matrix exponential.  For a vehicle
:math:`G = \sigma_a [0, 0; 0, 0; 1, 0; 0, 1]` ([m/s^2/sqrt(Hz)]): white acceleration noise on
both axes through the same closed loop (2) as the set-point.  The kernel draws
:math:`w_k = L z_k` with :math:`L L^T = Q_d` and :math:`z_k` standard normal from the
counter-based generator (:mod:`cavenv.counter_rng`).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .group_model import vehicle_matrices


def van_loan(A: np.ndarray, G: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Q_d) of ``dX = A X dt + G dw`` over ``dt`` [s] (module docstring)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = G @ G.T
    M[n:, n:] = A.T
    E = expm(M * dt)
    Phi = E[n:, n:].T
    Q = Phi @ E[:n, n:]
    return Phi, 0.5 * (Q + Q.T)


def noise_factor(Q: np.ndarray) -> np.ndarray:
    """A square factor L with L L^T = Q for a symmetric positive semi-definite Q (0 for Q = 0)."""
    w, V = np.linalg.eigh(Q)
    return np.ascontiguousarray(V * np.sqrt(np.clip(w, 0.0, None)))


def vehicle_matrices_noise(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(A_i, G) of one vehicle: the closed loop (2) and white acceleration noise of intensity
    ``cfg.noise.process_accel`` on both axes."""
    A, _, _ = vehicle_matrices(cfg.vehicle)
    G = np.zeros((4, 2))
    G[2, 0] = G[3, 1] = cfg.noise.process_accel
    return A, G
