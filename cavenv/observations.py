"""Per-agent observation vectors, built for all vehicles at once by a compiled kernel.

Layout of one agent's observation (``obs_dim = 11 + 7 K``, K = ``n_neighbors``):

=====  ===============  ======  =======================================================
index  name             unit    meaning
=====  ===============  ======  =======================================================
0      p                m       own longitudinal position along the route, (1)
1      q                m       own lateral offset (left of the lane centre)
2      p_dot            m/s     own longitudinal speed
3      q_dot            m/s     own lateral speed
4      r*_p - p         m       nominal set-point ahead of the vehicle
5      r*_q - q         m       nominal lateral set-point offset
6      to_box           m       distance to the crossing box entry (negative once past)
7      to_exit          m       distance left to the end of the route
8      t                s       time since the start of the episode
9      f_hat            m/s^2   own fault estimate (the vehicle's adaptive observer)
10     detected         -       1 once the vehicle has declared its own fault
11+7k  dx, dy           m       k-th nearest received vehicle, in the ego frame (x ahead, y left)
       dvx, dvy         m/s     its velocity relative to ego, in the ego frame
       f_hat            m/s^2   the fault estimate it broadcasts
       detected         -       1 if it has declared a fault
       mask             -       1 if slot k holds a vehicle, else 0 (then the slot is all 0)
=====  ===============  ======  =======================================================

Neighbours are the vehicles on the road (driving or crashed) within ``v2v_range``, nearest
first.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .config import CAVConfig
from .faults import sensor_offset
from .geometry import C_LIN, C_LTOT, route_pose
from .schedule import setpoint_p

OWN_DIM = 11
NEIGHBOUR_DIM = 7
_DRIVING, _CRASHED = 1, 3


def obs_dim(cfg: CAVConfig) -> int:
    """Length of one agent's observation vector."""
    return OWN_DIM + NEIGHBOUR_DIM * cfg.n_neighbors


def obs_bounds(cfg: CAVConfig, route_length_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite (low, high) that every observation stays within, from the geometry and M."""
    # positions and distances [m]; r* - p = (a + k_d v)/k_p + Delta r can be large for a slow loop
    P = 2.0 * route_length_max + 1000.0 + 10.0 * cfg.max_delta_r \
        + (cfg.vehicle.kd * 10.0 * cfg.speed_limit + 20.0) / cfg.vehicle.kp
    V = 10.0 * cfg.speed_limit + 100.0                          # speeds [m/s]
    F = cfg.diagnosis.f_max                                     # fault estimates [m/s^2], saturated
    own_hi = np.array([P, P, V, V, P, P, P, P, cfg.horizon + cfg.decision_dt, F, 1.0])
    own_lo = -own_hi
    own_lo[8] = own_lo[10] = 0.0
    nb_hi = np.array([P, P, 2 * V, 2 * V, F, 1.0, 1.0])
    nb_lo = np.array([-P, -P, -2 * V, -2 * V, -F, 0.0, 0.0])
    hi = np.concatenate([own_hi, np.tile(nb_hi, cfg.n_neighbors)]).astype(np.float32)
    lo = np.concatenate([own_lo, np.tile(nb_lo, cfg.n_neighbors)]).astype(np.float32)
    return lo, hi


@njit(cache=True)
def build_observations(X_true, status, route, table, phases, pred, fault, f_hat, detected, t, kp, kd, kc,
                       n_neighbors, v2v_range, out, pose):
    """Fill ``out`` (N, obs_dim) for one scenario (rows of vehicles not yet entered are zero) and
    ``pose`` (N, 3) with the plane poses the vehicles broadcast.

    Everything is built from the states as measured and broadcast: a ``sensor_bias`` fault
    offsets p (``fault`` is the scenario's (N, 4) fault table).
    """
    N = X_true.shape[0]
    X = X_true.copy()
    for i in range(N):
        X[i, 0] += sensor_offset(fault[i, 0], fault[i, 1], fault[i, 2], t)
    out[:] = 0.0
    pose[:] = 0.0
    vel = np.zeros((N, 2))
    on_road = np.zeros(N, dtype=np.bool_)
    for i in range(N):
        if status[i] != 0:  # entered: pose of a finished vehicle is where it left the road
            on_road[i] = status[i] == _DRIVING or status[i] == _CRASHED
            x, y, h = route_pose(table, route[i], X[i, 0], X[i, 1])
            pose[i, 0], pose[i, 1], pose[i, 2] = x, y, h
            c, s = np.cos(h), np.sin(h)
            vel[i, 0] = X[i, 2] * c - X[i, 3] * s
            vel[i, 1] = X[i, 2] * s + X[i, 3] * c
    dist = np.empty(N)
    for i in range(N):
        if status[i] == 0:
            continue
        row = out[i]
        for c in range(4):
            row[c] = X[i, c]
        j = pred[i]
        if j >= 0 and status[j] != _DRIVING:
            j = -1
        row[4] = setpoint_p(phases, i, j, t, kp, kd, kc) - X[i, 0]
        row[5] = -X[i, 1]
        row[6] = table[route[i], C_LIN] - X[i, 0]
        row[7] = table[route[i], C_LTOT] - X[i, 0]
        row[8] = t
        row[9] = f_hat[i]
        row[10] = 1.0 if detected[i] else 0.0
        for j in range(N):
            dist[j] = np.inf
            if j != i and on_road[j]:
                dx, dy = pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d <= v2v_range:
                    dist[j] = d
        order = np.argsort(dist)
        c, s = np.cos(pose[i, 2]), np.sin(pose[i, 2])
        for k in range(n_neighbors):
            j = order[k] if k < N else -1
            if j < 0 or not np.isfinite(dist[j]):
                break
            base = OWN_DIM + NEIGHBOUR_DIM * k
            dx, dy = pose[j, 0] - pose[i, 0], pose[j, 1] - pose[i, 1]
            dvx, dvy = vel[j, 0] - vel[i, 0], vel[j, 1] - vel[i, 1]
            row[base + 0] = c * dx + s * dy
            row[base + 1] = -s * dx + c * dy
            row[base + 2] = c * dvx + s * dvy
            row[base + 3] = -s * dvx + c * dvy
            row[base + 4] = f_hat[j]
            row[base + 5] = 1.0 if detected[j] else 0.0
            row[base + 6] = 1.0
