r"""Route-aware features of a vehicle's situation: its most urgent braking-distance barrier in the
virtual lanes of the CBF-QP, on its own route and on the routes that cross or merge with it.

The K-nearest-neighbour observation (:mod:`cavenv.observations`) says where the other cars are,
not which of them a vehicle must yield to: at a crossing that is decided by the reservation
order, and whether a car ahead is a danger depends on both speeds and the braking limit.  These
features give a learned set-point law h(X_j) of (18) (:mod:`cavftc.controllers.learned`) the quantities
the CBF-QP's constraints are made of (:mod:`cavftc.controllers.cbf_qp`, "Virtual lanes", "Order",
"Barrier"): for every engaged pair (follower f, leader l) in a virtual lane, the leader being the
car reserved earlier at the pair's reference point (or a wreck),

.. math::

    h = \max\Big(u_l - u_f - G_{fl} - \big(\tfrac{\dot p_f^2}{2 b_f} - \tfrac{\dot p_l^2}{2 b_l}\big)_+,\
        z^{lo}_{fl} - u_f - \tfrac{\dot p_f^2}{2 b_f}\Big)\ [m],\qquad
    \psi = \dot h_0 + \alpha h\ [m/s],

with :math:`\dot h_0` its time derivative at Delta r = 0 (the leader braking at b_l); the pair with
the smallest :math:`\psi` is the one the CBF-QP's condition :math:`\dot h \ge -\alpha h` binds
first.  Per vehicle as a follower, for the group ``own`` (leader on the same route) and the group
``cross`` (leader on a route that crosses, merges or diverges), of that most urgent pair:

=====  ==========  ============================================================  ======
index  name        meaning                                                       unit
=====  ==========  ============================================================  ======
0      engaged     1 if the vehicle follows anyone in the group                  --
1      h           the barrier h (clipped to [-50, 100])                         m
2      h_dot0      its derivative at Delta r = 0 (clipped to [-30, 30])          m/s
3      dh_da       the coefficient of the follower's acceleration in h_dot       s
4      zone        1 where the stop-before-the-zone barrier is the larger        --
5      wreck       1 if the leader is a crashed car on the road                  --
6      v_leader    the leader's speed                                            m/s
=====  ==========  ============================================================  ======

indices 0-6 for ``own``, 7-13 for ``cross``; zeros where a vehicle follows nobody (and for
vehicles not driving or not heard).  :data:`FEATURE_SCALE` gives O(1) scales.  The features are
computed from the coordinator's view (:class:`~cavenv.controller.ControllerInput`, received
states and fault estimates) by :meth:`cavftc.controllers.cbf_qp.CBFSafetyFilter.engaged_rows`, with its
order locks: a :class:`RouteFeatures` instance is stateful over an episode, like the filter.
"""

from __future__ import annotations

import numpy as np

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput

from .cbf_qp import CBFSafetyFilter

__all__ = ["FEATURE_NAMES", "FEATURE_SCALE", "N_FEATURES", "RouteFeatures"]

_PER_GROUP = ("engaged", "h", "h_dot0", "dh_da", "zone", "wreck", "v_leader")
FEATURE_NAMES = tuple(f"{g}_{name}" for g in ("own", "cross") for name in _PER_GROUP)
N_FEATURES = len(FEATURE_NAMES)
FEATURE_SCALE = np.array([1.0, 20.0, 10.0, 2.0, 1.0, 1.0, 15.0] * 2)  # [-, m, m/s, s, -, -, m/s]
H_CLIP, H_DOT_CLIP = (-50.0, 100.0), (-30.0, 30.0)


class RouteFeatures:
    """(N, :data:`N_FEATURES`) route features of every vehicle (module docstring); call :meth:`reset`
    at the start of each episode, then once per decision step with the controller's view."""

    def __init__(self, cbf: CBFSafetyFilter | None = None):
        self.cbf = CBFSafetyFilter() if cbf is None else cbf

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.cbf.reset(config, seed)

    def __call__(self, obs: ControllerInput) -> np.ndarray:
        cbf = self.cbf
        if cbf.cfg is None:
            raise RuntimeError("RouteFeatures: call reset(config) first")
        N = obs.X.shape[0]
        out = np.zeros((N, N_FEATURES))
        heard = obs.active & (np.isfinite(obs.age) if obs.age is not None else True)
        cbf.release_unheard(heard)
        idx = np.flatnonzero(heard)
        if len(idx) == 0:
            return out
        a0 = cbf.accelerations(obs, idx)
        eng = cbf.engaged_rows(obs, idx, a0, cbf.leader_accelerations(obs, idx, a0, np.zeros(len(idx))))
        follower, leader, rows = eng["follower"], eng["leader"], eng["rows"]
        if len(follower) == 0:
            return out
        route = eng["route"]
        psi = rows["h_dot0"] + cbf.alpha * rows["h"]
        cross = route[follower] != route[leader]
        for g, sel in enumerate((np.flatnonzero(~cross), np.flatnonzero(cross))):
            if not len(sel):
                continue
            order = sel[np.lexsort((psi[sel], follower[sel]))]  # by follower, most urgent first
            fs = follower[order]
            first = order[np.r_[True, fs[1:] != fs[:-1]]]
            slot = idx[follower[first]]
            k = len(_PER_GROUP) * g
            out[slot, k] = 1.0
            out[slot, k + 1] = np.clip(rows["h"][first], *H_CLIP)
            out[slot, k + 2] = np.clip(rows["h_dot0"][first], *H_DOT_CLIP)
            out[slot, k + 3] = rows["dh_da"][first]
            out[slot, k + 4] = rows["zone"][first]
            out[slot, k + 5] = leader[first] >= len(idx)
            out[slot, k + 6] = eng["X_leader"][first, 2]
        return out
