r"""The paper's collaborative fault-tolerant controller (16)-(17), in two variants.

When vehicle i has declared a fault (its adaptive observer, :mod:`cavenv.adaptive_observer`)
and is on the road, the healthy vehicles j in its scope (below) tune their longitudinal set-points

.. math::

    r_j = r^*_j + \Delta r_j,\qquad \Delta r_{p,j}(t) = \theta_{j,k}\, \hat f_i(t_k)\, \dot p_j(t_k)
    \ \ (t_k \le t < t_{k+1}),\qquad \Delta r_i = 0,                          \tag{16, 17}

a selector of (17a) that keeps the speed entry of :math:`X_j` (lane changes are not used
at the intersection, so :math:`\Delta r_q = 0`; docs/design.md, note 6).  :math:`\theta_j` is
piecewise constant over K sub-intervals of a receding window :math:`[t, t + T_w]` (*deviation*: the
first is shorter when the re-optimisation falls between two block starts of the plan under way, whose
block grid it keeps; "Supervisor" below) and is chosen by minimising the objective (12),

.. math:: J = \int (\tilde x^T\tilde x + \vartheta\,\Delta r^T\Delta r)\,dt,\quad
          \tilde x_j = M - \dot p_j,

on the closed-form prediction of :mod:`cavftc.controllers.prediction` (the exact discrete group model,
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
when the set of faulty vehicles on the road changes.

Variants:

* ``paper``: the unconstrained least-squares minimiser of J; if its predicted trajectory
  breaks (6) (distance > delta), (8) (speed < M) or the plant's limits (a command outside
  [-b_max, a_max], below), theta = 0 (the paper's switch).
* ``constrained``: J plus an exterior quadratic penalty on the predicted speeds above M (and
  below 0), on the commands outside [-b_max, a_max], and on
  footprints coming closer than ``margin`` (each car covered by 3 circles; a pair may come as
  close as the reservation planned it), minimised as a bounded nonlinear least squares within
  the bounds on Delta r.  This keeps the safe distance, and the car bodies apart, where the
  switch cannot.

**Supervisor** (``constrained``).  Every re-optimisation compares plans on the same prediction,
which runs ``tail`` seconds past the window with the last block held (so that a plan cannot leave a
conflict just beyond its window).  A plan's rows are the speed rooms :math:`M - \dot p` of the
vehicles [m/s] and the gap margins :math:`d - d_{ref}` of the footprint covers [m] (every pair that
can meet, every sample, :meth:`_pair_references`), and the acceleration rooms :math:`a_{max} - a`,
:math:`a + b_{max}` [m/s^2] (the plant's limits, below), the speeds themselves
(:math:`\dot p \ge 0`: the linear prediction holds only while the plant's speed floor does not act; a plan that would
stop a car and "reverse" it is not predicted right, and used to be accepted); its *shortfall* is the
sum of the squared negative rows (the penalty's measure), its *contact* the sum of the squared
depths by which footprint covers come closer than touching (+ 0.1 m).  The supervisor judges plans
on the limited plant: the gap rows of every plan it compares are taken on
:meth:`~cavftc.controllers.prediction.WindowPrediction.limited_states` (the same inputs stepped
through the actuator limits, the governor, the floor and the brake hold), the speed and command rows
on the linear prediction, where they say how far a plan is from the regime in which the linear model
is the plant.  (Judged on the linear prediction, a plan whose commands were past the actuators'
reach was kept while the cars it predicted apart closed in on each other, 0.4 m more at every
re-optimisation, until they touched: ``sample_draw(4242, 372)`` of the safety sweep.) The fallback
z_fb is the best of three options, ranked by their contact *in excess of the least any of them has*:
for each vehicle pair its deepest pair-sample closer than touching under each option, minus the
smallest of those depths over the options, squared and summed (then by shortfall; a tie keeps the
earlier option).  The options are the status quo z_keep (the plan applied now, continued: its blocks
still ahead, then its last block held; the receding-horizon fallback, predicted feasible when it was
accepted; exactly that plan, because a re-optimisation between two of its block starts keeps its
block grid, the new plan's first block that much shorter: shifted to start at the re-optimisation,
each block was held up to a block longer, and a car held 15 m back could no longer be cleared by its
follower, ``sample_draw(20261224, 362)``), the nominal set-points z = 0, and the stand-down ramp of
the tuned vehicles as a plan (:meth:`_release_plan`, each block the ramp's value at its middle: a
way back within the actuators' reach where z = 0 jumps).  A contact every option has (a car closing
on a stopped one, which the physics makes unavoidable) drops out of the ranking; a contact one
option avoids counts against the others.  (Ranked by the summed contact, z = 0 displaced a plan
whose only contact was such an unavoidable one by a plan with a shallower one and a new one between
two healthy cars, which then collided: ``test_braking_to_a_standstill_is_no_fault``; vetoing every
option that brought a new pair-sample into contact, as the previous rule did, kept a plan whose
contact z = 0 avoided until it happened: ``sample_draw(20261218, 212)``, 14 cars.)  Applied is the
first of

.. math:: z_{fb} + \alpha\,(z^{opt} - z_{fb}),\qquad \alpha = 1, \tfrac12, \tfrac14,

that is feasible (every row at least :math:`-\epsilon`, :math:`\epsilon` = ``ACCEPT_TOL``, the
one tolerance the penalty loop also stops at), or else

* brings no pair of footprint covers closer than touching (+ 0.1 m) where z_fb keeps them
  apart, nor closer than z_fb where it does not (each row, within :math:`\epsilon`): a plan
  may eat into the clearance ``margin`` to win elsewhere, never into contact; and either
* has less contact than z_fb, or
* takes no speed or command row (the plant's limits, below) past its limit where z_fb keeps
  it, nor further past it than z_fb where it does not (each row, within :math:`\epsilon`), and
  has no larger shortfall than z_fb;

and z_fb itself if none is.  If the plan so chosen still has a contact, the same search is made from
each of the other two options as its fallback, and the best of the three results by the ranking
above is applied (every option predicted a contact, and the optimum from the best-ranked one kept
one that the optimum from another did not: ``sample_draw(4242, 719)``).  The status quo matters:
once the FTC has moved cars, z = 0 is a jump of the set-point by up to ``max_delta_r`` and not the
nominal run any more.  The rule holds
in the prediction, which is the plant's own model (exact without noise, drag and channel
effects: :mod:`cavftc.controllers.prediction`) with the fault estimates held over the window; while an
estimate converges, the 25 % re-optimisation rule (``reopt_change``) replans.

Several faulty vehicles: all are excluded from tuning (17b) and all their estimates enter the
prediction; the law uses the estimate of the largest fault as :math:`\hat f_i`.

**What it starts from.**  The received states are carried forward by their age to the decision
instant (:func:`~cavftc.controllers.prediction.advanced_by_age`): on a lossy channel the newest
message of a car is often 0.1-0.3 s old, 1-4 m behind where the car is, and a plan made from
them put a tuned car into a crossing one (``sample_draw(20261218, 280)``, 91 cars).  A declared faulty car that
stands is predicted to stay there (:mod:`cavftc.controllers.prediction`).

**Sensor faults.**  A position-sensor bias m [m] shifts a car's reported position by m and makes
its own loop act as an actuator fault :math:`-k_p m` [m/s^2] (:mod:`cavenv.faults`); its observer's
estimate is a transient that decays to 0 within about 0.5 s.  The FTC finds it in the messages
instead: a reported position that jumps further than any acceleration within the plant's limits
can move the car between two messages (:mod:`cavftc.controllers.position_jump`; on the 147
sensor-bias draws of the safety sweep's root 4242 whose onset fell inside the run, every bias was
found within 0.47 s of its onset and to within 0.31 m, none elsewhere in the tests).  From then
on the car counts as declared faulty, its reported position less the identified offset
:math:`\hat m` is where it is predicted from, and :math:`-k_p \hat m` is its fault estimate
(``sensor_log`` lists the identifications).
Planned from the reported positions, the FTC moved the cars near a biased car into it, twice:
``sample_draw(4242, 23)`` (+4.6 m, 43 cars) and ``sample_draw(20261218, 324)`` (+3.4 m: a follower
held 6 m ahead of its plan, 6 cars).  The coupling is on speeds only (:mod:`cavenv.simulator`),
so a biased leader's followers are not misled by it.  Without the plant's limits no bound exists
and nothing is identified.

**Multiplicative faults** (*deviation*: the paper holds the estimate over the window).  A car whose
actuator delivers only part of its command has an additive equivalent that changes sign with the
command; when a declared car's estimate is seen to follow its command
(:mod:`cavftc.controllers.effectiveness`), it is predicted with the identified loss of its command
instead of its estimate held (:mod:`cavftc.controllers.prediction`, "Multiplicative faults";
``effectiveness_log`` lists the identifications).  Held, the estimate had the compare preset's car
that lost 90 % of its actuator run ahead of its plan while it braked, and the FTC moved the car behind
it into the space it then failed to clear (seeds 226015437, 511042803: 3 and 5 cars, none without the
FTC).

**Scope** (decided at every re-optimisation, :meth:`CollaborativeFTC._scope`).  Only a declared
faulty vehicle that is on the road counts, and only while its estimate is not *quiet*: once
:math:`|\hat f_i|` has stayed below the diagnosis threshold for ``quiet_time`` (2 s), the fault
no longer counts (the increment (17a), :math:`\theta \hat f_i \dot p_j`, vanishes with
:math:`\hat f_i` too) until the estimate rises again (a fault declared by a transient of the
estimate: the FTC goes on acting on it only while the estimate says there is one).  Every driving
vehicle's path over the prediction window + tail [t, t + T_w + tail] is estimated: a faulty
vehicle's by the prediction with its estimate held (:mod:`cavftc.controllers.prediction`, with its
coupled predecessors), every other one's as its reserved profile shifted by its present offset
from it, and so is the reserved path of every vehicle due to enter within the window (from its
start; it is predicted from its entry, never tuned).  A healthy driving vehicle is *tuned* when

* its route can meet a faulty vehicle's (their footprint covers can touch somewhere: shared
  lanes, merges, crossings; :func:`cavenv.route_pairs.routes_meet`), and at some sample of the window
  while both are on the road their centres come closer than ``scope_distance`` (20 m); or
* the FTC has displaced it (Delta r_p != 0) and its path still comes that close to another
  vehicle's on a route that can meet its own: off its reservation, the reservation no longer
  keeps it clear (its neighbours are predicted, not tuned: the scope does not spread along the
  traffic).

*Predicted* (their rows enter J, the constraints and the supervisor; untuned) are the tuned and
the faulty vehicles, the vehicles still being released, the coupled followers of these two
(transitively: a set-point change reaches them through the coupling however far back they follow;
left out, a car coupled 100 m behind a tuned one was slowed by it unpredicted and rear-ended by its
own follower: ``sample_draw(20261218, 366)``), every vehicle whose path comes within
``scope_distance`` + ``bound`` (the largest displacement a tuned vehicle's set-point allows) of one
of those on a route that can meet it, and the coupled predecessors of all of them (transitively: a
follower's prediction needs its predecessor's).  Only pairs with a vehicle
that z moves (a tuned one or a coupled follower of one) are constrained.  So a decision costs
with the vehicles near the faulty one, not with the traffic on the road.

**Stand-down.**  A vehicle that leaves the scope is released: its increment ramps to 0,

.. math:: \Delta r_{p,j} \leftarrow \mathrm{sgn}(\Delta r_{p,j})\,\max(|\Delta r_{p,j}| - \rho h, 0)

at every decision step h, at the rate :math:`\rho` = :func:`release_rate` [m/s] at which such a
staircase changes the vehicle's command :math:`k_p (r_p - p) - k_d \dot p` by at most
``release_accel`` (0.5 m/s^2: :math:`\rho` = 1.19 m/s for k_p = 1, k_d = 2), on top of its
planned acceleration (at most ``comfort_accel``).  All released vehicles ramp at the same rate,
so the offset between two of them, :math:`|\Delta r_a - \Delta r_b|`, never grows.  While a
fault counts the optimiser predicts the ramps as known inputs.  Once no fault counts (the
faulty vehicle has left, or its estimate is quiet) the fault is not optimised for any more, and every
``reopt_interval`` the stand-down checks the vehicles of the accepted plan that the scope's
second rule still holds (displaced, their path near another's, :meth:`_stand_down`): the ramp of
all of them, predicted exactly (per decision step) on the limited plant, against the plan
continued; the ramp is taken when no circle pair-sample of it falls below its reference where
the plan keeps it, nor below the plan's where the plan does not, or when it has less contact,
and the plan goes on otherwise, unless the plan continued has a contact itself: then those
vehicles are optimised once more as above, with no fault (J and the constraints alone, from the
same three fallbacks), and the new plan goes on.  (Releasing at once, a car the FTC had pushed 21 m
ahead of its reservation and was about to hold back for a crossing car drove into that car 3 s
after the faulty one left: ``sample_draw(4242, 686)``; keeping a plan that had a contact, because
the ramp had one where the plan had none, a car held 30 m ahead of its reservation drove into a
crossing one 14 s after the faulty one left: ``sample_draw(4242, 343)``.)  The vehicles the scope
no longer holds ramp at once.  Once every increment is 0 and no fault counts, the FTC returns exactly 0 and neither
predicts nor optimises; it engages again when a fault counts again (declared on the road, its
estimate not quiet).

**The plant's limits** (:mod:`cavenv.vehicle_limits`).  The prediction stays linear
(:mod:`cavftc.controllers.prediction`) and the limits are constraint rows: the command
:math:`a = k_p (r^* + \Delta r - p) - k_d \dot p + u^c + \hat f` of every vehicle z moves at every
physics step within :math:`[-b_{max}, a_{max}]` and its speed within [0, M] at every sample, in the
same rows as the speed rooms (the supervisor's at every physics step, the solver's penalty at the
first step of every sample).  A plan that keeps them is predicted exactly by the linear model,
because on it the limited plant is the linear one.  A set-point jump shows in these rows: a
jump of Delta r by d changes the command by k_p d at once.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
from numba import njit
from threadpoolctl import ThreadpoolController

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput
from cavenv.geometry import Intersection, route_pose
from cavenv.group_model import DiscreteVehicle
from cavenv.route_pairs import N_CIRCLES, circle_cover, routes_meet
from cavenv.schedule import profile_eval

from .effectiveness import EffectivenessMonitor, commanded_accel
from .position_jump import PositionJumpMonitor
from .prediction import (
    WindowPrediction,
    advanced_by_age,
    predict_window,
    reserved_after,
    route_lengths,
    window_grid,
    with_followers,
    with_predecessors,
)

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
    :param scope_distance: [m] centre distance within which a vehicle's path comes to a faulty
        one's for the vehicle to be in scope (module docstring, "Scope").
    :param release_accel: [m/s^2] the most the stand-down ramp may change a vehicle's command
        (:func:`release_rate`).
    :param bound: [m] the FTC's bound on |Delta r_p| (the config's ``max_delta_r`` if smaller).
    :param quiet_time: [s] a declared fault whose estimate has stayed below the diagnosis
        threshold this long no longer counts (module docstring, "Scope").
    """

    def __init__(self, variant: str = "constrained", window: float = 10.0, n_blocks: int = 5,
                 reopt_interval: float = 2.0, reopt_change: float = 0.25, margin: float = 1.0,
                 speed_stride: int = 1, penalty: float = 1e3, reopt_min_interval: float = 0.5,
                 tail: float = 5.0, scope_distance: float = 20.0, release_accel: float = 0.5,
                 bound: float = 30.0, quiet_time: float = 2.0):
        if variant not in VARIANTS:
            raise ValueError(f"variant: {variant!r} is not one of {list(VARIANTS)}")
        if window <= 0 or n_blocks < 1 or reopt_interval <= 0 or reopt_change <= 0 or margin < 0 \
                or speed_stride < 1 or reopt_min_interval < 0 or tail < 0 or not scope_distance > 0 \
                or not release_accel > 0 or not bound > 0 or not quiet_time > 0:
            raise ValueError("window, reopt_interval, reopt_change, scope_distance, release_accel must be > 0, "
                             "n_blocks and speed_stride >= 1, "
                             f"margin >= 0; got window={window}, n_blocks={n_blocks}, "
                             f"reopt_interval={reopt_interval}, reopt_change={reopt_change}, margin={margin}, "
                             f"speed_stride={speed_stride}, tail={tail} (>= 0), scope_distance={scope_distance}, "
                             f"release_accel={release_accel}, bound={bound}, quiet_time={quiet_time} (> 0)")
        self.variant = variant
        self.name = "ftc" if variant == "constrained" else "ftc_paper"
        self.window, self.n_blocks = window, n_blocks
        self.reopt_interval, self.reopt_change = reopt_interval, reopt_change
        self.reopt_min_interval = reopt_min_interval
        self.margin, self.speed_stride = margin, speed_stride
        self.penalty, self.tail = penalty, tail
        self.scope_distance, self.release_accel, self.bound = scope_distance, release_accel, bound
        self.quiet_time = quiet_time
        self.cfg: CAVConfig | None = None
        self.log: list[dict] = []

    # ------------------------------------------------------------------ Controller API
    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.cfg = config
        self._bound = min(self.bound, config.max_delta_r)
        self.inter = Intersection(config.intersection)
        self._can_meet = routes_meet(config)
        self.release_rate = release_rate(config, self.release_accel)
        N = config.max_vehicles
        self._plan: np.ndarray | None = None    # (K, N) the increments [m] of the accepted plan
        self._plan_tuned = np.zeros(N, dtype=bool)  # the vehicles that plan tunes
        self._tuned = np.zeros(N, dtype=bool)   # in scope (module docstring): tuned by the optimiser
        self._t_opt = -np.inf
        self._t_grid = -np.inf  # where the accepted plan's block grid starts [s]
        self._t_check = -np.inf  # the stand-down's last check [s]
        self._f_opt = 0.0
        self._faulty_opt: tuple = ()
        self._block = -1
        self._per = window_grid(config.decision_dt, self.window, self.n_blocks)[1]  # samples per block
        self._hold = np.zeros(N)                # Delta r_p [m] applied now
        self._loud = np.full(N, -np.inf)        # when each estimate was last at the threshold or above [s]
        self._jumps = PositionJumpMonitor(config)  # position-sensor faults seen in the messages
        self._effect = EffectivenessMonitor(config)  # losses of effectiveness seen in the estimates
        self._applied = np.zeros(N)                  # Delta r_p [m] returned at the last decision
        self.log = []
        self.scope_log: list[dict] = []         # every scope decision: t, tuned, predicted (global indices)

    def act(self, obs: ControllerInput) -> np.ndarray:
        dr = self._decide(obs)
        self._applied = dr[:, 0].copy()
        return dr

    def _decide(self, obs: ControllerInput) -> np.ndarray:
        if self.cfg is None:
            raise RuntimeError("CollaborativeFTC.act() before reset()")
        N = obs.X.shape[0]
        dr = np.zeros((N, 2))
        self._hold[~obs.active] = 0.0
        obs = self._sensor_corrected(obs)
        # every decision starts from the states now, not as they were sent (a lossy channel's are old)
        obs = replace(obs, X=advanced_by_age(self.cfg, obs.X, obs.age, obs.r_nominal[:, 0] + self._hold, obs.f_hat))
        # only a declared fault on the road whose estimate is not quiet counts: once the faulty vehicle has
        # left, or its estimate has stayed below the threshold for quiet_time, the FTC stands down
        self._loud[np.abs(obs.f_hat) >= self.cfg.diagnosis.threshold] = obs.t
        faulty = obs.detected & obs.active & (obs.t - self._loud <= self.quiet_time + 1e-9)
        self._effect.update(obs.t, commanded_accel(self.cfg, obs, np.where(obs.active, self._applied, 0.0)),
                            obs.f_hat, obs.detected, obs.active)
        if not faulty.any():
            self._faulty_opt = ()
            if not self._hold.any():
                self._plan = None
                self._tuned[:] = False
                self._plan_tuned[:] = False
                return dr  # (17): no fault on the road and nothing to release: exactly zero
            self._stand_down(obs)
            self._apply_plan(obs.t)
            dr[:, 0] = np.where(obs.active, self._hold, 0.0)
            return np.clip(dr, -self._bound, self._bound)
        primary = int(np.flatnonzero(faulty)[np.argmax(np.abs(obs.f_hat[faulty]))])
        f = float(obs.f_hat[primary])
        key = tuple(np.flatnonzero(faulty))
        since = obs.t - self._t_opt
        changed = (abs(f - self._f_opt) > self.reopt_change * max(abs(self._f_opt), 1e-3)
                   and since >= self.reopt_min_interval - 1e-9)
        stale = (since >= self.reopt_interval - 1e-9 or changed or key != self._faulty_opt)
        if stale:
            tuned, predicted = self._scope(obs, faulty)
            self.scope_log.append({"t": obs.t, "tuned": np.flatnonzero(tuned), "predicted": np.flatnonzero(predicted)})
            self._tuned = tuned
            self._release_step()  # the vehicles out of scope ramp to 0, from now on
            if tuned.any():
                with _blas().limit(limits=1, user_api="blas"):
                    self._optimise(obs, faulty, f, tuned, predicted)
            else:
                self._plan = None
                self._plan_tuned[:] = False
            self._t_opt, self._f_opt, self._faulty_opt = obs.t, f, key
            self._t_check = obs.t
        else:
            self._release_step()
        self._apply_plan(obs.t)
        dr[:, 0] = np.where(obs.active & ~faulty, self._hold, 0.0)
        return np.clip(dr, -self._bound, self._bound)

    @property
    def effectiveness_log(self) -> list[dict]:
        """The losses of effectiveness identified and dropped (t [s], vehicle, loss;
        :mod:`cavftc.controllers.effectiveness`)."""
        return list(self._effect.log)

    @property
    def sensor_log(self) -> list[dict]:
        """The position-sensor faults identified from the messages (t [s], vehicle, offset [m];
        module docstring, "Sensor faults")."""
        return list(self._jumps.log)

    def _sensor_corrected(self, obs: ControllerInput) -> ControllerInput:
        """The input with the cars whose messages jumped (:mod:`cavftc.controllers.position_jump`)
        declared faulty, their reported positions less the identified offset m_hat and their fault
        estimate the equivalent actuator fault -k_p m_hat [m/s^2] (module docstring, "Sensor faults")."""
        self._jumps.update(obs.t, obs.X, obs.age, obs.active, obs.route)
        m = self._jumps.identified & obs.active
        if not m.any():
            return obs
        X, f_hat = obs.X.copy(), obs.f_hat.copy()
        X[m, 0] -= self._jumps.offset[m]
        f_hat[m] = -self.cfg.vehicle.kp * self._jumps.offset[m]
        return replace(obs, X=X, f_hat=f_hat, detected=obs.detected | m)

    def _since_grid(self, t: float) -> int:
        """Decision steps since the accepted plan's block grid started (0 with no plan)."""
        return 0 if self._plan is None else int(round((t - self._t_grid) / self.cfg.decision_dt))

    def _apply_plan(self, t: float) -> None:
        """The accepted plan's increments of its vehicles, block by block."""
        if self._plan is None:
            return
        k = self._since_grid(t) // self._per
        if k != self._block:  # a new sub-interval: theta f_hat X_j, held over it (Sec. V.C)
            self._block = k
            # the last block goes on after the window, as predicted (the tail)
            self._hold[self._plan_tuned] = self._plan[min(k, self.n_blocks - 1), self._plan_tuned]

    def _stand_down(self, obs: ControllerInput) -> None:
        """No declared faulty vehicle on the road, some increments not 0: the stand-down of the
        module docstring.  Every ``reopt_interval`` the vehicles of the accepted plan that the
        scope still holds (displaced, near another's path) are checked: released (the ramp) if
        the ramp is no less safe on the limited plant than the plan, else the plan goes on."""
        if obs.t - self._t_check < self.reopt_interval - 1e-9:
            self._release_step()
            return
        self._t_check = obs.t
        none = np.zeros_like(obs.active)
        tuned, predicted = self._scope(obs, none)
        tuned &= self._plan_tuned
        self._tuned = tuned
        self._release_step()
        if tuned.any():
            with _blas().limit(limits=1, user_api="blas"):
                P = predict_window(self.cfg, obs.t, obs.X, predicted, obs.pred, obs.plan, obs.f_hat, none,
                                   self.window, self.n_blocks, route=obs.route, tail=self.tail, tuned=tuned,
                                   release=self._hold, release_rate=self.release_rate, bound=self._bound,
                                   elapsed=self._since_grid(obs.t) % self._per)
                keep = self._status_quo(obs.t, P)
                release, contact = self._release_check(P, obs, keep)
                if not release and contact:  # the plan continued runs into a contact: optimise, no fault
                    self._optimise(obs, none, 0.0, tuned, predicted)
                    self._t_opt = obs.t
            self.scope_log.append({"t": obs.t, "tuned": np.flatnonzero(tuned), "predicted": np.flatnonzero(predicted),
                                   "stand_down": "release" if release else "optimise" if contact else "keep"})
            if not release:
                return
        self._tuned[:] = False
        self._plan = None
        self._plan_tuned[:] = False

    def _release_check(self, P: WindowPrediction, obs: ControllerInput, keep: np.ndarray) -> tuple[bool, bool]:
        """(release, contact): is the stand-down ramp of the tuned vehicles of P no less safe than
        the plan ``keep`` (stacked like z), both on the limited plant: no circle pair-sample of
        :meth:`_pair_references` below its reference where the plan keeps it, nor below the plan's
        where the plan does not, or less contact than the plan's; and does the plan have a contact
        (covers closer than touching + 0.1 m)?"""
        a, b, s, ca, cb, ref = self._pair_references(P, obs)
        route_idx = np.ascontiguousarray(obs.route[P.idx])
        offsets, radius = self._circles()

        def margins(X):
            p = np.ascontiguousarray(X[:, :, 0])
            return _circle_gaps(self.inter.table, route_idx, p, offsets, a, b, s, ca, cb)[0] - ref

        d = self._hold[P.idx[P.tuned]]
        steps = np.arange(len(P.t) - 1)[:, None]
        ramp = self._ramped(d[None], self.release_rate * self.cfg.decision_dt * steps)
        m_rel, m_keep = margins(P.limited_states_of(ramp)), margins(P.limited_states(keep))
        touch = 2.0 * radius + 0.1 - ref
        depth = [float(np.sum(np.minimum(m - touch, 0.0) ** 2)) for m in (m_rel, m_keep)]
        contact = depth[1] > ACCEPT_TOL ** 2
        if np.all(m_rel >= np.minimum(m_keep, 0.0) - ACCEPT_TOL):
            return True, contact
        return (bool(np.all(m_rel >= np.minimum(m_keep, touch) - ACCEPT_TOL))
                and depth[0] < depth[1] - ACCEPT_TOL ** 2), contact

    def _release_step(self) -> None:
        """One decision step of the stand-down ramp of every vehicle out of scope:
        Delta r_p <- sgn(Delta r_p) max(|Delta r_p| - rho h, 0), rho = ``release_rate`` [m/s]."""
        rel = ~self._tuned
        self._hold[rel] = self._ramped(self._hold[rel], self.release_rate * self.cfg.decision_dt)

    @staticmethod
    def _ramped(d: np.ndarray, amount) -> np.ndarray:
        """The stand-down ramp from increments d [m] once it has taken ``amount`` = rho t [m] off
        (broadcast): sgn(d) max(|d| - amount, 0)."""
        return np.sign(d) * np.maximum(np.abs(d) - amount, 0.0)

    # ------------------------------------------------------------------ scope
    def _samples(self) -> int:
        """Samples of the window + tail, as :func:`predict_window` takes them."""
        return window_grid(self.cfg.decision_dt, self.window, self.n_blocks, self.tail)[0]

    def _scope(self, obs: ControllerInput, faulty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tuned, predicted) (N,) bool: the scope rule of the module docstring."""
        cfg = self.cfg
        t = obs.t + cfg.decision_dt * np.arange(self._samples() + 1)
        # the vehicles on the road and those reserved to enter within the window (predicted from their entry)
        start = obs.plan[:, 0, 0]
        road = obs.active | (reserved_after(start, obs.t, cfg.dt) & (start <= t[-1]))
        act = np.flatnonzero(road)
        driving = obs.active[act]
        length = route_lengths(cfg.intersection)[obs.route[act]]
        # every vehicle's path over the window: its reserved profile, a driving one's shifted by its present offset
        plan_p = _plan_positions(obs.plan, act, t)
        est = plan_p + np.where(driving, obs.X[act, 0] - plan_p[0], 0.0)[None]
        pos = {int(g): k for k, g in enumerate(act)}
        if faulty.any():  # the faulty vehicles': predicted with their estimates (and the predecessors they follow)
            core = with_predecessors(faulty, obs.pred, obs.active)
            f_add, loss = self._fault_model(obs, faulty)
            Pf = predict_window(cfg, obs.t, obs.X, core, obs.pred, obs.plan, f_add, faulty, self.window,
                                self.n_blocks, route=obs.route, tail=self.tail, tuned=np.zeros_like(faulty),
                                bound=self._bound, loss=loss)
            for k, g in enumerate(Pf.idx):
                if faulty[g]:
                    est[:, pos[int(g)]] = Pf.x_nom[:, k, 0]
        on = (est < length[None]) & (t[:, None] >= start[act][None])
        xy = self.inter.poses(np.broadcast_to(obs.route[act], est.shape), est)[..., :2]

        def near(a: np.ndarray, reach: float) -> np.ndarray:
            """(n_act,) bool: may meet one of the vehicles ``a`` (positions in ``act``): routes that
            meet, both on the road, centres closer than ``reach`` [m] at some sample."""
            out = np.zeros(len(act), dtype=bool)
            for k in a:
                d = np.linalg.norm(xy - xy[:, k:k + 1], axis=-1)
                d = np.where(on & on[:, k:k + 1], d, np.inf).min(axis=0)
                out |= (d < reach) & self._can_meet[obs.route[act], obs.route[act[k]]]
            return out

        f_pos = np.array([pos[int(g)] for g in np.flatnonzero(faulty)], dtype=np.int64)
        healthy = ~faulty[act]
        tuned_l = near(f_pos, self.scope_distance) & healthy & driving
        # a vehicle the FTC has displaced (Delta r != 0) stays tuned while its path comes near another's:
        # it is off its reservation, so the reservation no longer keeps it clear of its neighbours (its
        # neighbours are predicted, not tuned: the scope does not spread along the traffic)
        for k in np.flatnonzero((self._hold[act] != 0.0) & healthy & ~tuned_l):
            others = near(np.array([k]), self.scope_distance)
            others[k] = False
            tuned_l[k] = others.any()
        tuned = np.zeros_like(faulty)
        tuned[act[tuned_l]] = True
        # predicted: the vehicles z or the stand-down moves (tuned or being released) with their coupled
        # followers, transitively (a set-point change reaches them through the coupling however far back
        # they follow), the faulty ones, every vehicle one of those may meet when moved by up to the bound,
        # and the predecessors of all of them
        moved = np.zeros_like(faulty)
        moved[act[tuned_l | (self._hold[act] != 0.0)]] = True
        moved_l = with_followers(moved, obs.pred, road)[act]
        pred_l = moved_l | ~healthy | near(np.flatnonzero(moved_l), self.scope_distance + self._bound)
        predicted = np.zeros_like(faulty)
        predicted[act[pred_l]] = True
        return tuned, with_predecessors(predicted, obs.pred, road)

    def _fault_model(self, obs: ControllerInput, faulty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r"""(f_add, loss) (N,): the faulty vehicles' predicted faults :math:`f = f_{add} - loss\, a^{cmd}`
        [m/s^2]: the estimate held, or where a loss of effectiveness is identified, that loss
        (:mod:`cavftc.controllers.effectiveness`)."""
        loss = np.where(faulty, self._effect.loss, 0.0)
        return np.where(loss > 0.0, 0.0, obs.f_hat), loss

    # ------------------------------------------------------------------ optimisation
    def _optimise(self, obs: ControllerInput, faulty: np.ndarray, f: float, tuned: np.ndarray,
                  predicted: np.ndarray) -> None:
        cfg = self.cfg
        f_add, loss = self._fault_model(obs, faulty)
        # the new plan keeps the block grid of the plan under way, so that the status quo is a plan
        elapsed = self._since_grid(obs.t) % self._per
        P = predict_window(cfg, obs.t, obs.X, predicted, obs.pred, obs.plan, f_add, faulty,
                           self.window, self.n_blocks, route=obs.route, tail=self.tail, tuned=tuned,
                           release=self._hold, release_rate=self.release_rate, bound=self._bound, loss=loss,
                           elapsed=elapsed)
        z_keep = self._status_quo(obs.t, P)
        if self.variant == "paper":
            z_ls = self._least_squares(P)
            ok = self._constraints_hold(P, z_ls, obs.route)
            z = z_ls if ok else np.zeros_like(z_ls)
            info = {"switch_on": bool(ok)}
        else:
            z, info = self._constrained(P, obs, z_keep)
        Z = z.reshape(self.n_blocks, len(P.tuned))
        self._plan = np.zeros((self.n_blocks, obs.X.shape[0]))
        self._plan[:, P.idx[P.tuned]] = Z
        self._plan_tuned[:] = False
        self._plan_tuned[P.idx[P.tuned]] = True
        self._t_grid, self._block = obs.t - elapsed * cfg.decision_dt, -1
        # the paper's gains of (17a), theta = Delta r / (f_hat p_dot) at each block start (reported;
        # NaN where the car is nearly stopped or f_hat = 0 and (17a) has no gain: its increment applies as planned)
        speed = P.states(z)[np.searchsorted(P.block, np.arange(self.n_blocks))][:, P.tuned, 2]
        gain = (np.abs(speed) > 0.5) & (f != 0.0)
        theta = np.where(gain, Z / np.where(gain, f * speed, 1.0), np.nan)
        a = P.accel(z)[P.a_on_road]
        self.log.append({"t": obs.t, "f_hat": f, "theta": theta, "J_pred": self._J(P, z),
                         "J_pred_zero": self._J(P, 0 * z), "tuned": P.idx[P.tuned].copy(),
                         "n_predicted": len(P.idx), "accel_range": (float(a.min(initial=0.0)),
                                                                    float(a.max(initial=0.0))),
                         "speed_max": float(np.where(P.on_road, P.states(z)[..., 2], -np.inf)[1:, P.affected]
                                            .max(initial=0.0)), **info})

    def _status_quo(self, t: float, P: WindowPrediction) -> np.ndarray:
        """The plan applied now, continued: for the vehicles the last accepted plan tuned, its
        blocks still ahead and its last block held after them (P keeps the plan's block grid, so
        this is the plan exactly); for the others their increment now, held; stacked like z.  The
        receding-horizon fallback: it was predicted feasible when it was accepted."""
        K = self.n_blocks
        g = P.idx[P.tuned]
        out = np.tile(self._hold[g], (K, 1))
        if self._plan is not None:
            shift = self._since_grid(t) // self._per
            rows = np.minimum(np.arange(K) + shift, K - 1)
            was = self._plan_tuned[g]
            out[:, was] = self._plan[rows][:, g[was]]
        return out.ravel()

    def _release_plan(self, P: WindowPrediction) -> np.ndarray:
        r"""The stand-down ramp of the tuned vehicles as a plan, stacked like z: each block holds
        the ramp's increment at its middle :math:`t_k`, :math:`\mathrm{sgn}(d)\max(|d| - \rho t_k,
        0)` from the increments d applied now (a fallback that returns to the reservations
        within the actuators' reach, where z = 0 jumps)."""
        d = self._hold[P.idx[P.tuned]]
        start = np.searchsorted(P.block, np.arange(self.n_blocks))  # the first block may be short
        mid = 0.5 * (start + np.append(start[1:], start[-1] + P.per)) * self.cfg.decision_dt
        return self._ramped(d[None], self.release_rate * mid[:, None]).ravel()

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
        """The paper's check: (6) distance > delta for every pair on the road, (8) speed < M (+ tolerance)."""
        cfg = self.cfg
        X = P.states(z)
        if np.any(X[1:, P.tuned, 2] > cfg.speed_limit + cfg.speed_tolerance):
            return False
        a_max, b_max = self._accel_limits()
        a = P.accel(z)[P.a_on_road]
        if np.any(a > a_max + ACCEPT_TOL) or np.any(a < -b_max - ACCEPT_TOL):
            return False  # the linear prediction would not be the limited plant's
        xy = self._poses(P, X, route)[..., :2]
        d = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
        n = len(P.idx)
        d[:, np.arange(n), np.arange(n)] = np.inf
        both = P.on_road[:, :, None] & P.on_road[:, None, :]  # a car that left or has not entered is no pair
        return bool(np.all((d > cfg.delta) | ~both))

    def _accel_limits(self) -> tuple[float, float]:
        """(a_max, b_max) [m/s^2] of the plant's actuators; infinite with ``vehicle.limits`` off."""
        v = self.cfg.vehicle
        return (v.max_accel, v.max_brake) if v.limits else (np.inf, np.inf)

    def _circles(self):
        """Offsets [m] along the heading and radius [m] of the 3 circles covering a footprint
        (the shared cover of :mod:`cavenv.route_pairs`)."""
        return circle_cover(self.cfg.vehicle.length, self.cfg.vehicle.width, N_CIRCLES)

    def _pair_references(self, P: WindowPrediction, obs: ControllerInput):
        """Pair-samples to keep apart and their references (see :meth:`_constrained`).

        Every pair of predicted (driving) vehicles of which z moves at least one (the others are the
        same in every plan) at every sample while both are on their routes, except pairs on
        routes whose footprint covers never touch (:func:`cavenv.route_pairs.routes_meet`; parallel
        lanes: with Delta r_q = 0 they cannot meet whatever the timing), and for each of the 3 x 3 circle pairs of their
        footprint covers the reference ``max(min(2 r + margin, planned distance - 0.1 m), 2 r + 0.1 m)``.
        """
        n = len(P.idx)
        plan_p = _plan_positions(obs.plan, P.idx, P.t)
        ia, ib = np.triu_indices(n, 1)
        ra, rb = obs.route[P.idx[ia]], obs.route[P.idx[ib]]
        moved = np.zeros(n, dtype=bool)
        moved[P.affected] = True
        # a car that left is gone; a pair that z does not move is the same in every plan
        sel = (self._can_meet[ra, rb] & (moved[ia] | moved[ib]))[None] & P.on_road[:, ia] & P.on_road[:, ib]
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
        aff = P.affected
        Gv_s = Gv[stride][:, aff].reshape(-1, Gv.shape[-1])
        v_nom = np.where(P.on_road[stride][:, aff], P.x_nom[stride][:, aff, 2], np.nan).ravel()
        # the plant's limits (cavftc.controllers.prediction): the command of every affected vehicle at every
        # physics step within [-b_max, a_max], so that on a feasible plan the linear prediction is the
        # limited plant's (the speed rows keep the governor and the floor from acting): at every physics
        # step in the supervisor's rows; the solver's penalty takes them at the first step of
        # every sample, where a block's increment is switched in (ten times fewer rows)
        a_max, b_max = self._accel_limits()

        def limit_rows(stride):
            lim, room = [Gv_s, -Gv_s], [cfg.speed_limit - v_nom, v_nom]
            if np.isfinite(a_max):
                Ga, a_nom = P.Ga[::stride][P.a_on_road[::stride]], P.a_nom[::stride][P.a_on_road[::stride]]
                lim += [Ga, -Ga]
                room += [a_max - a_nom, b_max + a_nom]
            return np.vstack(lim), np.nan_to_num(np.concatenate(room), nan=np.inf)

        Gs, v_room = limit_rows(cfg.substeps)
        Gs_all, v_room_all = limit_rows(1)
        n_speed_rows = 2 * len(v_nom)
        # J = |e0 - Jv z|^2 + z^T W z = |U z - c|^2 + const with U^T U = Jv^T Jv + W: a small
        # residual instead of one per predicted speed keeps the least-squares steps cheap
        Jv = np.sqrt(h) * Gv[1:].reshape(-1, Gv.shape[-1])
        e0 = np.sqrt(h) * (cfg.speed_limit - P.x_nom[1:, :, 2]).ravel()
        nz = Gv.shape[-1]
        Lc = np.linalg.cholesky(Jv.T @ Jv + np.diag(w))
        U, c = Lc.T, np.linalg.solve(Lc, Jv.T @ e0)
        rho = [self.penalty]
        sel = [np.zeros(len(ref_all), dtype=bool)]
        sub: dict = {"ver": 0}  # the selected pair-samples' arrays, taken once per selection

        def set_sel(mask):
            sel[0] = mask
            sub.update(rows=tuple(x[mask] for x in (a_all, b_all, s_all, ca_all, cb_all)), ref=ref_all[mask],
                       ver=sub["ver"] + 1)

        route_idx = np.ascontiguousarray(obs.route[P.idx])
        table = self.inter.table
        offsets, _ = self._circles()
        p_nom = np.ascontiguousarray(P.x_nom[:, :, 0])

        def distances(z, pairs):
            """Circle-pair distances [m] of the pair-samples ``pairs`` (a, b, s, ca, cb), their
            offsets and both headings."""
            p = p_nom + Gp @ z
            return _circle_gaps(table, route_idx, p, offsets, *pairs)

        # residuals and Jacobian keep only the violated rows (the others are 0 in both), of the
        # same masks: both are evaluated at the same z by the solver
        last: list = [None, None]  # the solver asks for the Jacobian where it just took residuals

        def active_rows(z):
            key = (z.tobytes(), rho[0], sub["ver"])
            if last[0] != key:
                gaps = distances(z, sub["rows"])
                speed = Gs @ z - v_room
                last[:] = key, (None, gaps, speed > 0.0, (sub["ref"] - gaps[0]) > 0.0, speed)
            return last[1]

        def residuals(z):
            _, (d, *_), over, short, speed = active_rows(z)
            return np.concatenate([U @ z - c, np.sqrt(rho[0]) * speed[over],
                                   np.sqrt(rho[0]) * (sub["ref"][short] - d[short])])

        def jacobian(z):
            _, (d, dx, dy, ha, hb), over, short, _ = active_rows(z)
            a, b, s = (x[short] for x in sub["rows"][:3])
            d, dx, dy, ha, hb = d[short], dx[short], dy[short], ha[short], hb[short]
            dd = np.maximum(d, 1e-9)
            # circle centres move with p along the heading (curvature neglected: Gauss-Newton)
            ta = (dx * np.cos(ha) + dy * np.sin(ha)) / dd
            tb = (dx * np.cos(hb) + dy * np.sin(hb)) / dd
            dd_dz = ta[:, None] * Gp[s, a] - tb[:, None] * Gp[s, b]
            return np.vstack([U, np.sqrt(rho[0]) * Gs[over], -np.sqrt(rho[0]) * dd_dz])

        everything = (a_all, b_all, s_all, ca_all, cb_all)
        n_speed = len(v_room_all)

        def rows(z):
            """Every constraint's margin: speed rooms [m/s], acceleration rooms [m/s^2], then circle
            pair-samples [m]."""
            return np.concatenate([v_room_all - Gs_all @ z, distances(z, everything)[0] - ref_all])

        def plant_rows(z):
            """:func:`rows` with the circle pair-samples on the limited plant's positions
            (:meth:`WindowPrediction.limited_states`): what the supervisor judges plans by."""
            p = np.ascontiguousarray(P.limited_states(z)[:, :, 0])
            gaps = _circle_gaps(table, route_idx, p, offsets, *everything)[0]
            return np.concatenate([v_room_all - Gs_all @ z, gaps - ref_all])

        def margins(z):
            """Smallest speed [m/s] or acceleration [m/s^2] room and the margin of every circle
            pair-sample [m]."""
            r = rows(z)
            return r[:n_speed].min(initial=np.inf), r[n_speed:]

        def shortfall(r):
            """Squared violations summed (the penalty's measure of a plan)."""
            return float(np.sum(np.minimum(r, 0.0) ** 2))

        touch = 2.0 * self._circles()[1] + 0.1 - ref_all  # circles touching (+ 0.1 m), as a margin row

        def contact(r):
            """Squared depths [m^2] of the pair-samples whose circles come closer than touching."""
            return float(np.sum(np.minimum(r[n_speed:] - touch, 0.0) ** 2))

        def acceptable(r, r_fb):
            """Feasible; or no pair closer than touching where the fallback keeps it apart (nor
            closer than the fallback where it does not), and no larger squared shortfall with no
            speed or command row further past its limit than the fallback's, or less contact."""
            if np.all(r >= -ACCEPT_TOL):
                return True
            gap, gap_fb = r[n_speed:], r_fb[n_speed:]
            if not np.all(gap >= np.minimum(gap_fb, touch) - ACCEPT_TOL):
                return False
            if contact(r) < contact(r_fb) - ACCEPT_TOL ** 2:
                return True
            # and no speed or command row further past its limit than the fallback's
            lim_ok = np.all(r[:n_speed] >= np.minimum(r_fb[:n_speed], 0.0) - ACCEPT_TOL)
            return bool(lim_ok) and shortfall(r) <= shortfall(r_fb)

        m = self._bound
        z_release = self._release_plan(P)
        options = [(z_keep, plant_rows(z_keep)), (np.zeros(nz), plant_rows(np.zeros(nz))),
                   (z_release, plant_rows(z_release))]
        (_, r_keep), (_, r_zero) = options[:2]

        # the contact of every vehicle pair under a plan: its deepest pair-sample [m]
        _, pair = np.unique(a_all * len(P.idx) + b_all, return_inverse=True)
        n_pairs = pair.max(initial=-1) + 1

        def ranked(plans):
            """Positions of ``plans`` [(z, rows)] in order of their contact in excess of the least
            any of them has, pair by pair (summed squares), then of their shortfall."""
            depth = np.zeros((len(plans), n_pairs))
            for o, (_, r) in enumerate(plans):
                np.maximum.at(depth[o], pair, np.maximum(touch - r[n_speed:], 0.0))
            excess = np.sum((depth - depth.min(axis=0)) ** 2, axis=1)
            return sorted(range(len(plans)), key=lambda o: (excess[o], shortfall(plans[o][1])))

        def solve_from(fallback, r_fallback):
            """The optimum from ``fallback``, else the largest step towards it that is acceptable."""
            rho[0] = self.penalty
            z, status = fallback, 0
            set_sel(margins(fallback)[1] < 5.0)
            for _ in range(5):
                z, status = _levenberg_marquardt(residuals, jacobian, z, -m, m)
                v_margin, d_margin = margins(z)
                grown = sel[0] | (d_margin < 5.0)
                if min(v_margin, d_margin.min(initial=np.inf)) >= -ACCEPT_TOL and (grown == sel[0]).all():
                    break
                if (grown == sel[0]).all():
                    rho[0] *= 10.0
                else:
                    set_sel(grown)
            for share in (1.0, 0.5, 0.25):
                candidate = fallback + share * (z - fallback)
                r_cand = plant_rows(candidate)
                if acceptable(r_cand, r_fallback):
                    return candidate, r_cand, share, status
            return fallback, r_fallback, 0.0, status

        order = ranked(options)
        fallback, r_fallback = options[order[0]]
        candidate, r_cand, share, status = solve_from(fallback, r_fallback)
        if contact(r_cand) > ACCEPT_TOL ** 2:
            # still a contact: the optimum from each other option too, and the best of all of them
            tried = [(candidate, r_cand, share, status)] + [solve_from(*options[o]) for o in order[1:]]
            candidate, r_cand, share, status = tried[ranked([(c, r) for c, r, *_ in tried])[0]]
        low = {name: float(r.min(initial=np.inf)) for name, r in (("worst_margin", r_cand),
                                                                  ("worst_speed_room", r_cand[:n_speed_rows]),
                                                                  ("worst_accel_room", r_cand[n_speed_rows:n_speed]),
                                                                  ("worst_accel_room_fallback",
                                                                   r_fallback[n_speed_rows:n_speed]),
                                                                  ("worst_margin_keep", r_keep),
                                                                  ("worst_margin_zero", r_zero))}
        return candidate, {"solver_status": status, "accepted": share, **low,
                           "n_pair_constraints": int(sel[0].sum()), "penalty": rho[0]}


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


def release_rate(cfg: CAVConfig, accel: float, horizon: float = 30.0) -> float:
    """The stand-down ramp's rate rho [m/s] (module docstring): the largest at which a set-point
    ramp, one step of rho h per decision step h as the FTC applies it, changes the command
    k_p (r - p) - k_d p_dot of the vehicle's loop by at most ``accel`` [m/s^2].

    The loop is linear, so that change is rho times the one of a unit-rate staircase, which is
    simulated with the plant's exact ZOH of the loop (:class:`cavenv.group_model.DiscreteVehicle`)
    from rest over ``horizon`` [s] (k_p = 1 /s^2, k_d = 2 /s: 0.42 m/s^2 per m/s, rho = 1.2 m/s for
    0.5 m/s^2)."""
    v = cfg.vehicle
    d = DiscreteVehicle.from_config(v, cfg.dt)
    x = np.zeros(4)
    peak = 0.0
    for k in range(int(round(horizon / cfg.dt))):
        r = cfg.decision_dt * (k // cfg.substeps + 1)  # +h [m] at the start of every decision step
        peak = max(peak, abs(v.kp * (r - x[0]) - v.kd * x[2]))
        x = d.Phi @ x + d.Gamma_r[:, 0] * r
    return accel / peak


@njit(cache=True)
def _plan_positions(phases, idx, t):
    """(len(t), len(idx)) reserved positions s [m] of vehicles ``idx`` at times t [s]."""
    out = np.empty((t.shape[0], idx.shape[0]))
    for a in range(t.shape[0]):
        for b in range(idx.shape[0]):
            out[a, b] = profile_eval(phases[idx[b]], t[a])[0]
    return out
