"""Tests of cavenv.group_model: (2)-(5), the (10) ordering and the exact discretisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import cont2discrete

from cavenv.config import VehicleConfig
from cavenv.group_model import (
    DiscreteVehicle,
    coupling_matrix,
    group_discrete,
    group_matrices,
    position_velocity_permutation,
    vehicle_matrices,
    zoh,
)

VEHICLES = [VehicleConfig(), VehicleConfig(kp=4.0, kd=1.0, kc=1.5), VehicleConfig(kp=0.3, kd=5.0, kc=0.0)]
CHAIN = np.array([-1, 0, 1, -1, 3])  # two lanes: 0 <- 1 <- 2 and 3 <- 4


def test_vehicle_matrices_known_values():
    A, B, E = vehicle_matrices(VehicleConfig(kp=2.0, kd=3.0))
    np.testing.assert_array_equal(A, [[0, 0, 1, 0], [0, 0, 0, 1], [-2, 0, -3, 0], [0, -2, 0, -3]])
    np.testing.assert_array_equal(B, [[0, 0], [0, 0], [2, 0], [0, 2]])
    np.testing.assert_array_equal(E, [[0], [0], [1], [0]])
    np.testing.assert_array_equal(coupling_matrix(0.7), np.diag([0, 0, 0.7, 0]))


def test_closed_loop_is_a_pd_tracker():
    # a constant set-point r is an equilibrium at p = r with zero speed
    v = VehicleConfig(kp=2.5, kd=1.5)
    A, B, _ = vehicle_matrices(v)
    x = np.array([3.0, -1.0, 0.0, 0.0])
    np.testing.assert_allclose(A @ x + B @ np.array([3.0, -1.0]), 0.0)
    assert np.all(np.linalg.eigvals(A).real < 0)


@pytest.mark.parametrize("v", VEHICLES)
@pytest.mark.parametrize("dt", [0.001, 0.01, 0.1])
def test_discrete_vehicle_equals_cont2discrete(v, dt):
    A, B, E = vehicle_matrices(v)
    Ad, Bd, _, _, _ = cont2discrete((A, np.hstack([B, E]), np.eye(4), np.zeros((4, 3))), dt, method="zoh")
    d = DiscreteVehicle.from_config(v, dt)
    np.testing.assert_allclose(d.Phi, Ad, atol=1e-12, rtol=0)
    np.testing.assert_allclose(d.Gamma_r, Bd[:, :2], atol=1e-12, rtol=0)
    np.testing.assert_allclose(d.Gamma_u, Bd[:, 2], atol=1e-12, rtol=0)
    assert d.Phi.shape == (4, 4) and d.Gamma_r.shape == (4, 2) and d.Gamma_u.shape == (4,)


def test_discrete_vehicle_eigenvalues():
    v, dt = VehicleConfig(kp=4.0, kd=1.0), 0.05
    A, _, _ = vehicle_matrices(v)
    d = DiscreteVehicle.from_config(v, dt)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(d.Phi)),
                               np.sort_complex(np.exp(np.linalg.eigvals(A) * dt)), atol=1e-12)


def test_discrete_steady_state_gain_is_one():
    # (I - Phi)^-1 Gamma_r r = [r, 0]: the set-point is reached with zero speed
    d = DiscreteVehicle.from_config(VehicleConfig(), 0.01)
    x = np.linalg.solve(np.eye(4) - d.Phi, d.Gamma_r @ np.array([5.0, -2.0]))
    np.testing.assert_allclose(x, [5.0, -2.0, 0.0, 0.0], atol=1e-9)
    # an acceleration fault f shifts the position by f / kp
    x = np.linalg.solve(np.eye(4) - d.Phi, d.Gamma_u * -0.5)
    np.testing.assert_allclose(x, [-0.5, 0.0, 0.0, 0.0], atol=1e-9)


def test_zoh_against_cont2discrete_random():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 5))
    B = rng.normal(size=(5, 2))
    Ad, Bd = zoh(A, B, 0.07)
    ref = cont2discrete((A, B, np.eye(5), np.zeros((5, 2))), 0.07, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], atol=1e-12)
    np.testing.assert_allclose(Bd, ref[1], atol=1e-12)


@pytest.mark.parametrize("n", [1, 3, 5])
def test_group_matrix_shapes(n):
    A, B, E, F = group_matrices(VehicleConfig(), np.full(n, -1))
    assert A.shape == (4 * n, 4 * n)
    assert B.shape == (4 * n, 2 * n)
    assert E.shape == (4 * n, n)
    assert F.shape == (2 * n, 4 * n)


def test_group_block_structure_and_coupling():
    v = VehicleConfig(kp=2.0, kd=3.0, kc=0.7)
    A, B, E, F = group_matrices(v, CHAIN)
    Ai, Bi, Ei = vehicle_matrices(v)
    n = len(CHAIN)
    for i in range(n):
        rows = slice(4 * i, 4 * i + 4)
        for j in range(n):
            blk = A[rows, 4 * j:4 * j + 4]
            if i == j:
                expected = Ai - (coupling_matrix(v.kc) if CHAIN[i] >= 0 else 0.0)
            elif CHAIN[i] == j:
                expected = coupling_matrix(v.kc)
            else:
                expected = np.zeros((4, 4))
            np.testing.assert_array_equal(blk, expected, err_msg=f"block ({i}, {j})")
        np.testing.assert_array_equal(B[rows, 2 * i:2 * i + 2], Bi)
        np.testing.assert_array_equal(E[rows, i], Ei[:, 0])
    # explicit entries: follower 1 of leader 0: p1'' gets +kc p0' and -(kd + kc) p1'
    assert A[4 * 1 + 2, 4 * 0 + 2] == 0.7
    assert A[4 * 1 + 2, 4 * 1 + 2] == pytest.approx(-3.7)
    assert A[4 * 0 + 2, 4 * 0 + 2] == -3.0  # the leader is not coupled
    # only the longitudinal velocity couples
    assert np.count_nonzero(A - np.kron(np.eye(n), Ai)) == 2 * 3  # three followers
    # F picks x_i = [p_i, q_i]
    x = np.arange(4 * n, dtype=float)
    np.testing.assert_array_equal(F @ x, np.concatenate([[4 * i, 4 * i + 1] for i in range(n)]))
    # off-diagonal blocks of B and E are zero
    assert np.count_nonzero(B) == 2 * n and np.count_nonzero(E) == n


def test_group_without_predecessors_is_block_diagonal():
    v = VehicleConfig(kc=2.0)
    A, _, _, _ = group_matrices(v, np.full(4, -1))
    np.testing.assert_array_equal(A, np.kron(np.eye(4), vehicle_matrices(v)[0]))


def test_permutation_to_the_position_velocity_ordering():
    n = len(CHAIN)
    v = VehicleConfig(kp=2.0, kd=3.0, kc=0.7)
    A, B, _, _ = group_matrices(v, CHAIN)
    P = position_velocity_permutation(n)
    np.testing.assert_array_equal(P @ P.T, np.eye(4 * n))
    x = np.arange(4 * n, dtype=float)  # x = [p1, q1, p1', q1', p2, ...]
    z = P @ x
    np.testing.assert_array_equal(z[:2 * n], [4 * i + c for i in range(n) for c in (0, 1)])
    np.testing.assert_array_equal(z[2 * n:], [4 * i + c for i in range(n) for c in (2, 3)])
    At = P @ A @ P.T
    m = 2 * n
    np.testing.assert_array_equal(At[:m, :m], 0.0)
    np.testing.assert_array_equal(At[:m, m:], np.eye(m))
    np.testing.assert_array_equal(At[m:, :m], -2.0 * np.eye(m))  # A21 = -kp I
    A22 = At[m:, m:]
    assert A22[2 * 1, 2 * 0] == 0.7 and A22[2 * 1, 2 * 1] == pytest.approx(-3.7)
    Bt = P @ B
    np.testing.assert_array_equal(Bt[:m], 0.0)
    np.testing.assert_array_equal(Bt[m:], 2.0 * np.eye(m))


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_group_discrete_without_coupling_is_exact(dt):
    v = VehicleConfig(kp=3.0, kd=2.0, kc=0.9)
    pred = np.full(4, -1)
    A, B, E, _ = group_matrices(v, pred)
    Ad, Bd, Ed = group_discrete(v, pred, dt)
    np.testing.assert_allclose(Ad, expm(A * dt), atol=1e-12)
    ref = cont2discrete((A, np.hstack([B, E]), np.eye(16), np.zeros((16, 12))), dt, method="zoh")
    np.testing.assert_allclose(Bd, ref[1][:, :8], atol=1e-12)
    np.testing.assert_allclose(Ed, ref[1][:, 8:], atol=1e-12)
    # kc = 0 with predecessors is also exact
    v0 = VehicleConfig(kp=3.0, kd=2.0, kc=0.0)
    A0 = group_matrices(v0, CHAIN)[0]
    np.testing.assert_allclose(group_discrete(v0, CHAIN, dt)[0], expm(A0 * dt), atol=1e-12)


def _coupled_error(v, dt):
    A, B, E, _ = group_matrices(v, CHAIN)
    n = len(CHAIN)
    Ad, Bd, Ed = group_discrete(v, CHAIN, dt)
    ref = cont2discrete((A, np.hstack([B, E]), np.eye(4 * n), np.zeros((4 * n, 3 * n))), dt, method="zoh")
    return np.abs(Ad - ref[0]).max(), np.abs(Bd - ref[1][:, :2 * n]).max()


def test_group_discrete_with_coupling_is_second_order_close():
    v = VehicleConfig(kp=1.0, kd=2.0, kc=0.5)
    errs = [_coupled_error(v, dt) for dt in (0.04, 0.02, 0.01, 0.005)]
    eA = np.array([e[0] for e in errs])
    eB = np.array([e[1] for e in errs])
    assert eA[-1] > 1e-7  # it is a different (sampled-coupling) model ...
    assert eA[2] < 5 * v.kc * 0.01 ** 2  # ... O(kc dt^2) away from expm(A dt)
    ratios = eA[:-1] / eA[1:]
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios
    ratios = eB[:-1] / eB[1:]
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios


def test_coupled_error_scales_with_kc():
    e1 = _coupled_error(VehicleConfig(kc=0.05), 0.01)[0]  # O(kc dt^2) for small kc
    e2 = _coupled_error(VehicleConfig(kc=0.1), 0.01)[0]
    assert 1.7 < e2 / e1 < 2.3


def test_group_discrete_structure():
    v = VehicleConfig(kc=0.8)
    d = DiscreteVehicle.from_config(v, 0.01)
    Ad, Bd, Ed = group_discrete(v, CHAIN, 0.01)
    np.testing.assert_array_equal(Ad[0:4, 0:4], d.Phi)  # leader
    np.testing.assert_allclose(Ad[4:8, 4:8], d.Phi - 0.8 * np.outer(d.Gamma_u, [0, 0, 1, 0]))
    np.testing.assert_allclose(Ad[4:8, 0:4], 0.8 * np.outer(d.Gamma_u, [0, 0, 1, 0]))
    np.testing.assert_array_equal(Ad[0:4, 4:8], 0.0)
    np.testing.assert_array_equal(Bd, np.kron(np.eye(5), d.Gamma_r))
    np.testing.assert_array_equal(Ed, np.kron(np.eye(5), d.Gamma_u[:, None]))
