"""How the fault estimators' data are packed for the kernel (:mod:`cavenv.diagnosis`).

The estimator of every vehicle is one row of ``SimState.est`` (columns ``E_*``), the constant
matrices of the plant and the estimators one (N_SLABS, 5, 5) array (slabs ``D_*``; vectors in
row 0 of their slab), and
their scratch space one array (rows ``W_*``).  Packing keeps the per-message call cheap: numba
pays for every array argument and every view it creates.
"""

from __future__ import annotations

# a vehicle's estimator: x_hat (4), f_hat, the newest measurement processed y_last (4) and
# its send step s_last, alarm [s] (-1: below the threshold), detected_at [s] (inf: not yet)
E_XHAT, E_FHAT, E_YLAST, E_SLAST, E_ALARM, E_DETECTED = 0, 4, 5, 9, 10, 11
N_EST = 12

# the matrices: Phi, Gamma_r, Gamma_u (the plant's exact step, shared with the estimators),
# F (adaptive observer; its L_d = Phi - lambda I needs no slab), Phi_a, Q_a, R, P0 (Kalman),
# the process-noise factor L, and the plant's limits (cavenv.vehicle_limits: row 0 k_p, k_d, a_max,
# b_max, v_max; row 1 dt)
D_PHI, D_GR, D_GU, D_F, D_PHIA, D_QA, D_R, D_P0, D_NOISE, D_LIM = range(10)
N_SLABS = 10

# scratch rows (of 5): the prediction, the Kalman state and temporaries, the message's y and u
KALMAN_WORK_ROWS = 24  # rows the Kalman update needs
W_PRED, W_Z, W_TMP = 0, 1, 2  # W_TMP .. W_TMP + 5
W_KALMAN = 8
W_Y, W_U = W_KALMAN + KALMAN_WORK_ROWS, W_KALMAN + KALMAN_WORK_ROWS + 1
N_WORK = W_U + 1

# columns of an input record u: the set-point r_p, r_q [m], the coupling and the known drag [m/s^2], and
# the physical limits that bound the step (cavenv.vehicle_limits: the actuator's LIMIT_* plus GOVERNED; the
# vehicle's own controller knows when its brakes or drive are at their limit or its governor cuts in)
U_RP, U_RQ, U_C, U_DRAG, U_LIMIT = range(5)
N_U = 5
