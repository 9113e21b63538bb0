r"""The paper's collaborative fault-tolerant controller (16)-(17), in two variants.

When vehicle i has declared a fault (its adaptive observer, :mod:`cavenv.adaptive_observer`),
every healthy vehicle j tunes its longitudinal set-point

.. math::

    r_j = r^*_j + \Delta r_j,\qquad \Delta r_{p,j}(t) = \theta_{j,k}\, \hat f_i(t_k)\, \dot p_j(t_k)
    \ \ (t_k \le t < t_{k+1}),\qquad \Delta r_i = 0,                          \tag{16, 17}

a selector of (17a) that keeps the speed entry of :math:`X_j` (lane changes are not used
at the intersection, so :math:`\Delta r_q = 0`; DESIGN.md note 6).  :math:`\theta_j` is
piecewise constant over K sub-intervals of a receding window :math:`[t, t + T_w]` and is chosen
by minimising the objective (12),

.. math:: J = \int (\tilde x^T\tilde x + \vartheta\,\Delta r^T\Delta r)\,dt,\quad
          \tilde x_j = M - \dot p_j,

on the closed-form prediction of :mod:`controllers.prediction` (the exact discrete group model,
Delta r held over each sub-interval as in Sec. V.C), then :math:`\theta_{j,k} =
\Delta r_{j,k} / (\hat f_i \hat{\dot p}_j(t_k))` from the predicted speeds (logged).  The law
is evaluated on the values the optimiser used, the estimate at the re-optimisation and the
predicted speeds at the start of each sub-interval, so the increment applied over sub-interval
k is exactly the optimised :math:`\Delta r_{j,k}`, held over it (the zero-order hold the
prediction assumes).  *Deviation*: evaluated on the live :math:`\hat f_i(t_k)` and
:math:`\dot p_j(t_k)` instead, the increment would scale with a converging estimate and feed
back the speed it changes (a car pushed ahead goes faster, so it is pushed further), and the
prediction the constraints were checked on would no longer hold; a stopped car has no gain at
all.
It re-optimises every ``reopt_interval`` seconds, when :math:`\hat f_i` has changed by more
than ``reopt_change`` (relative; at most every ``reopt_min_interval``, 0.5 s, while the estimate
converges) and at once
when the set of faulty vehicles changes.

Variants:

* ``paper``: the unconstrained least-squares minimiser of J; if its predicted trajectory
  breaks (6) (distance > delta) or (8) (speed < M), theta = 0 (the paper's switch).
* ``constrained``: J plus an exterior quadratic penalty on the predicted speeds above M and on
  footprints coming closer than ``margin`` (each car covered by 3 circles; a pair may come as
  close as the reservation planned it), minimised as a bounded nonlinear least squares within
  the bounds on Delta r.  This keeps the safe distance, and the car bodies apart, where the
  switch cannot.

**Supervisor** (``constrained``).  Every re-optimisation compares plans on the same prediction,
which runs ``tail`` seconds past the window with the last block held (so that a plan cannot
leave a conflict just beyond its window).  A plan's rows are the speed rooms
:math:`M - \dot p` of the vehicles [m/s] and the gap margins :math:`d - d_{ref}` of the
footprint covers [m] (every pair that can meet, every sample, :meth:`_pair_references`), and
the speeds themselves (:math:`\dot p \ge 0`: the linear prediction holds only while the
plant's speed floor does not act; a plan that would stop a car and "reverse" it is not
predicted right, and used to be accepted); its
*shortfall* is the sum of the squared negative rows (the penalty's measure).  The fallback z_fb
is whichever of two plans has the smaller shortfall: the status quo z_keep (the plan applied
now, continued: its blocks still ahead, then its last block held; the receding-horizon
fallback, predicted feasible when it was accepted) and the nominal set-points z = 0.  Applied
is the first of

.. math:: z_{fb} + \alpha\,(z^{opt} - z_{fb}),\qquad \alpha = 1, \tfrac12, \tfrac14,

that is feasible (every row at least :math:`-\epsilon`, :math:`\epsilon` = ``ACCEPT_TOL``, the
one tolerance the penalty loop also stops at), or else

* brings no pair of footprint covers closer than touching (+ 0.1 m) where z_fb keeps them
  apart, nor closer than z_fb where it does not (each row, within :math:`\epsilon`): a plan
  may eat into the clearance ``margin`` to win elsewhere, never into contact; and
* has no larger shortfall than z_fb;

and z_fb itself if none is.  The status quo matters: once the FTC has moved cars, z = 0 is a
jump of the set-point by up to ``max_delta_r`` and not the nominal run any more.  The rule holds
in the prediction, which is the plant's own model (exact without noise, drag and channel
effects: :mod:`controllers.prediction`) with the fault estimates held over the window; while an
estimate converges, the 25 % re-optimisation rule (``reopt_change``) replans.

Several faulty vehicles: all are excluded from tuning (17b) and all their estimates enter the
prediction; the law uses the estimate of the largest fault as :math:`\hat f_i`.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit
from threadpoolctl import ThreadpoolController

from cavenv.config import CAVConfig, IntersectionConfig
from cavenv.controller import ControllerInput
from cavenv.geometry import C_LTOT, Intersection, route_pose
from cavenv.schedule import profile_eval

from .prediction import WindowPrediction, predict_window

VARIANTS = ("paper", "constrained")
# one tolerance [m, m/s] for "feasible": where the penalty loop stops and what the supervisor accepts
ACCEPT_TOL = 0.01


@functools.lru_cache(maxsize=1)
def _blas() -> ThreadpoolController:
    """The process's BLAS pools: the optimiser's dense solves are small (tens of unknowns), so
    extra BLAS threads only cost (9-20 s against 1.5 s per episode on a loaded 2-core machine)."""
    return ThreadpoolController()


class CollaborativeFTC:
    """Collaborative FTC of (16)-(17) with theta optimised on (12) (module docstring).

    :param variant: ``"paper"`` (theta = 0 when the constraints fail) or ``"constrained"``.
    :param window: receding window T_w [s].
    :param n_blocks: K sub-intervals with constant theta.
    :param reopt_interval: re-optimise at least this often [s].
    :param reopt_change: re-optimise when f_hat changes by more than this share,
    :param reopt_min_interval: but not more often than this [s].
    :param margin: clearance [m] kept between the footprint covers of two cars.
    :param speed_stride: every how many prediction samples the speed constraint is imposed.
    :param penalty: weight [1/(m^2 s)] of the squared constraint violations (``constrained``).
    :param tail: the prediction (J, constraints, supervisor) goes on this long [s] after the
        window with the last block held: a plan must not leave a conflict just past its window.
    """

    def __init__(self, variant: str = "constrained", window: float = 10.0, n_blocks: int = 5,
                 reopt_interval: float = 2.0, reopt_change: float = 0.25, margin: float = 1.0,
                 speed_stride: int = 1, penalty: float = 1e3, reopt_min_interval: float = 0.5,
                 tail: float = 5.0):
        if variant not in VARIANTS:
            raise ValueError(f"variant: {variant!r} is not one of {list(VARIANTS)}")
        if window <= 0 or n_blocks < 1 or reopt_interval <= 0 or reopt_change <= 0 or margin < 0 \
                or speed_stride < 1 or reopt_min_interval < 0 or tail < 0:
            raise ValueError("window, reopt_interval, reopt_change must be > 0, n_blocks and speed_stride >= 1, "
                             f"margin >= 0; got window={window}, n_blocks={n_blocks}, "
                             f"reopt_interval={reopt_interval}, reopt_change={reopt_change}, margin={margin}, "
                             f"speed_stride={speed_stride}, tail={tail} (>= 0)")
        self.variant = variant
        self.name = "ftc" if variant == "constrained" else "ftc_paper"
        self.window, self.n_blocks = window, n_blocks
        self.reopt_interval, self.reopt_change = reopt_interval, reopt_change
        self.reopt_min_interval = reopt_min_interval
        self.margin, self.speed_stride = margin, speed_stride
        self.penalty, self.tail = penalty, tail
        self.cfg: CAVConfig | None = None
        self.log: list[dict] = []

    # ------------------------------------------------------------------ Controller API
    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.cfg = config
        self._bound = config.max_delta_r
        self.inter = Intersection(config.intersection)
        self._can_meet = routes_can_meet(config.intersection, config.vehicle.width + 0.5)
        self._plan: np.ndarray | None = None    # (K, N) the increments [m] of the accepted plan
        self._t_opt = -np.inf
        self._f_opt = 0.0
        self._faulty_opt: tuple = ()
        self._block = -1
        self._block_dt = self.window / self.n_blocks
        self._hold = np.zeros(config.max_vehicles)
        self.log = []

    def act(self, obs: ControllerInput) -> np.ndarray:
        if self.cfg is None:
            raise RuntimeError("CollaborativeFTC.act() before reset()")
        N = obs.X.shape[0]
        dr = np.zeros((N, 2))
        # a declared fault stays declared, also after the faulty vehicle has left: the healthy
        # vehicles it displaced keep their tuning (re-optimised without it) instead of jumping
        # back to a stale r*
        faulty = obs.detected.copy()
        if not faulty.any():
            self._plan = None
            self._hold[:] = 0.0
            return dr  # (17): no fault declared, no tuning: exactly zero
        primary = int(np.flatnonzero(faulty)[np.argmax(np.abs(obs.f_hat[faulty]))])
        f = float(obs.f_hat[primary])
        key = tuple(np.flatnonzero(faulty))
        since = obs.t - self._t_opt
        changed = (abs(f - self._f_opt) > self.reopt_change * max(abs(self._f_opt), 1e-3)
                   and since >= self.reopt_min_interval - 1e-9)
        stale = (self._plan is None or since >= self.reopt_interval - 1e-9 or changed or key != self._faulty_opt)
        if stale:
            with _blas().limit(limits=1, user_api="blas"):
                self._optimise(obs, faulty, f)
            self._t_opt, self._f_opt, self._faulty_opt = obs.t, f, key
            self._block = -1
        k = int((obs.t - self._t_opt + 1e-9) // self._block_dt)
        if k != self._block:  # a new sub-interval: theta f_hat X_j, held over it (Sec. V.C)
            self._block = k
            self._hold[:] = 0.0
            if k < self.n_blocks:
                healthy = obs.active & ~faulty
                self._hold[healthy] = self._plan[k, healthy]
        dr[:, 0] = np.where(obs.active & ~faulty, self._hold, 0.0)
        return np.clip(dr, -self._bound, self._bound)

    # ------------------------------------------------------------------ optimisation
    def _optimise(self, obs: ControllerInput, faulty: np.ndarray, f: float) -> None:
        cfg = self.cfg
        P = predict_window(cfg, obs.t, obs.X, obs.active, obs.pred, obs.plan, obs.f_hat, faulty,
                           self.window, self.n_blocks, route=obs.route, tail=self.tail)
        self._block_dt = P.block_dt
        if len(P.tuned) == 0:
            self._plan = np.zeros((self.n_blocks, obs.X.shape[0]))
            return
        if self.variant == "paper":
            z_ls = self._least_squares(P)
            ok = self._constraints_hold(P, z_ls, obs.route)
            z = z_ls if ok else np.zeros_like(z_ls)
            info = {"switch_on": bool(ok)}
        else:
            z, info = self._constrained(P, obs, self._status_quo(obs.t, P))
        Z = z.reshape(self.n_blocks, len(P.tuned))
        self._plan = np.zeros((self.n_blocks, obs.X.shape[0]))
        self._plan[:, P.idx[P.tuned]] = Z
        # the paper's gains of (17a), theta = Delta r / (f_hat p_dot) at each block start (reported;
        # NaN where the car is nearly stopped and (17a) has no gain: its increment applies as planned)
        speed = P.states(z)[np.arange(self.n_blocks) * P.per][:, P.tuned, 2]
        theta = np.where(np.abs(speed) > 0.5, Z / np.where(np.abs(speed) > 0.5, f * speed, 1.0), np.nan)
        self.log.append({"t": obs.t, "f_hat": f, "theta": theta, "J_pred": self._J(P, z),
                         "J_pred_zero": self._J(P, 0 * z), **info})

    def _status_quo(self, t: float, P: WindowPrediction) -> np.ndarray:
        """The plan applied now, continued: the blocks of the last accepted plan that are still
        ahead (shifted to start now), its last block held after them; stacked like z.  The
        receding-horizon fallback: it was predicted feasible when it was accepted."""
        K = self.n_blocks
        if self._plan is None:
            return np.zeros(K * len(P.tuned))
        shift = int((t - self._t_opt + 1e-9) // self._block_dt)
        rows = np.minimum(np.arange(K) + shift, K - 1)
        return self._plan[rows][:, P.idx[P.tuned]].ravel()

    def _weights(self, P: WindowPrediction) -> tuple[float, np.ndarray]:
        """The sample length h [s] and the weight vartheta x (time each entry of z is held) of
        every entry of z in J (the last block also holds over the tail)."""
        h = self.cfg.decision_dt
        held = np.bincount(P.block[:-1], minlength=self.n_blocks) * h
        return h, np.repeat(self.cfg.reward.setpoint_weight * held, len(P.tuned))

    def _J(self, P: WindowPrediction, z: np.ndarray) -> float:
        """J of (12) over the window [m^2/s] for stacked increments z."""
        h, w = self._weights(P)
        e = self.cfg.speed_limit - P.states(z)[1:, :, 2]
        return float(h * np.sum(e ** 2) + np.sum(w * z ** 2))

    def _least_squares(self, P: WindowPrediction) -> np.ndarray:
        """Unconstrained minimiser of J: the normal equations (h Gv^T Gv + w I) z = h Gv^T e0."""
        h, w = self._weights(P)
        Gv = P.G[1:, :, 2, :].reshape(-1, P.G.shape[-1])
        e0 = (self.cfg.speed_limit - P.x_nom[1:, :, 2]).ravel()
        z = np.linalg.solve(h * Gv.T @ Gv + np.diag(w), h * Gv.T @ e0)
        return np.clip(z, -self._bound, self._bound)

    def _poses(self, P: WindowPrediction, X: np.ndarray, route: np.ndarray) -> np.ndarray:
        return self.inter.poses(np.broadcast_to(route[P.idx], X.shape[:2]), X[..., 0], X[..., 1])

    def _constraints_hold(self, P: WindowPrediction, z: np.ndarray, route: np.ndarray) -> bool:
        """The paper's check: (6) distance > delta for every pair, (8) speed < M (+ tolerance)."""
        cfg = self.cfg
        X = P.states(z)
        if np.any(X[1:, P.tuned, 2] > cfg.speed_limit + cfg.speed_tolerance):
            return False
        xy = self._poses(P, X, route)[..., :2]
        d = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
        n = len(P.idx)
        d[:, np.arange(n), np.arange(n)] = np.inf
        return bool(np.all(d > cfg.delta))

    def _circles(self):
        """Offsets [m] along the heading and radius [m] of the 3 circles covering a footprint."""
        v = self.cfg.vehicle
        offsets = np.array([-v.length / 3.0, 0.0, v.length / 3.0])
        return offsets, float(np.hypot(v.length / 6.0, v.width / 2.0))

    def _pair_references(self, P: WindowPrediction, obs: ControllerInput):
        """Pair-samples to keep apart and their references (see :meth:`_constrained`).

        Every pair of predicted (driving) vehicles at every sample while both are on their
        routes, except pairs whose routes never come within a car width + 0.5 m of each other (parallel lanes: with
        Delta r_q = 0 they cannot meet whatever the timing), and for each of the 3 x 3 circle pairs of their
        footprint covers the reference ``max(min(2 r + margin, planned distance - 0.1 m), 2 r + 0.1 m)``.
        """
        n = len(P.idx)
        plan_p = np.array([[profile_eval(obs.plan[g], t)[0] for g in P.idx] for t in P.t])
        ia, ib = np.triu_indices(n, 1)
        ra, rb = obs.route[P.idx[ia]], obs.route[P.idx[ib]]
        sel = self._can_meet[ra, rb][None] & P.on_road[:, ia] & P.on_road[:, ib]  # a car that left is gone
        sel[0] = False
        s_idx, p_idx = np.nonzero(sel)
        rows = np.repeat(np.arange(len(s_idx)), 9)
        k = np.tile(np.arange(9), len(s_idx))
        a, b, s, ca, cb = ia[p_idx][rows], ib[p_idx][rows], s_idx[rows], k // 3, k % 3
        offsets, radius = self._circles()
        d_plan = _circle_gaps(self.inter.table, np.ascontiguousarray(obs.route[P.idx]), plan_p, offsets,
                              a, b, s, ca, cb)[0]
        # a pass the plan made closer than the margin stays allowed, but never closer than the
        # circles touching (+ 0.1 m): that keeps the car bodies apart in any relative pose
        ref = np.maximum(np.minimum(2.0 * radius + self.margin, d_plan - 0.1), 2.0 * radius + 0.1)
        return a, b, s, ca, cb, ref

    def _constrained(self, P: WindowPrediction, obs: ControllerInput, z_keep: np.ndarray):
        """min J + rho (sum max(0, ref - d)^2 + sum max(0, v - M)^2) within the bounds on z,
        then the supervisor of the module docstring.

        ``d`` are the distances between the circles of the footprint covers (3 circles of radius
        r per car) of every pair-sample of :meth:`_pair_references`: keeping every circle pair
        ``2 r + margin`` apart keeps the car bodies apart, and so the centres more than delta.
        An exterior quadratic penalty rather than hard constraints: it stays well posed when the
        fault has already eaten into a gap that no set-point change can restore at once.  J and
        the penalties are sums of squares, so the problem is solved as a bounded nonlinear least
        squares (:func:`_levenberg_marquardt`) started from the status quo ``z_keep``,
        constraining the pair-samples that come within 5 m (growing that set with what the
        solution brings near) and raising the penalty until the predicted violations are below
        ``ACCEPT_TOL``.
        """
        cfg = self.cfg
        a_all, b_all, s_all, ca_all, cb_all, ref_all = self._pair_references(P, obs)
        h, w = self._weights(P)
        Gp, Gv = P.G[:, :, 0, :], P.G[:, :, 2, :]
        stride = np.arange(1, len(P.t), self.speed_stride)
        # speed rows of every predicted vehicle on the road (a faulty car's too, which the others
        # change through the coupling): M - p_dot >= 0 (8), and p_dot >= 0, so that the plant's
        # speed floor (a car braked to a stop stays there) never acts inside the linear prediction
        Gv_s = Gv[stride].reshape(-1, Gv.shape[-1])
        Gs = np.vstack([Gv_s, -Gv_s])
        v_nom = np.where(P.on_road[stride], P.x_nom[stride][:, :, 2], np.nan).ravel()
        v_room = np.nan_to_num(np.concatenate([cfg.speed_limit - v_nom, v_nom]), nan=np.inf)
        # J = |e0 - Jv z|^2 + z^T W z = |U z - c|^2 + const with U^T U = Jv^T Jv + W: a small
        # residual instead of one per predicted speed keeps the least-squares steps cheap
        Jv = np.sqrt(h) * Gv[1:].reshape(-1, Gv.shape[-1])
        e0 = np.sqrt(h) * (cfg.speed_limit - P.x_nom[1:, :, 2]).ravel()
        nz = Gv.shape[-1]
        Lc = np.linalg.cholesky(Jv.T @ Jv + np.diag(w))
        U, c = Lc.T, np.linalg.solve(Lc, Jv.T @ e0)
        rho = [self.penalty]
        sel = [np.zeros(len(ref_all), dtype=bool)]

        route_idx = np.ascontiguousarray(obs.route[P.idx])
        table = self.inter.table
        offsets, _ = self._circles()
        p_nom = np.ascontiguousarray(P.x_nom[:, :, 0])

        def distances(z, mask):
            """Circle-pair distances [m] of the masked entries, their offsets and both headings."""
            p = p_nom + Gp @ z
            return _circle_gaps(table, route_idx, p, offsets, a_all[mask], b_all[mask], s_all[mask], ca_all[mask],
                                cb_all[mask])

        # residuals and Jacobian keep only the violated rows (the others are 0 in both), of the
        # same masks: both are evaluated at the same z by the solver
        last: list = [None, None]  # the solver asks for the Jacobian where it just took residuals

        def active_rows(z):
            key = (z.tobytes(), rho[0], sel[0].tobytes())
            if last[0] != key:
                m_ = sel[0]
                gaps = distances(z, m_)
                speed = Gs @ z - v_room
                last[:] = key, (m_, gaps, speed > 0.0, (ref_all[m_] - gaps[0]) > 0.0, speed)
            return last[1]

        def residuals(z):
            m_, (d, *_), over, short, speed = active_rows(z)
            return np.concatenate([U @ z - c, np.sqrt(rho[0]) * speed[over],
                                   np.sqrt(rho[0]) * (ref_all[m_][short] - d[short])])

        def jacobian(z):
            m_, (d, dx, dy, ha, hb), over, short, _ = active_rows(z)
            a, b, s = a_all[m_][short], b_all[m_][short], s_all[m_][short]
            d, dx, dy, ha, hb = d[short], dx[short], dy[short], ha[short], hb[short]
            dd = np.maximum(d, 1e-9)
            # circle centres move with p along the heading (curvature neglected: Gauss-Newton)
            ta = (dx * np.cos(ha) + dy * np.sin(ha)) / dd
            tb = (dx * np.cos(hb) + dy * np.sin(hb)) / dd
            dd_dz = ta[:, None] * Gp[s, a] - tb[:, None] * Gp[s, b]
            return np.vstack([U, np.sqrt(rho[0]) * Gs[over], -np.sqrt(rho[0]) * dd_dz])

        everything = np.ones(len(ref_all), dtype=bool)
        n_speed = len(v_room)

        def rows(z):
            """Every constraint's margin: speed rooms [m/s], then circle pair-samples [m]."""
            return np.concatenate([v_room - Gs @ z, distances(z, everything)[0] - ref_all])

        def margins(z):
            """Smallest speed room [m/s] and the margin of every circle pair-sample [m]."""
            r = rows(z)
            return r[:n_speed].min(initial=np.inf), r[n_speed:]

        def shortfall(r):
            """Squared violations summed (the penalty's measure of a plan)."""
            return float(np.sum(np.minimum(r, 0.0) ** 2))

        touch = 2.0 * self._circles()[1] + 0.1 - ref_all  # circles touching (+ 0.1 m), as a margin row

        def acceptable(r, r_fb):
            """Feasible; or no pair closer than touching where the fallback keeps it apart (nor
            closer than the fallback where it does not) and no larger squared shortfall."""
            if np.all(r >= -ACCEPT_TOL):
                return True
            gap, gap_fb = r[n_speed:], r_fb[n_speed:]
            return bool(np.all(gap >= np.minimum(gap_fb, touch) - ACCEPT_TOL)) and shortfall(r) <= shortfall(r_fb)

        m = self._bound
        r_keep, r_zero = rows(z_keep), rows(np.zeros(nz))
        fallback, r_fallback = (z_keep, r_keep) if shortfall(r_keep) <= shortfall(r_zero) else (np.zeros(nz), r_zero)
        z, status = fallback, 0
        sel[0] = margins(fallback)[1] < 5.0
        for _ in range(5):
            z, status = _levenberg_marquardt(residuals, jacobian, z, -m, m)
            v_margin, d_margin = margins(z)
            grown = sel[0] | (d_margin < 5.0)
            if min(v_margin, d_margin.min(initial=np.inf)) >= -ACCEPT_TOL and (grown == sel[0]).all():
                break
            if (grown == sel[0]).all():
                rho[0] *= 10.0
            sel[0] = grown
        # the optimum, else the largest step towards it from the fallback that is acceptable
        for share in (1.0, 0.5, 0.25):
            candidate = fallback + share * (z - fallback)
            r_cand = rows(candidate)
            if acceptable(r_cand, r_fallback):
                break
        else:
            candidate, share, r_cand = fallback, 0.0, r_fallback
        low = {name: float(r.min(initial=np.inf)) for name, r in (("worst_margin", r_cand),
                                                                  ("worst_margin_keep", r_keep),
                                                                  ("worst_margin_zero", r_zero))}
        return candidate, {"solver_status": status, "accepted": share, **low,
                           "n_pair_constraints": int(sel[0].sum()), "penalty": rho[0]}


