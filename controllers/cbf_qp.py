r"""A control-barrier-function QP safety filter on the set-points, with braking-distance barriers in
order-aware virtual lanes, for the plant with physical limits (:mod:`cavenv.vehicle_limits`).

At every decision instant :math:`t_k` the filter solves one quadratic program over the
longitudinal set-point increments :math:`\Delta r_{p,i}` [m] of the tuned vehicles (every driving
vehicle it has heard from; with ``tune_faulty=False`` except those that have declared a fault, as
(17b) does for the FTC) and non-negative slacks, :math:`s_{fl}` [m/s] of the lane rows and
:math:`s_{v,i}` [m/s^2] of the speed rows:

.. math::

    \min_{\Delta r, s}\ \sum_i (\Delta r_{p,i} - \Delta r^{nom}_{p,i})^2
        + \rho \sum_{\text{lane rows}} s_{fl}^2 + \rho_v \sum_i s_{v,i}^2 + \rho_1 \sum s

subject to the lane rows, the speed rows and the bounds below; the result
:math:`\Delta r = (\Delta r_p, \Delta r^{nom}_q)` is held over ``decision_dt`` = :math:`\Delta t`
(zero-order hold, as every controller's output).  :math:`\Delta r^{nom} = 0` (the nominal
controller) unless a ``nominal`` controller is given, whose output is then filtered.

**Model** (the paper's (2), :mod:`cavenv.group_model`, with the limits of
:mod:`cavenv.vehicle_limits`, the nonlinearity :math:`\aleph` of (22)).  Along its route vehicle i
has :math:`X_i = [p_i, q_i, \dot p_i, \dot q_i]` ([m], [m], [m/s], [m/s]); its loop commands

.. math::

    a_i = a^0_i + k_p \Delta r_{p,i}\ [m/s^2],\qquad
    a^0_i = k_p (r^*_{p,i} - p_i) - k_d \dot p_i + k_c (\dot p_{j(i)} - \dot p_i) + \hat f_i,

with r* the nominal set-point at :math:`t_k` (``ControllerInput.r_nominal``, its coupling
feedforward included), the coupling term while the same-lane predecessor j(i) drives (and, on a
lossy channel, while its newest message is younger than ``channel.max_age``), and
:math:`\hat f_i` [m/s^2] the fault estimate the vehicle broadcasts (not the true fault); the states
are the received ones (``ControllerInput.X``).  The plant applies
:math:`\ddot p_i = \mathrm{sat}_{[-b_{max}, a_{max}]}(a_i + f_i - \hat f_i)` and its governor
holds :math:`0 \le \dot p_i \le M` (:math:`a_{max}` = ``vehicle.max_accel``, :math:`b_{max}` =
``vehicle.max_brake`` [m/s^2], M = ``speed_limit`` [m/s]).

**Bounds** (with ``vehicle.limits`` on), for each tuned vehicle, through the loop of (2):

.. math::

    -b_{max} \le a^0_i + k_p \Delta r_{p,i} \le a_{max},\qquad |\Delta r_{p,i}| \le \text{max\_delta\_r},

i.e. :math:`\Delta r_{p,i} \in [\max(-R, (-b_{max} - a^0_i)/k_p),\ \min(R, (a_{max} - a^0_i)/k_p)]`
[m] with R = ``max_delta_r``: the filter never asks for an acceleration the plant cannot apply.
Where the box of R cannot reach the plant's range (a car so far behind its plan that even
:math:`\Delta r = -R` commands more than :math:`a_{max}`, e.g. after more than (R - (k_d/k_p) M) /
M of standing behind a stopped car: about 73 s at R = 1000 m) the range is projected into the box
(:math:`\Delta r = \mp R`, the nearest the filter can ask for) and counted (``bound_clipped``); the
car then accelerates whatever the filter does: the set-point authority is exhausted.  With
``vehicle.limits`` off only the box applies.

**Sampling.**  The increment is held over :math:`\Delta t` while the loop's command drifts:
:math:`\dot a_i = k_p(\dot r^*_{p,i} - \dot p_i) - k_d a_i` (coupling and estimate held), with
:math:`\dot r^* \le M`.  The rows use the mean command over the hold, bounded by

.. math::

    \bar a_i = c\, a_i + \tfrac{\Delta t}{2} k_p (M - \dot p_i),\qquad c = 1 - \tfrac{\Delta t}{2} k_d,

(linear in :math:`\Delta r_{p,i}`, coefficient :math:`c k_p`), and the braking the barrier plans
for the follower is the mean deceleration over a hold that starts at the bound :math:`-b_{max}`,

.. math::

    b_f = b_{max} - \tfrac{\Delta t}{2}(k_p M + k_d b_{max})\ [m/s^2]

(7.43 m/s^2 at the defaults; at least :math:`b_{max}/2`), so that the row asking for it is
feasible within the bound at every speed.  The derivative is evaluated at the speed
:math:`\bar v_f = \dot p_f + a_{max} \Delta t` [m/s], the largest the follower can reach before
the next decision (a bound on :math:`\dot h` over the hold; without it a stopped follower, whose
barrier has no relative degree at :math:`\dot p_f = 0`, would creep into the gap).

**Virtual lanes** (virtual vehicle mapping; the route-pair geometry of :mod:`cavenv.route_pairs`,
shared with the FTC and the signal plan).  Each footprint (L x W, ``config.vehicle``) is covered
by ``n_circles`` = n circles of radius :math:`\varrho`; two footprints touch when two circles are
closer than :math:`D = 2\varrho + \text{margin}` [m] (n = 3, 5 m x 1.8 m: 2.45 m + 0.5 m, the
shared geometry at the defaults).  For every ordered pair of routes (a, b) that geometry gives the
reference points :math:`c_{ab}`, :math:`c_{ba}` [m] where their centre lines meet, the
virtual-lane coordinates :math:`u_a = p_a - c_{ab}`, :math:`u_b = p_b - c_{ba}` [m], the gap
:math:`G_{ab}` [m] beyond which a car on a following one on b cannot touch it (for one route
:math:`G = 2L/3 + D` on the straights, 6.3 m; for crossing straights about L + W + margin), and
the zone :math:`[z^{lo}_{ab}, z^{hi}_{ab}]` of a along which the two can touch; routes whose covers
never touch (opposite lanes 3.5 m apart) have none.

**Order.**  Of a pair (i, j) of heard vehicles on such routes, the one reserved *earlier* at the
reference point (its planned time there, :func:`cavenv.schedule.time_to_reach` of its reserved
profile ``ControllerInput.plan``) is the leader l, the other the follower f.  The order is
decided when the pair engages and then held (locked) until it disengages; it is flipped at that
moment only when the plan order's lane barrier is already violated (:math:`h_{lane} < 0`) and the
flipped one holds: the planned leader has fallen behind (a fault, a stop) far enough that the
planned follower is a full gap (and its braking distance) ahead of it and goes first.  A *wreck*
(``ControllerInput.wrecks``, a crashed car standing on the road) leads every car relevant to it
that is not already a full gap :math:`G` past it in their virtual lane (speed 0, acceleration 0).

**Barrier** (braking distance, as in CBF adaptive cruise control, Ames et al. 2014; relative
degree one in :math:`\Delta r` through the loop of (2)), one row per engaged ordered pair, carried
by the follower only.  With the follower's planned braking :math:`b_f` and the leader's
:math:`b_l = b_{max}` (on the unlimited plant :math:`\max(b_{max}, a_e)`, :math:`a_e` =
``vehicle.emergency_decel``, a stop fault's braking), :math:`b_l \ge b_f`:

.. math::

    \varphi = \frac{\dot p_f^2}{2 b_f} - \frac{\dot p_l^2}{2 b_l}\ [m],\qquad
    h_{lane} = u_l - u_f - G_{fl} - \varphi_+\ [m],

    h_{zone} = z^{lo}_{fl} - 0.25 - u_f - \frac{\dot p_f^2}{2 b_f}\ [m]\ \text{(two routes only)},
    \qquad h = \max(h_{lane}, h_{zone}).

:math:`h_{lane} \ge 0` says: if the leader brakes at :math:`b_l` from now on (its stopping point
:math:`S_l = u_l + \dot p_l^2/2b_l`) and the follower at :math:`b_f`
(:math:`S_f = u_f + \dot p_f^2/2b_f`), the two stay a gap G apart in the virtual lane at every
instant (for :math:`b_l \ge b_f` the closest approach is now or at the follower's standstill:
:math:`\min_t (u_l - u_f) = u_l - u_f - \varphi_+`).  :math:`h_{zone} \ge 0` says the follower
can still stop, at :math:`b_f`, before its zone (0.25 m: the geometry's sampling): the pair then
cannot touch whatever the leader does.  The follower is safe while either holds.  Derivatives
[m/s] (:math:`a_f, a_l` the accelerations):

.. math::

    \dot h_{lane} = \dot p_l - \dot p_f - \frac{\dot p_f}{b_f} a_f + \frac{\dot p_l}{b_l} a_l
    \ \ (\varphi > 0),\qquad \dot h_{lane} = \dot p_l - \dot p_f \ge 0\ \ (\varphi \le 0),

    \dot h_{zone} = -\dot p_f - \frac{\dot p_f}{b_f} a_f .

The row imposes :math:`\dot h + \alpha h \ge -s_{fl}` on the larger of the two (:math:`\alpha` =
``alpha`` [1/s]) with :math:`a_f = \bar a_f` (Sampling) and :math:`\dot p_f \to \bar v_f` in the
derivative:

.. math::

    -\frac{\bar v_f}{b_f} c k_p \Delta r_{p,f} + s_{fl} \ge -\Big(\dot h_0 + \alpha h\Big),\qquad
    \dot h_0 = \dot h\big|_{a_f = \bar a^0_f},

a row of Jacobian :math:`\partial/\partial \Delta r_{p,f} = -\bar v_f c k_p / b_f` [1/s] (m/s
per m) (0 in the branch :math:`\varphi \le 0`, where h does not depend on the input and
:math:`\dot h \ge 0`).  The leader's acceleration :math:`a_l`: with ``leader_brake`` (the
default) the worst case :math:`a_l = -b_l` (it may brake at any instant, a ``stop`` fault before
it is declared included), so :math:`\dot h_{lane} = -\dot p_f (1 + a_f/b_f)` in the
braking branch; otherwise the model's
:math:`a^0_l + k_p \Delta r^{fix}_l` (its increment applied at the last decision if tuned, its
nominal one if not) within :math:`[-b_l, a_{max}]`, not above 0 at the governor
(:math:`\dot p_l \ge M`) or for a car that declared a fault, not below the speed floor
:math:`-\dot p_l/\Delta t`.  A wreck and a stopped leader (:math:`\dot p_l = 0`) enter with
:math:`\dot p_l = 0`: a fixed point of the virtual lane.

**Invariance.**  For any leader with :math:`a_l \ge -b_l` (the plant's limit) and the follower
braking at :math:`a_f = -b_f`: in the braking branch :math:`\dot h_{lane} = \dot p_l (1 + a_l/b_l)
\ge 0`, and :math:`\dot h_{zone} = 0`; in the other branch :math:`\dot h_{lane} \ge 0`.  So the
condition is feasible with :math:`a_f \ge -b_f > -b_{max}` at every :math:`h \ge 0`, and
:math:`h \ge 0` is forward invariant (in continuous time; the max of two barriers, each imposed
while it is the larger) as long as the follower's applied acceleration satisfies the row and
:math:`a_l \ge -b_l` -- exactly what the bounds and the plant's limits give.  With ``leader_brake``
the row holds for any leader behaviour; with the model it holds while the model is right.  At
:math:`h < 0` (worst-case leader) no admissible :math:`a_f` makes :math:`\dot h \ge 0`: the row
takes slack (counted) and the follower brakes as hard as the bounds allow.  A follower that is not
tuned (it has declared a fault) has no row: the leader is not asked to flee from it.  Same-lane
following is the case a = b (:math:`c = 0`, no zone barrier).

**When a pair engages.**  The ordered pair (f, l) is *relevant* while
:math:`u_f \ge z^{lo}_{fl} - (\dot p_f^2 / (2 b_f) + \dot p_f/\alpha + \text{lookahead})` (the
follower within its stopping distance at :math:`b_f`, its barrier headway :math:`\dot p_f/\alpha`
and ``lookahead`` [m] of its zone; so :math:`h_{zone} \ge \dot p_f/\alpha + \text{lookahead} - 0.25
> 0` when it engages: the filter engages before the follower could not stop outside the zone) and
:math:`u_l \le z^{hi}_{lf} + D` (the leader has not cleared its zone by D).  An unordered pair is
engaged while it is relevant in either order; its row is imposed while relevant in the locked
order.  For one route the zone is the whole route: a same-lane pair is always engaged.

**Speed limit** (relative degree one): :math:`h_v = M - \dot p_i`,
:math:`\dot h_v + k_v h_v = -a_i + k_v (M - \dot p_i) \ge -s_{v,i}`, i.e.
:math:`k_p \Delta r_{p,i} - s_{v,i} \le k_v (M - \dot p_i) - a^0_i` [m/s^2]; with the limits on,
the right side's room :math:`k_v (M - \dot p_i)` is taken not below 0: the governor holds
:math:`\dot p_i \le M` itself, and a received speed at or above M (the governor's hold) does not
make the row ask for braking (it does not fight the governor); the row keeps the command from
pushing into it (where the estimators hold :math:`\hat f`).

**Authority:** to brake to a standstill a car must be able to move its set-point back past its
position, by the loop's own lead, up to :math:`(k_d/k_p) M` (27 m at the defaults) plus how far it
has fallen behind its plan; configurations that use this filter should set ``max_delta_r`` high
(``max_delta_r: 1000`` as ``configs/train/default.yaml``).  With the default 30 m the bounds are
projected into the box (``bound_clipped``) and rows that need more take slack (counted), a
degraded mode.

The linear slack term :math:`\rho_1` (``slack_linear``) is an exact penalty: the slacks stay 0
whenever the hard rows are feasible and the multiplier is below :math:`\rho_1`.

**Solver.** OSQP (``osqp``, eps_abs = eps_rel = 1e-6, no polishing) on sparse CSC matrices; the
solver is set up again only when the set of tuned vehicles or rows changes, else its matrices
and bounds are updated in place and it starts from the previous solution (OSQP's warm start);
after a new set-up it is warm-started from the previous :math:`\Delta r` of the vehicles still
tuned. Per episode ``log`` counts: ``qp_solved`` (QPs solved to OSQP status *solved*),
``slack_active`` (solves with a slack above ``slack_tol``), ``pair_slack_active`` /
``speed_slack_active`` (the same per kind of row), ``failed`` (any other status, e.g. primal
infeasible, or the iteration limit on an ill-conditioned problem; then the **fallback** solves the
same QP exactly by its separation into one bisection per vehicle,
:meth:`CBFSafetyFilter.solve_separable`), ``setups``, ``max_slack`` (largest slack, [m/s] or [m/s^2]),
``max_violation`` (largest violation of a slack-free row by the returned Δr over all solves;
within OSQP's tolerance), ``solve_time_s`` (wall time inside OSQP), ``flips`` (pairs locked
against the plan order), ``lane_rows`` (rows imposed, summed over the solves), ``zone_rows`` (of
them with the zone barrier the larger), ``wreck_rows`` (of them behind a wreck) and
``bound_clipped`` (solves where some vehicle's acceleration range lay outside the box).  A
collision that follows (the filter cannot prevent everything: an infeasible row, exhausted
authority, a fault it does not model) is the plant's and is reported by the recording
(``summarize(...)["collisions"]``); the filter does not hide it.

**Deviations and approximations, stated.**

* The condition is the continuous-time one, imposed at the decision instants only, with the
  sampling bounds above (mean command, largest speed); what remains (the coupling's and the
  estimate's drift, :math:`\dot r^* \le M`) is absorbed by the 0.25 m added to G and the margin
  in D (the trajectory test bounds it).
* Footprints are circle covers on the centre lines (conservative); lateral offsets q (a few cm
  here) are not in u, the margin covers them; :math:`\Delta r_q` is never tuned.
* The states and estimates are those received (possibly old on a lossy channel; not predicted
  forward); vehicles not heard from are not seen; wrecks are seen as received.
* Deviation from (17b): by default a vehicle that has declared a fault is tuned too (its
  set-point still moves it; the fault is additive).  With ``tune_faulty=False`` it is not, has
  no rows, and nobody reacts for it.  Faults that scale the command or hold the car (``stop``)
  are not in the model of the follower's own loop; a leader's ``stop`` before it is declared is
  covered by the worst-case leader (``leader_brake``).
* A pair engaging with :math:`h < 0` in both orders (both cars already too close in the virtual
  lane and the follower inside its stopping distance of the zone: a car entering the road or first
  heard there, or G, from circle covers, more conservative than the reservation's rectangle check)
  keeps the plan order; its row takes slack until h recovers (counted).
"""


