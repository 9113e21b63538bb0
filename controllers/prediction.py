r"""Closed-form prediction of the CAV group over a window, for the FTC optimiser.

Over the window :math:`[t_0, t_0 + S h]` sampled every h = ``decision_dt`` the group model
(4) discretised exactly at h (:func:`cavenv.group_model.group_discrete`) gives

.. math::

    x_{s} = A_d^{s} x_0 + \sum_{\tau < s} A_d^{s-1-\tau}\big(B_d r^*_\tau + E_d \hat f\big)
            + \sum_{\tau < s} A_d^{s-1-\tau} B_d S\, \Delta r_{k(\tau)}
          = x^{nom}_s + G_s z,

with :math:`\Delta r` piecewise constant over K equal sub-intervals (the paper's
zero-order-hold approximation of (12), Sec. V.C; S h is ``horizon`` rounded down to a multiple
of K samples), S placing the longitudinal increments of the
tuned vehicles into :math:`r`, and :math:`z` the stacked increments (K blocks of n_tuned).
``x_nom`` and the sensitivity ``G`` (S+1, 4n, K n_tuned) are computed by one recursion each,
a matrix product per sample: no per-candidate simulation inside the optimiser.  The model is
the plant's (exact ZOH of (4)) sampled at ``decision_dt`` instead of ``dt``, with r* and the
coupling held over each 0.1 s sample: over 2 s it stays within 5 cm and 0.1 m/s of the plant
(tested).  The fault
estimates are held constant over the window; the coupling graph is the one at t_0 (also in
the feedforward of r*).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cavenv.config import CAVConfig
from cavenv.group_model import group_discrete
from cavenv.schedule import plan_setpoints


@dataclass(frozen=True)
class WindowPrediction:
    """Prediction of the active vehicles ``idx`` over the window (see module docstring)."""

    idx: np.ndarray      # (n,) global indices of the vehicles predicted
    tuned: np.ndarray    # (m,) positions in ``idx`` of the vehicles whose set-points are tuned
    t: np.ndarray        # (S+1,) sample times [s]
    x_nom: np.ndarray    # (S+1, n, 4) prediction with Delta r = 0
    G: np.ndarray        # (S+1, n, 4, K*m) sensitivity of x to z
    block: np.ndarray    # (S+1,) sub-interval index of each sample (the one starting there)
    K: int
    block_dt: float      # length of one sub-interval [s]

    def states(self, z: np.ndarray) -> np.ndarray:
        """Predicted states (S+1, n, 4) for stacked increments z (K*m,)."""
        return self.x_nom + self.G @ z



def predict_window(cfg: CAVConfig, t0: float, X: np.ndarray, active: np.ndarray, pred: np.ndarray,
                   plan: np.ndarray, f_hat: np.ndarray, faulty: np.ndarray, horizon: float, K: int,
                   present: np.ndarray | None = None) -> WindowPrediction:
    """Predict the active vehicles over ``horizon`` [s] from states X (N, 4) at t0 [s].

    :param faulty: (N,) bool, vehicles whose estimate f_hat enters as a fault and whose
        set-points are not tuned (17b); every other active vehicle is tuned.
    """
    h = cfg.decision_dt
    S = max(K, int(round(horizon / h)))
    S -= S % K
    idx = np.flatnonzero(active)
    n = len(idx)
    local = {int(g): k for k, g in enumerate(idx)}
    pred_local = np.array([local.get(int(pred[g]), -1) for g in idx])
    Ad, Bd, Ed = group_discrete(cfg.vehicle, pred_local, h)
    tuned = np.array([k for k, g in enumerate(idx) if not faulty[g]], dtype=int)
    m = len(tuned)
    t = t0 + h * np.arange(S + 1)
    # r* sampled at the middle of each sample interval, as the simulator does (no ramp lag), with
    # the coupling feedforward only where the coupling is on now (the predecessor is driving)
    pred_now = np.where((pred >= 0) & active[np.maximum(pred, 0)], pred, -1)
    rstar = plan_setpoints(cfg, plan, pred_now, active if present is None else present, t + 0.5 * h)[:, idx]
    f_in = np.where(faulty[idx], f_hat[idx], 0.0)
    x = np.empty((S + 1, 4 * n))
    x[0] = X[idx].ravel()
    drive = rstar.reshape(S + 1, 2 * n) @ Bd.T + Ed @ f_in
    for s in range(S):
        x[s + 1] = Ad @ x[s] + drive[s]
    # sensitivity: column (k, j) is a unit longitudinal increment of tuned vehicle j in block k
    Bp = Bd[:, 2 * tuned]  # (4n, m) longitudinal set-point columns of the tuned vehicles
    G = np.zeros((S + 1, 4 * n, K * m))
    per = S // K
    block = np.minimum(np.arange(S + 1) // per, K - 1)
    for s in range(S):
        G[s + 1] = Ad @ G[s]
        k = block[s]
        G[s + 1][:, k * m:(k + 1) * m] += Bp
    return WindowPrediction(idx, tuned, t, x.reshape(S + 1, n, 4), G.reshape(S + 1, n, 4, K * m), block, K,
                            per * h)