@functools.lru_cache(maxsize=16)
def routes_can_meet(intersection: IntersectionConfig, clearance: float, step: float = 1.0) -> np.ndarray:
    """(R, R) bool: do the centre lines of two routes come within ``clearance`` [m]?

    Vehicles on routes that never do cannot touch whatever their timing (lateral offsets stay
    0 under this controller), so their pairs need no distance constraint.  Cached per geometry.
    """
    inter = Intersection(intersection)
    pts = []
    for r in range(len(inter.routes)):
        p = np.arange(0.0, inter.table[r, C_LTOT] + step, step)
        pts.append(inter.poses(np.full(p.shape, r), p)[:, :2])
    R = len(pts)
    out = np.zeros((R, R), dtype=bool)
    for a in range(R):
        for b in range(a, R):
            d = np.sqrt(((pts[a][:, None, :] - pts[b][None, :, :]) ** 2).sum(-1)).min()
            out[a, b] = out[b, a] = d < clearance
    out.setflags(write=False)
    return out


def _levenberg_marquardt(residuals, jacobian, z: np.ndarray, lo: float, hi: float,
                         iters: int = 40) -> tuple[np.ndarray, int]:
    """Projected Levenberg-Marquardt for min |residuals(z)|^2 with lo <= z <= hi.

    Steps solve (J^T J + mu (diag(J^T J) + I)) dz = -J^T r on the normal equations (the
    unknowns are few, the residuals many) and are clipped to the bounds; a step is taken only
    if it lowers the cost, else mu grows.  Returns (z, status): 1 converged, 2 stalled, 0 the
    iteration limit.
    """
    r = residuals(z)
    cost = float(r @ r)
    mu = 1e-3
    for _ in range(iters):
        J = jacobian(z)
        H, g = J.T @ J, J.T @ r
        while True:
            dz = np.linalg.solve(H + mu * (np.diag(np.diag(H)) + np.eye(len(z))), -g)
            z_new = np.clip(z + dz, lo, hi)
            r_new = residuals(z_new)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                break
            mu *= 4.0
            if mu > 1e10:
                return z, 2
        converged = cost - c_new <= 1e-9 * cost or np.max(np.abs(z_new - z)) < 1e-6
        z, r, cost = z_new, r_new, c_new
        mu = max(mu / 3.0, 1e-9)
        if converged:
            return z, 1
    return z, 0