from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from cavenv.config import CAVConfig
from cavenv.controller import Controller, ControllerInput, loop_command
from cavenv.route_pairs import GEOMETRY_STEP, VirtualLanes, footprint_lanes

#: OSQP settings: tight tolerances (polishing prints to stdout whatever ``verbose`` says, so it is off)
OSQP_SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "verbose": False, "max_iter": 10000,
                 "warm_starting": True}


def planned_arrival(plan: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Planned time [s] at which each profile ``plan`` (n, P, 4) of phases (t_k, s_k, v_k, a_k)
    reaches ``target`` (n,) [m] (vectorised :func:`cavenv.schedule.time_to_reach`: within phase k,
    t = t_k + 2 (target - s_k) / (v_k + sqrt(v_k^2 + 2 a_k (target - s_k))); t_0 before the start)."""
    s = plan[:, :, 1]
    k = np.clip(np.sum(s[:, 1:] <= target[:, None], axis=1), 0, plan.shape[1] - 1)
    row = plan[np.arange(plan.shape[0]), k]
    ds = np.maximum(target - row[:, 1], 0.0)
    v, a = row[:, 2], row[:, 3]
    root = np.sqrt(np.maximum(v * v + 2.0 * a * ds, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = np.where(ds > 0.0, 2.0 * ds / (v + root), 0.0)
    return row[:, 0] + np.where(np.isfinite(dt), dt, np.inf)


def lane_rows(lanes: VirtualLanes, route: np.ndarray, X: np.ndarray, follower: np.ndarray,
              leader: np.ndarray, a0: np.ndarray, a_leader: np.ndarray, b_f: float,
              b_l: float, dv: float = 0.0) -> dict[str, np.ndarray]:
    r"""Barrier terms of the ordered pairs (follower, leader) (indices into route, X, a0) (module
    docstring, "Barrier"): the braking-distance lane barrier ``h_lane`` [m] and, for a pair on two
    routes, the stop-before-the-zone barrier ``h_zone`` [m]; ``zone`` (P,) bool where h_zone is the
    larger, then ``h`` = max of the two [m], ``h_dot0`` [m/s] its time derivative at
    Delta r_{p,f} = 0 with the leader's acceleration ``a_leader`` (P,) [m/s^2], and ``dh_da`` [s]
    the coefficient of the follower's acceleration a_f in h_dot (so that of Delta r_{p,f} is
    k_p dh_da); ``b_f``, ``b_l`` [m/s^2] the braking assumed for the follower and the leader
    (b_l >= b_f); ``gap`` G [m], ``u_f``, ``u_l`` [m], ``brake`` (P,) bool where the braking term
    of h_lane is positive.  With ``dv`` [m/s] > 0 the derivative is taken at the follower speed
    v_f + dv (its largest over the hold, a bound on h_dot; module docstring) instead of v_f."""
    rf, rl = route[follower], route[leader]
    G = lanes.gap[rf, rl]
    uf = X[follower, 0] - lanes.ref[rf, rl]
    ul = X[leader, 0] - lanes.ref[rl, rf]
    vf, vl = X[follower, 2], X[leader, 2]
    af = a0[follower]
    phi = vf * vf / (2.0 * b_f) - vl * vl / (2.0 * b_l)
    h_lane = ul - uf - G - np.maximum(phi, 0.0)
    h_zone = np.where(rf != rl, lanes.zone_lo[rf, rl] - GEOMETRY_STEP - uf - vf * vf / (2.0 * b_f), -np.inf)
    zone = h_zone > h_lane
    vb = vf + dv  # the speed the derivative is taken at
    brake = vb * vb / (2.0 * b_f) - vl * vl / (2.0 * b_l) > 0.0
    hd_lane = vl - vb - np.where(brake, vb * af / b_f - vl * a_leader / b_l, 0.0)
    jac_lane = np.where(brake, -vb / b_f, 0.0)
    hd_zone = -vb - vb * af / b_f
    return {"h": np.where(zone, h_zone, h_lane), "h_dot0": np.where(zone, hd_zone, hd_lane),
            "dh_da": np.where(zone, -vb / b_f, jac_lane), "zone": zone, "h_lane": h_lane, "h_zone": h_zone,
            "brake": brake, "gap": G, "u_f": uf, "u_l": ul}


def true_barrier(lanes: VirtualLanes, route_f, route_l, X_f: np.ndarray, X_l: np.ndarray, b_f: float,
                 b_l: float) -> np.ndarray:
    """max(h_lane, h_zone) [m] of followers on ``route_f`` with states ``X_f`` (.., 4) behind leaders on
    ``route_l`` with ``X_l`` (broadcasting), the barrier of :func:`lane_rows` on any states (e.g. the true
    ones of a recording)."""
    rf, rl = np.broadcast_arrays(route_f, route_l)
    uf = X_f[..., 0] - lanes.ref[rf, rl]
    ul = X_l[..., 0] - lanes.ref[rl, rf]
    vf, vl = X_f[..., 2], X_l[..., 2]
    phi = vf * vf / (2.0 * b_f) - vl * vl / (2.0 * b_l)
    h_lane = ul - uf - lanes.gap[rf, rl] - np.maximum(phi, 0.0)
    h_zone = np.where(rf != rl, lanes.zone_lo[rf, rl] - GEOMETRY_STEP - uf - vf * vf / (2.0 * b_f), -np.inf)
    return np.maximum(h_lane, h_zone)


class CBFSafetyFilter:
    """CBF-QP safety filter on the set-points with braking-distance virtual-lane barriers (module docstring).

    :param alpha: class-K gain [1/s] of the barrier condition h_dot >= -alpha h (> 0).
    :param k_speed: gain k_v [1/s] of the speed-limit barrier (> 0).
    :param margin: clearance [m] added to the touching distance 2 rho of two covering circles (>= 0).
    :param n_circles: circles per footprint cover (1: one circle of the half diagonal).
    :param lookahead: a pair engages this far [m] beyond the follower's b_max stopping distance plus
        v_f / alpha before its zone (> 0).
    :param slack_weight: rho [s^2] of the squared lane-row slacks [m/s] (> 0).
    :param speed_slack_weight: rho_v [s^4/m^2 ...] of the squared speed slacks [m/s^2] (> 0).
    :param slack_linear: rho_1 of the linear (exact-penalty) slack term (> 0).
    :param slack_tol: a slack above this (m/s for lane rows, m/s^2 for speed rows) counts as active (> 0).
    :param leader_brake: True: the leader's acceleration in h_dot is the worst case -b_l (it may brake at
        any moment, a stop fault before it is declared included); False: its modelled acceleration.
    :param tune_faulty: also tune vehicles that have declared a fault (default True, a deviation from (17b);
        False: they are not tuned and carry no rows, as in (17b)).
    :param nominal: a controller whose Delta r is filtered (None: Delta r_nom = 0, the nominal controller).

    After each decision ``last_problem`` holds its QP as OSQP saw it (``A``, ``l``, ``u``; ``m`` tuned
    vehicles, ``R`` lane rows), OSQP's ``status`` and solution ``x`` (increments, then slacks; a
    failed solve's increments come from :meth:`solve_separable` instead), and the problem as built
    (``qp``, what :meth:`solve_separable` takes); None after a decision with no vehicle to tune.
    ``log`` counts the episode's solves, failures and active slacks.
    """

    def __init__(self, alpha: float = 2.0, k_speed: float = 1.0, margin: float = 0.5,
                 n_circles: int = 3, lookahead: float = 10.0, slack_weight: float = 1e2,
                 speed_slack_weight: float = 1e2, slack_linear: float = 1e5, slack_tol: float = 1e-3,
                 leader_brake: bool = True, tune_faulty: bool = True,
                 nominal: Controller | None = None):
        for key, value in (("alpha", alpha), ("k_speed", k_speed), ("lookahead", lookahead),
                           ("slack_weight", slack_weight), ("speed_slack_weight", speed_slack_weight),
                           ("slack_linear", slack_linear), ("slack_tol", slack_tol)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
                    or value <= 0:
                raise ValueError(f"{key}: expected a finite number > 0, got {value!r}")
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not np.isfinite(margin) or margin < 0:
            raise ValueError(f"margin: expected a finite clearance >= 0 [m], got {margin!r}")
        if isinstance(n_circles, bool) or not isinstance(n_circles, (int, np.integer)) or not 1 <= n_circles <= 8:
            raise ValueError(f"n_circles: expected an integer in [1, 8], got {n_circles!r}")
        for key, value in (("leader_brake", leader_brake), ("tune_faulty", tune_faulty)):
            if not isinstance(value, bool):
                raise ValueError(f"{key}: expected true or false, got {value!r}")
        if nominal is not None and not isinstance(nominal, Controller):
            raise ValueError(f"nominal: expected a Controller (reset, act) or None, got {type(nominal).__name__}")
        self.alpha, self.k_speed = float(alpha), float(k_speed)
        self.margin, self.n_circles, self.lookahead = float(margin), int(n_circles), float(lookahead)
        self.slack_weight, self.speed_slack_weight = float(slack_weight), float(speed_slack_weight)
        self.slack_linear = float(slack_linear)
        self.slack_tol, self.leader_brake = float(slack_tol), leader_brake
        self.tune_faulty, self.nominal = tune_faulty, nominal
        self.name = "cbf_qp" if nominal is None else f"cbf_qp+{getattr(nominal, 'name', 'nominal')}"
        self.privileged = bool(getattr(nominal, "privileged", False))
        self.cfg: CAVConfig | None = None
        self.log: dict = {}
        self.last_problem: dict | None = None
        self.last_rows: dict | None = None

    # ------------------------------------------------------------------ Controller API
    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.cfg = config
        v = config.vehicle
        self.lanes, self.D = footprint_lanes(config, self.n_circles, self.margin)
        # the plant's limits (cavenv.vehicle_limits): bounds of the QP when on
        self.limits = bool(v.limits)
        self.a_max = float(v.max_accel) if self.limits else np.inf
        # the follower's braking in the barrier: the mean deceleration over a hold of a loop whose command
        # starts at -b_max and drifts up at most k_p M + k_d b_max (module docstring, "Sampling")
        self.b_max = float(v.max_brake)
        half = 0.5 * config.decision_dt
        self.b_f = max(self.b_max - half * (v.kp * config.speed_limit + v.kd * self.b_max), 0.5 * self.b_max)
        self.c_mid = 1.0 - half * v.kd  # a_mid = c_mid a + half k_p (M - v)
        # the leader's: the plant's limit, or on the unlimited plant also the braking of a stop fault
        self.b_l = self.b_max if self.limits else max(self.b_max, float(v.emergency_decel))
        # the follower's speed can grow by at most a_max decision_dt over a hold
        self.dv = float(v.max_accel) * config.decision_dt
        self._solver: osqp.OSQP | None = None
        self._key: tuple | None = None
        self._last = np.zeros(config.max_vehicles)  # the last applied Delta r_p [m] of every slot
        # locked order of slot pairs: 0 none, 1 the lower slot leads, 2 the higher slot leads
        self._lock = np.zeros((config.max_vehicles, config.max_vehicles), dtype=np.int8)
        self.log = {"qp_solved": 0, "slack_active": 0, "pair_slack_active": 0, "speed_slack_active": 0,
                    "failed": 0, "setups": 0, "max_slack": 0.0, "max_violation": 0.0, "solve_time_s": 0.0,
                    "flips": 0, "lane_rows": 0, "zone_rows": 0, "wreck_rows": 0, "bound_clipped": 0}
        self.last_problem = None
        self.last_rows = None
        if self.nominal is not None:
            self.nominal.reset(config, seed)

    def act(self, obs: ControllerInput) -> np.ndarray:
        if self.cfg is None:
            raise RuntimeError("CBFSafetyFilter.act() before reset()")
        cfg = self.cfg
        N = obs.X.shape[0]
        dr_nom = np.zeros((N, 2)) if self.nominal is None else \
            np.clip(np.asarray(self.nominal.act(obs), dtype=float).reshape(N, 2), -cfg.max_delta_r, cfg.max_delta_r)
        heard = obs.active & (np.isfinite(obs.age) if obs.age is not None else True)
        self.release_unheard(heard)
        idx = np.flatnonzero(heard)
        out = dr_nom.copy()
        out[~heard, 0] = 0.0
        tuned_mask = ~obs.detected[idx] if not self.tune_faulty else np.ones(len(idx), dtype=bool)
        tuned = np.flatnonzero(tuned_mask)
        if len(tuned) == 0:
            self._last[:] = 0.0
            self.last_problem = None
            self.last_rows = None
            return out
        qp = self._build(obs, idx, tuned, dr_nom)
        x = self._solve(qp, idx[tuned])
        dr_p = np.clip(x[:len(tuned)], qp["lo"], qp["hi"])
        out[idx[tuned], 0] = dr_p
        self._last[:] = 0.0
        self._last[idx[tuned]] = dr_p
        return out

    # ------------------------------------------------------------------ order and engagement
    def release_unheard(self, heard: np.ndarray) -> None:
        """Unlock the order of every pair with a vehicle that is not driving or not heard (N,) bool."""
        self._lock[~heard, :] = 0
        self._lock[:, ~heard] = 0

    def reach(self, speed: np.ndarray) -> np.ndarray:
        """How far [m] before its zone a follower at ``speed`` [m/s] engages: its stopping distance at
        b_max, plus v / alpha (the barrier's headway), plus ``lookahead``."""
        return speed ** 2 / (2.0 * self.b_f) + speed / self.alpha + self.lookahead

    def _h_lane(self, uf, ul, vf, vl, G):
        return ul - uf - G - np.maximum(vf * vf / (2.0 * self.b_f) - vl * vl / (2.0 * self.b_l), 0.0)

    def locked_order(self) -> np.ndarray:
        """(N, N) int8, read-only: the order locked for each engaged slot pair a < b at ``[a, b]``
        (0 none, 1 the lower slot leads, 2 the higher slot leads; :meth:`ordered_pairs`)."""
        out = self._lock.view()
        out.flags.writeable = False
        return out

    def ordered_pairs(self, obs: ControllerInput, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (follower, leader) pairs (positions in ``idx``) whose row is imposed now; updates the
        locks (module docstring, "Order" and "When a pair engages")."""
        L = self.lanes
        X, route = obs.X[idx], obs.route[idx]
        ia, ib = np.triu_indices(len(idx), 1)
        ra, rb = route[ia], route[ib]
        meet = np.isfinite(L.gap[ra, rb])
        ia, ib, ra, rb = ia[meet], ib[meet], ra[meet], rb[meet]
        ua, ub = X[ia, 0] - L.ref[ra, rb], X[ib, 0] - L.ref[rb, ra]
        reach = self.reach(X[:, 2])
        # relevant with a following b, and with b following a
        rel_ab = (ua >= L.zone_lo[ra, rb] - reach[ia]) & (ub <= L.zone_hi[rb, ra] + self.D)
        rel_ba = (ub >= L.zone_lo[rb, ra] - reach[ib]) & (ua <= L.zone_hi[ra, rb] + self.D)
        engaged = rel_ab | rel_ba
        ga, gb = idx[ia], idx[ib]
        lock = self._lock[ga, gb]
        new = engaged & (lock == 0)
        if new.any():
            n = np.flatnonzero(new)
            ta = planned_arrival(obs.plan[ga[n]], L.ref[ra[n], rb[n]])
            tb = planned_arrival(obs.plan[gb[n]], L.ref[rb[n], ra[n]])
            a_leads = ta <= tb
            va, vb = X[ia[n], 2], X[ib[n], 2]
            h_ab = self._h_lane(ua[n], ub[n], va, vb, L.gap[ra[n], rb[n]])  # a follows b
            h_ba = self._h_lane(ub[n], ua[n], vb, va, L.gap[rb[n], ra[n]])  # b follows a
            h_plan = np.where(a_leads, h_ba, h_ab)
            h_flip = np.where(a_leads, h_ab, h_ba)
            flip = (h_plan < 0.0) & (h_flip >= 0.0)
            a_leads ^= flip
            self.log["flips"] += int(flip.sum())
            lock[n] = np.where(a_leads, 1, 2)
        lock[~engaged] = 0
        self._lock[ga, gb] = lock
        on = ((lock == 1) & rel_ba) | ((lock == 2) & rel_ab)
        follower = np.where(lock == 1, ib, ia)[on]
        leader = np.where(lock == 1, ia, ib)[on]
        return follower, leader

    def wreck_pairs(self, obs: ControllerInput, idx: np.ndarray, widx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (follower, wreck) pairs (positions in ``idx`` and ``widx``) whose row is imposed now: a
        wreck (``ControllerInput.wrecks``, standing) leads every driving car that is relevant to it
        (module docstring) and not already a full gap ahead of it in their virtual lane."""
        if len(idx) == 0 or len(widx) == 0:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        L = self.lanes
        fi, wi = (a.ravel() for a in np.meshgrid(np.arange(len(idx)), np.arange(len(widx)), indexing="ij"))
        rf, rw = obs.route[idx[fi]], obs.route[widx[wi]]
        keep = np.isfinite(L.gap[rf, rw])
        fi, wi, rf, rw = fi[keep], wi[keep], rf[keep], rw[keep]
        uf = obs.X[idx[fi], 0] - L.ref[rf, rw]
        uw = obs.wrecks[widx[wi], 0] - L.ref[rw, rf]
        relevant = (uf >= L.zone_lo[rf, rw] - self.reach(obs.X[idx[fi], 2])) & (uw <= L.zone_hi[rw, rf] + self.D)
        ahead = uf - uw >= L.gap[rw, rf]  # the car is past the wreck in their virtual lane
        on = relevant & ~ahead
        return fi[on], wi[on]

    # ------------------------------------------------------------------ the QP
    def accelerations(self, obs: ControllerInput, idx: np.ndarray) -> np.ndarray:
        """a0 (len(idx),) [m/s^2]: the longitudinal accelerations at Delta r_p = 0 of the model (module
        docstring) of vehicles ``idx``, from what ``obs`` holds."""
        return loop_command(self.cfg, obs, idx, forget_stale=True) + obs.f_hat[idx]

    def leader_accelerations(self, obs: ControllerInput, idx: np.ndarray, a0: np.ndarray,
                             dr_fix: np.ndarray) -> np.ndarray:
        """The acceleration [m/s^2] of vehicles ``idx`` as leaders in h_dot (module docstring): -b_l with
        ``leader_brake``, else the model's a0 + k_p dr_fix, not above 0 for a car that declared a fault,
        within the plant's limits [-b_l, a_max], not above 0 at the governor, not below the speed floor."""
        cfg = self.cfg
        v = obs.X[idx, 2]
        if self.leader_brake:
            return np.full(len(idx), -self.b_l)
        a = a0 + cfg.vehicle.kp * dr_fix
        a = np.where(obs.detected[idx], np.minimum(a, 0.0), a)
        a = np.clip(a, -self.b_l, self.a_max)
        if self.limits:
            a = np.where(v >= cfg.speed_limit - 1e-6, np.minimum(a, 0.0), a)
        return np.maximum(a, np.maximum(-v / cfg.decision_dt, -self.b_l))

    def engaged_rows(self, obs: ControllerInput, idx: np.ndarray, a0: np.ndarray, a_lead_all: np.ndarray) -> dict:
        """The barrier rows of every engaged (follower, leader) pair of the heard vehicles ``idx`` and of
        the wrecks (:meth:`ordered_pairs`, which updates the locks, and :meth:`wreck_pairs`), from their
        accelerations ``a0`` at Delta r = 0 and as leaders ``a_lead_all`` (len(idx),) [m/s^2]:
        ``follower``, ``leader`` (positions in [idx, wrecks]: a leader >= len(idx) is a wreck), the
        :func:`lane_rows` terms ``rows`` at the followers' mean acceleration over the hold (module
        docstring, "Sampling"), the leaders' accelerations ``a_leader``, the leaders' states
        ``X_leader`` and ``route`` / ``wrecks`` (routes of [idx, wrecks], slots of the wrecks)."""
        cfg, n = self.cfg, len(idx)
        X = obs.X[idx]
        follower, leader = self.ordered_pairs(obs, idx)
        # wrecks: standing leaders (speed 0, acceleration 0), appended after the driving vehicles
        widx = np.zeros(0, dtype=int) if obs.wrecks is None else np.flatnonzero(np.isfinite(obs.wrecks[:, 0]))
        wf, ww = self.wreck_pairs(obs, idx, widx)
        Xw = obs.wrecks[widx] if len(widx) else np.zeros((0, 4))
        Xw = np.where(np.isfinite(Xw), Xw, 0.0) * np.array([1.0, 1.0, 0.0, 0.0])
        X_all = np.vstack([X, Xw])
        route_all = np.concatenate([obs.route[idx], obs.route[widx]])
        # the followers' mean acceleration over the hold at Delta r = 0 (module docstring, "Sampling")
        a_mid = self.c_mid * a0 + 0.5 * cfg.decision_dt * cfg.vehicle.kp * (cfg.speed_limit - X[:, 2])
        a0_all = np.concatenate([a_mid, np.zeros(len(widx))])
        follower = np.concatenate([follower, wf]).astype(int)
        leader = np.concatenate([leader, n + ww]).astype(int)
        a_lead = np.concatenate([a_lead_all, np.zeros(len(widx))])[leader]
        rows = lane_rows(self.lanes, route_all, X_all, follower, leader, a0_all, a_lead, self.b_f, self.b_l,
                         self.dv)
        return {"follower": follower, "leader": leader, "rows": rows, "a_leader": a_lead,
                "X_leader": X_all[leader], "route": route_all, "wrecks": widx}

    def _build(self, obs: ControllerInput, idx: np.ndarray, tuned: np.ndarray, dr_nom: np.ndarray) -> dict:
        """The QP of the module docstring over variables [Delta r_p (m), lane slacks (R), speed slacks (m)]."""
        cfg = self.cfg
        kp = cfg.vehicle.kp
        X = obs.X[idx]
        n, m = len(idx), len(tuned)
        col = np.full(n, -1)
        col[tuned] = np.arange(m)
        a0 = self.accelerations(obs, idx)
        # the increments held fixed: last applied for tuned vehicles, nominal for the others
        dr_fix = np.where(col >= 0, self._last[idx], dr_nom[idx, 0])
        a_lead_all = self.leader_accelerations(obs, idx, a0, dr_fix)
        eng = self.engaged_rows(obs, idx, a0, a_lead_all)
        keep = col[eng["follower"]] >= 0  # only the follower carries a row; an untuned one has nothing to tune
        follower, leader = eng["follower"][keep], eng["leader"][keep]
        rows = {key: value[keep] for key, value in eng["rows"].items()}
        a_lead, route_all, widx = eng["a_leader"][keep], eng["route"], eng["wrecks"]
        wf = follower[leader >= n]
        R = rows["h"].shape[0]
        rhs = -(rows["h_dot0"] + self.alpha * rows["h"])
        var = col[follower]
        coef = kp * self.c_mid * rows["dh_da"]
        gslot = np.concatenate([idx, widx])
        self.last_rows = {"follower": gslot[follower], "leader": gslot[leader], "wreck": leader >= n,
                          "gap": rows["gap"], "zone": rows["zone"], "brake": rows["brake"],
                          "route_f": route_all[follower], "route_l": route_all[leader],
                          "ref_f": self.lanes.ref[route_all[follower], route_all[leader]],
                          "ref_l": self.lanes.ref[route_all[leader], route_all[follower]],
                          "h": rows["h"], "h_dot0": rows["h_dot0"], "dh_da": rows["dh_da"],
                          "a_leader": a_lead}
        self.log["lane_rows"] += R
        self.log["zone_rows"] += int(rows["zone"].sum())
        self.log["wreck_rows"] += len(wf)
        r_idx = np.arange(R)
        sv = np.arange(m)
        nvar = m + R + m
        ent_r = [r_idx, r_idx, R + sv, R + sv, R + m + np.arange(nvar)]
        ent_c = [var, m + r_idx, sv, m + R + sv, np.arange(nvar)]
        ent_v = [coef.astype(float), np.ones(R), np.full(m, -kp), np.ones(m), np.ones(nvar)]
        a0_t, v_t = a0[tuned], X[tuned, 2]
        # the speed row's room: k_v (M - v), not below 0 at the governor (it holds v <= M itself)
        room = self.k_speed * (cfg.speed_limit - v_t)
        if self.limits:
            room = np.maximum(room, 0.0)
        # the bounds on Delta r_p: |Delta r_p| <= max_delta_r and, with the limits on, the plant's range
        # -b_max <= a0 + k_p Delta r_p <= a_max, projected into the box when the box cannot reach it
        bound = cfg.max_delta_r
        lo, hi = np.full(m, -bound), np.full(m, bound)
        if self.limits:
            lo_a, hi_a = (-self.b_max - a0_t) / kp, (self.a_max - a0_t) / kp
            self.log["bound_clipped"] += int(np.any((lo_a > bound) | (hi_a < -bound)))
            lo, hi = np.clip(lo_a, -bound, bound), np.clip(hi_a, -bound, bound)
        l_ = np.concatenate([rhs, a0_t - room, lo, np.zeros(R + m)])
        u_ = np.concatenate([np.full(R + m, np.inf), hi, np.full(R + m, np.inf)])
        ref = dr_nom[idx[tuned], 0]
        diag = np.concatenate([np.full(m, 2.0), np.full(R, 2.0 * self.slack_weight),
                               np.full(m, 2.0 * self.speed_slack_weight)])
        q = np.concatenate([-2.0 * ref, np.full(R + m, self.slack_linear)])
        key = (tuple(idx[tuned]), tuple(gslot[follower]), tuple(gslot[leader]))
        return {"key": key, "rows": np.concatenate(ent_r), "cols": np.concatenate(ent_c),
                "vals": np.concatenate(ent_v), "shape": (R + m + nvar, nvar), "l": l_, "u": u_,
                "P_diag": diag, "q": q, "m": m, "R": R, "lo": lo, "hi": hi, "a0": a0_t,
                "var": var, "coef": coef.astype(float), "rhs": rhs, "speed_rhs": a0_t - room, "ref": ref}

    def solve_separable(self, qp: dict, iters: int = 100) -> np.ndarray:
        r"""The QP's minimiser, exactly, one vehicle at a time (the fallback when OSQP fails).

        Every lane row carries one follower's increment and every speed row one vehicle's, so the
        QP separates: with the slacks at their optimum (the violation of their row,
        :math:`s = \max(0, \text{rhs} - \text{coef}\, x)`) each vehicle's increment x minimises
        the convex piecewise-quadratic

        .. math:: (x - x^{ref})^2 + \sum_{rows} (\rho s^2 + \rho_1 s) + \rho_v s_v^2 + \rho_1 s_v

        on [lo, hi]; its right derivative is non-decreasing, so bisection on its sign finds the
        minimiser to :math:`(hi - lo) / 2^{iters}` [m].  OSQP stops at its iteration limit on some
        ill-conditioned problems (a stopped leader close ahead: the slack penalties against a
        Delta r of hundreds of m); holding the last increment then was a follower that did not
        brake for 0.4 s (``configs/eval/compare.yaml``'s ``stop``, seed 419503264).
        """
        m, kp = qp["m"], self.cfg.vehicle.kp
        var, coef, rhs = qp["var"], qp["coef"], qp["rhs"]
        lo, hi = qp["lo"].astype(float).copy(), qp["hi"].astype(float).copy()
        rho, rho_v, rho_1 = self.slack_weight, self.speed_slack_weight, self.slack_linear

        def slope(x):
            """Right derivative of each vehicle's cost at x (m,)."""
            s = rhs - coef * x[var]
            g_rows = np.where(s >= 0.0, -coef * (2.0 * rho * np.maximum(s, 0.0) + rho_1), 0.0)
            sv = qp["speed_rhs"] + kp * x
            g_speed = np.where(sv >= 0.0, kp * (2.0 * rho_v * np.maximum(sv, 0.0) + rho_1), 0.0)
            return 2.0 * (x - qp["ref"]) + np.bincount(var, weights=g_rows, minlength=m) + g_speed

        x_lo, x_hi = lo.copy(), hi.copy()
        for _ in range(iters):
            mid = 0.5 * (x_lo + x_hi)
            up = slope(mid) >= 0.0  # the minimiser is at or below mid
            x_hi = np.where(up, mid, x_hi)
            x_lo = np.where(up, x_lo, mid)
        return np.where(slope(lo) >= 0.0, lo, x_hi)

    def _solve(self, qp: dict, tuned_global: np.ndarray) -> np.ndarray:
        m, R = qp["m"], qp["R"]
        nrows, nvar = qp["shape"]
        if self._key != qp["key"]:
            # the CSC position of every COO entry, so that later updates can pass values in CSC order
            pattern = sp.csc_matrix((np.arange(1, len(qp["vals"]) + 1, dtype=float), (qp["rows"], qp["cols"])),
                                    shape=qp["shape"])
            self._order = pattern.data.astype(np.int64) - 1
            A = sp.csc_matrix((qp["vals"][self._order], pattern.indices, pattern.indptr), shape=qp["shape"])
            P = sp.diags(qp["P_diag"], format="csc")
            self._solver = osqp.OSQP()
            self._solver.setup(P=sp.triu(P, format="csc"), q=qp["q"], A=A, l=qp["l"], u=qp["u"], **OSQP_SETTINGS)
            x0 = np.zeros(nvar)
            x0[:m] = self._last[tuned_global]
            self._solver.warm_start(x=x0)
            self._key = qp["key"]
            self.log["setups"] += 1
            self._A_pattern = (pattern.indices, pattern.indptr)
        else:
            self._solver.update(q=qp["q"], l=qp["l"], u=qp["u"], Ax=qp["vals"][self._order])
        start = time.perf_counter()
        res = self._solver.solve(raise_error=False)  # a failed solve falls back (module docstring)
        self.log["solve_time_s"] += time.perf_counter() - start
        A = sp.csc_matrix((qp["vals"][self._order], *self._A_pattern), shape=qp["shape"])
        self.last_problem = {"A": A, "l": qp["l"], "u": qp["u"], "m": m, "R": R, "status": res.info.status_val,
                             "x": None if res.x is None else res.x.copy(), "qp": qp}
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED or res.x is None or not np.all(np.isfinite(res.x)):
            self.log["failed"] += 1
            self._key = None  # set up afresh next time
            return self.solve_separable(qp)
        x = res.x
        self.log["qp_solved"] += 1
        s_pair, s_speed = x[m:m + R], x[m + R:]
        big_pair = s_pair.max(initial=0.0) > self.slack_tol
        big_speed = s_speed.max(initial=0.0) > self.slack_tol
        self.log["pair_slack_active"] += int(big_pair)
        self.log["speed_slack_active"] += int(big_speed)
        self.log["slack_active"] += int(big_pair or big_speed)
        self.log["max_slack"] = max(self.log["max_slack"], float(x[m:].max(initial=0.0)))
        # violation of the returned Delta r in the rows whose slack is zero (within slack_tol)
        n_cbf = R + m
        Ax = A[:n_cbf, :m] @ x[:m]
        free = x[m:m + n_cbf] <= self.slack_tol
        viol = np.maximum(qp["l"][:n_cbf] - Ax, 0.0)[free]
        self.log["max_violation"] = max(self.log["max_violation"], float(viol.max(initial=0.0)))
        return x[:m]
