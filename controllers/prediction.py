r"""Closed-form prediction of the CAV group over a window, for the FTC optimiser.

Over the window :math:`[t_0, t_0 + S h]` sampled every h = ``decision_dt`` (n = h / dt physics
steps per sample) the plant's own group model (4), the exact ZOH at dt of
:func:`cavenv.group_model.group_discrete` with the coupling sampled every physics step, gives
per sample

.. math::

    x_{s+1} = A_h x_s + \sum_{m<n} W_m\, r^*(t_s + (m + \tfrac12) dt) + E_h \hat f + B_h S\,\Delta r_{k(s)},
    \qquad A_h = A_d^n,\ W_m = A_d^{n-1-m} B_d,\ B_h = \sum_m W_m,\ E_h = \sum_m A_d^{n-1-m} E_d,

so that :math:`x_s = x^{nom}_s + G_s z`, with :math:`\Delta r` piecewise constant over K
equal sub-intervals (the paper's zero-order-hold approximation of (12), Sec. V.C; they cover
``horizon`` rounded down to a multiple of K samples, and an optional ``tail`` after it holds
the last one), S placing the longitudinal increments of
the tuned vehicles into :math:`r`, and :math:`z` the stacked increments (K blocks of n_tuned).
r* enters at every physics mid-step, as in the simulator (its planned acceleration switches
fall between samples), so without noise, drag, channel effects and the speed floor this is the
plant exactly: over 10 s windows within 0.3 mm and 0.3 mm/s (tested; sampling r* once per 0.1
s sample was 5 cm and 0.1 m/s off after 2 s).  ``x_nom`` and the sensitivity ``G`` (S+1, 4n,
K n_tuned) are computed by one recursion each, a matrix product per sample: no per-candidate
simulation inside the optimiser.  The fault estimates are held constant over the window.  The
coupling graph changes inside the window as the plant's does: a follower's coupling (and its
feedforward in r*) switches off at the first sample where its predecessor is predicted past
the end of its route (it has left), so the model of sample s is that of the couplings on at s.
``on_road`` marks the samples at which a vehicle may still be on its route under some plan
within the bounds (its lowest reachable position has not passed the route's end); after that
its rows mean nothing (the plant has removed it).  The coupling switches use the nominal
prediction.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from cavenv.config import CAVConfig, IntersectionConfig
from cavenv.geometry import C_LTOT, Intersection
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
    per: int             # samples per sub-interval
    on_road: np.ndarray  # (S+1, n) bool: may still be on its route at the sample (see predict_window)

    def states(self, z: np.ndarray) -> np.ndarray:
        """Predicted states (S+1, n, 4) for stacked increments z (K*m,)."""
        return self.x_nom + self.G @ z



def predict_window(cfg: CAVConfig, t0: float, X: np.ndarray, active: np.ndarray, pred: np.ndarray,
                   plan: np.ndarray, f_hat: np.ndarray, faulty: np.ndarray, horizon: float, K: int,
                   present: np.ndarray | None = None, *, route: np.ndarray, tail: float = 0.0) -> WindowPrediction:
    """Predict the active vehicles over ``horizon`` [s] from states X (N, 4) at t0 [s].

    :param route: (N,) route of each vehicle: a coupling ends when the predecessor leaves its
        route (module docstring).
    :param tail: predict this much longer [s], with the last block's increments held.

    :param faulty: (N,) bool, vehicles whose estimate f_hat enters as a fault and whose
        set-points are not tuned (17b); every other active vehicle is tuned.
    """
    h = cfg.decision_dt
    S = max(K, int(round(horizon / h)))
    S -= S % K
    per = S // K
    S += int(round(tail / h))
    idx = np.flatnonzero(active)
    n = len(idx)
    local = {int(g): k for k, g in enumerate(idx)}
    pred_local = np.array([local.get(int(pred[g]), -1) for g in idx], dtype=np.int64)
    tuned = np.array([k for k, g in enumerate(idx) if not faulty[g]], dtype=int)
    m = len(tuned)
    t = t0 + h * np.arange(S + 1)
    # r* sampled at the middle of each sample interval, as the simulator does (no ramp lag), with
    # the coupling feedforward while the coupling is on (the predecessor is driving), else without
    pred_now = np.where((pred >= 0) & active[np.maximum(pred, 0)], pred, -1)
    who = active if present is None else present
    n_sub = cfg.substeps
    t_fine = (t[:-1, None] + cfg.dt * (np.arange(n_sub) + 0.5)).ravel()  # the plant's mid-steps
    rstar_on = plan_setpoints(cfg, plan, pred_now, who, t_fine)[:, idx].reshape(S, n_sub, 2 * n)
    rstar_off = plan_setpoints(cfg, plan, np.full_like(pred_now, -1), who, t_fine)[:, idx].reshape(S, n_sub, 2 * n)
    length = route_lengths(cfg.intersection)[route[idx]]
    f_in = np.where(faulty[idx], f_hat[idx], 0.0)
    models: dict[tuple, tuple] = {}
    x = np.empty((S + 1, 4 * n))
    x[0] = X[idx].ravel()
    coupled = np.empty((S, n), dtype=np.int64)
    for s in range(S):
        on = x[s].reshape(n, 4)[:, 0] < length  # the nominal prediction decides the coupling switches
        cp = np.where((pred_local >= 0) & on[np.maximum(pred_local, 0)], pred_local, -1)
        coupled[s] = cp
        key = tuple(cp)
        if key not in models:
            models[key] = _sample_model(cfg, cp)
        Ah, W, Bh, Eh = models[key]
        rs = np.where(np.repeat(cp >= 0, 2), rstar_on[s], rstar_off[s])  # (n_sub, 2n)
        x[s + 1] = Ah @ x[s] + np.einsum("mij,mj->i", W, rs) + Eh @ f_in
    # sensitivity: column (k, j) is a unit longitudinal increment of tuned vehicle j in block k
    G = np.zeros((S + 1, 4 * n, K * m))
    block = np.minimum(np.arange(S + 1) // per, K - 1)  # the last block goes on over the tail
    for s in range(S):
        Ah, _, Bh, _ = models[tuple(coupled[s])]
        G[s + 1] = Ah @ G[s]
        k = block[s]
        G[s + 1][:, k * m:(k + 1) * m] += Bh[:, 2 * tuned]  # the tuned vehicles' longitudinal set-points
    x, G = x.reshape(S + 1, n, 4), G.reshape(S + 1, n, 4, K * m)
    # on the road while a plan may still hold it there: the lowest position any increments within
    # +-max_delta_r give (positions grow with every increment) has not passed the route's end
    lowest = x[:, :, 0] - cfg.max_delta_r * np.abs(G[:, :, 0, :]).sum(axis=-1)
    return WindowPrediction(idx, tuned, t, x, G, block, K, per * h, per, lowest < length)


def _sample_model(cfg: CAVConfig, pred_local: np.ndarray) -> tuple[np.ndarray, ...]:
    """One decision sample of the plant, exactly: ``n_sub`` physics steps of the group model
    with the coupling ``pred_local`` on.  Returns A_h = A_d^n (4n, 4n), the weights
    W_m = A_d^(n-1-m) B_d (n_sub, 4n, 2n) of the set-point at physics step m, B_h = sum W_m
    (for a set-point held over the sample) and E_h = sum A_d^(n-1-m) E_d."""
    Ad, Bd, Ed = group_discrete(cfg.vehicle, pred_local, cfg.dt)
    n_sub = cfg.substeps
    W = np.empty((n_sub,) + Bd.shape)
    Eh = np.zeros(Ed.shape)
    power = np.eye(Ad.shape[0])
    for m in range(n_sub - 1, -1, -1):
        W[m] = power @ Bd
        Eh += power @ Ed
        power = Ad @ power
    return power, W, W.sum(axis=0), Eh


@functools.lru_cache(maxsize=16)
def route_lengths(intersection: IntersectionConfig) -> np.ndarray:
    """(R,) total length [m] of every route (approach, box, exit): past it a vehicle has left."""
    out = Intersection(intersection).table[:, C_LTOT].copy()
    out.setflags(write=False)
    return out