@njit(cache=True)
def _circle_gaps(table, route, p, offsets, a, b, s, ca, cb):
    """Distances between circle ``ca`` of vehicle a and circle ``cb`` of vehicle b at sample s.

    ``p`` (S+1, n) predicted positions [m] along the routes ``route`` (n,).  Returns the
    distances, their x and y components (a minus b) and the two headings [rad].
    """
    S1, n = p.shape
    pose = np.empty((S1, n, 3))
    need = np.zeros((S1, n), dtype=np.bool_)
    for k in range(a.shape[0]):
        need[s[k], a[k]] = True
        need[s[k], b[k]] = True
    for t in range(S1):
        for v in range(n):
            if need[t, v]:
                x, y, h = route_pose(table, route[v], p[t, v], 0.0)
                pose[t, v, 0], pose[t, v, 1], pose[t, v, 2] = x, y, h
    m = a.shape[0]
    d, dx, dy, ha, hb = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for k in range(m):
        pa, pb = pose[s[k], a[k]], pose[s[k], b[k]]
        oa, ob = offsets[ca[k]], offsets[cb[k]]
        dx[k] = pa[0] + oa * np.cos(pa[2]) - pb[0] - ob * np.cos(pb[2])
        dy[k] = pa[1] + oa * np.sin(pa[2]) - pb[1] - ob * np.sin(pb[2])
        d[k] = np.sqrt(dx[k] * dx[k] + dy[k] * dy[k])
        ha[k], hb[k] = pa[2], pb[2]
    return d, dx, dy, ha, hb
