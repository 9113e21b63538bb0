r"""The linear CAV group model (2)-(5), its (10) ordering, and its exact discretisation.

Each CAV is a self-closed loop (2) with state :math:`X_i = [p_i, q_i, \dot p_i, \dot q_i]^T`
([m], [m], [m/s], [m/s]) and input the position set-point :math:`r_i \in R^2` [m]:

.. math::

    \dot X_i = A_i X_i + B_i r_i + \sum_{j \ne i} C_{ij} X_j + E_i f_i,

    A_i = \begin{bmatrix} 0 & I_2 \\ -k_p I_2 & -k_d I_2 \end{bmatrix},\quad
    B_i = \begin{bmatrix} 0 \\ k_p I_2 \end{bmatrix},\quad
    E_i = [0, 0, 1, 0]^T,

a PD tracking loop :math:`\ddot p = k_p (r_p - p) - k_d \dot p` (docs/design.md, note 1) with the
fault :math:`f_i` [m/s^2] an acceleration (note 3).  The V2V coupling is CACC-like velocity
coupling of a follower ``i`` to its same-lane predecessor ``j`` (note 5):
:math:`k_c(\dot p_j - \dot p_i)`, i.e. :math:`C_{ij} = k_c e_3 e_3^T` and
:math:`-k_c e_3 e_3^T` added to the diagonal block :math:`A_{ii}`.

**Discretisation.**  The coupling term is computed on board from the V2V message and the
vehicle's own measurement at the sampling instant and held over the step (a digital CACC
law, sampled and held like every V2V quantity; this is (20) with :math:`\tau_{ij} = 0`).  The
continuous part is discretised exactly by zero-order hold over dt:

.. math::

    X_i[k+1] = \Phi X_i[k] + \Gamma_r r_i[k] + \Gamma_u \big(f_i[k] + u^c_i[k]\big),
    \quad \Phi = e^{A_i dt},\ [\Gamma_r\ \Gamma_u] = \int_0^{dt} e^{A_i s} ds\,[B_i\ E_i],

with :math:`u^c_i[k] = \rho_{ij} k_c (\dot p_j[k] - \dot p_i[k])`.  This is the exact
discretisation of the per-vehicle loop (tested against ``scipy.signal.cont2discrete``); the
group transition it implies, :math:`\Phi_{grp} = I_N \otimes \Phi + (I_N \otimes \Gamma_u e_3^T)\, K_c`,
differs from :math:`e^{A\,dt}` of the continuous group (4) by :math:`O(k_c\,dt^2)`
(:func:`group_discrete`, also tested).  Deviation from the paper, stated in the README: the
paper leaves the sampling of :math:`C_{ij} X_j` open.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import expm

from .config import VehicleConfig

E3 = np.array([0.0, 0.0, 1.0, 0.0])  # E_i: the fault enters the longitudinal acceleration


def vehicle_matrices(v: VehicleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous ``(A_i, B_i, E_i)`` of (2) for one CAV, shapes (4, 4), (4, 2), (4, 1)."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 0] = A[3, 1] = -v.kp
    A[2, 2] = A[3, 3] = -v.kd
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = v.kp
    return A, B, E3.reshape(4, 1).copy()


def coupling_matrix(kc: float) -> np.ndarray:
    """``C_ij`` (4, 4): velocity coupling of a follower to its predecessor, (2) and (20)."""
    C = np.zeros((4, 4))
    C[2, 2] = kc
    return C


def group_matrices(v: VehicleConfig, pred: np.ndarray) -> tuple[np.ndarray, ...]:
    r"""Group ``(A, B, E, F)`` of (4)-(5) for N CAVs, state order (3).

    :param pred: (N,) index of each vehicle's coupled predecessor, -1 for none.
    :returns: A (4N, 4N), B (4N, 2N), E (4N, N), F (2N, 4N) with F = diag([1 0], ...) picking
        the positions :math:`x_i = [p_i, q_i]` as in (5).
    """
    pred = np.asarray(pred)
    n = pred.shape[0]
    Ai, Bi, Ei = vehicle_matrices(v)
    C = coupling_matrix(v.kc)
    A = np.kron(np.eye(n), Ai)
    for i, j in enumerate(pred):
        if j >= 0:
            A[4 * i:4 * i + 4, 4 * j:4 * j + 4] += C
            A[4 * i:4 * i + 4, 4 * i:4 * i + 4] -= C
    B = np.kron(np.eye(n), Bi)
    E = np.kron(np.eye(n), Ei)
    F = np.kron(np.eye(n), np.hstack([np.eye(2), np.zeros((2, 2))]))
    return A, B, E, F


def position_velocity_permutation(n: int) -> np.ndarray:
    """Permutation ``P`` with ``v = P x``, the (10) ordering ``v = [z; z_dot]``.

    ``z`` stacks the positions ``[p_1, q_1, ..., p_N, q_N]`` and ``z_dot`` the velocities;
    then ``P A P^T = [[0, I], [A21, A22]]`` and ``P B = [[B11], [0]]`` as in (10) (note that
    with a position set-point B enters the acceleration rows, so in this model the paper's
    ``B11`` block is zero and ``B`` sits in the lower block).
    """
    idx = [4 * i + c for i in range(n) for c in (0, 1)] + [4 * i + c for i in range(n) for c in (2, 3)]
    return np.eye(4 * n)[idx]


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Exact zero-order-hold discretisation ``(e^{A dt}, \int_0^{dt} e^{A s} ds B)``.

    Uses the block-matrix exponential :math:`\exp\begin{bmatrix}A & B\\0 & 0\end{bmatrix}dt`.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    Md = expm(M * dt)
    return Md[:n, :n], Md[:n, n:]


@dataclass(frozen=True)
class DiscreteVehicle:
    """Exact-ZOH per-vehicle model used by the simulator and (later) the observers."""

    Phi: np.ndarray      # (4, 4) state transition e^{A_i dt}
    Gamma_r: np.ndarray  # (4, 2) set-point input
    Gamma_u: np.ndarray  # (4,)   acceleration input (fault f_i and the coupling term)

    @classmethod
    def from_config(cls, v: VehicleConfig, dt: float) -> DiscreteVehicle:
        A, B, E = vehicle_matrices(v)
        Phi, G = zoh(A, np.hstack([B, E]), dt)
        return cls(np.ascontiguousarray(Phi), np.ascontiguousarray(G[:, :2]),
                   np.ascontiguousarray(G[:, 2]))


def group_discrete(v: VehicleConfig, pred: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The group transition the simulator implements: ``x[k+1] = Ad x + Bd r + Ed f``.

    With the coupling sampled and held (module docstring).  Shapes (4N, 4N), (4N, 2N), (4N, N).
    """
    pred = np.asarray(pred)
    n = pred.shape[0]
    d = DiscreteVehicle.from_config(v, dt)
    Ad = np.kron(np.eye(n), d.Phi)
    for i, j in enumerate(pred):
        if j >= 0:
            Ad[4 * i:4 * i + 4, 4 * j + 2] += d.Gamma_u * v.kc
            Ad[4 * i:4 * i + 4, 4 * i + 2] -= d.Gamma_u * v.kc
    Bd = np.kron(np.eye(n), d.Gamma_r)
    Ed = np.kron(np.eye(n), d.Gamma_u.reshape(4, 1))
    return Ad, Bd, Ed


@njit(cache=True, inline="always")
def speed_floor(x, p_start):
    """The plant's one nonlinearity on a predicted state ``x`` [p, q, p_dot, q_dot], in place:
    brakes hold a stopped car, so p_dot < 0 becomes 0 and p does not fall below ``p_start``
    [m], its position at the start of the step (:mod:`cavenv.simulator`).  Without it a car
    braked to a standstill reads as a fault: the linear model predicts it rolling backwards."""
    if x[2] < 0.0:
        x[2] = 0.0
        if x[0] < p_start:
            x[0] = p_start
