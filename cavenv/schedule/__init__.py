r"""Nominal set-points r*: demand, speed profiles, and a conflict-aware FCFS reservation.

**Demand.**  ``batch`` mode (the paper, Sec. VI): N vehicles (random in [n_min, n_max],
Sec. VII.A) stand on the approaches at t = 0, at least ``batch_gap`` apart in a lane.
``poisson`` mode: arrivals per approach at ``rate`` [veh/s], shifted so the first is at
t = 0, at most ``n_max`` in all.  Routes follow ``turn_probs``.  Vehicles enter at M.

**Speed profile.**  A vehicle's planned position s(t) [m] along its route is piecewise
constant-acceleration: cruise at M, a *dip* (decelerate at ``comfort_accel`` to v_c, hold
for T_h, accelerate to v_box) ending ``b`` metres before the crossing box, cross the box at
v_box = min(M, sqrt(a_lat R)) (R the turn radius; M when straight), then accelerate back to
M.  Stored as phases ``(t_k, s_k, v_k, a_k)``.

**Reservation.**  Vehicles are taken first come, first served in order of their free-flow
arrival at the box.  For each, candidate dips are tried in a fixed order, deeper and longer
ones later (v_c falling from v_box to 0 in 0.2 m/s steps, then a standstill T_h growing in
0.1 s steps; for each, the stopping point ``b`` moving back for queues); the first whose planned footprint, inflated by
``schedule_margin``, never touches a planned footprint of an earlier vehicle and keeps centres
more than delta + margin apart on a ``schedule_dt`` grid is reserved.  A vehicle for which no
dip works enters the map later, in whole seconds of insertion wait (as SUMO's insertion
backlog); the backlog of an entry lane is first in, first out, so a vehicle never enters before
the one ahead of it in its lane, and once one cannot enter before the horizon, neither can those
behind it (their slots stay empty).

**Signalized references** (``scheduler.kind``; :mod:`cavenv.signal_plan` has the timing, the
box occupancy and the movement conflicts).  The same reservation, demand, insertion backlog and
footprint check (among all vehicles, so lanes still queue and same-phase vehicles stay apart),
with one more constraint on each candidate and a candidate set that can stop at the stop line
(:func:`make_stop_phases`: brake to rest at the stop line or a queue place, hold, accelerate
towards M and brake back to v_box at the box entry, cross the box no faster than v_box; nine
phases ``(t_k, s_k, v_k, a_k)``, the dip's seven padded with copies of its final cruise).  A car
that stops far back thus drives up at the speed a queue discharges with, not at the turn speed
(an earlier profile held v_box from the stop to the box exit: turning cars stopped 100 m back
crawled there at 5-6 m/s and the light served 22 veh/min against SUMO's 27):

- ``fixed_time``: the FCFS dips that do not stand still, then stops, nearest place first, each with
  standstills growing in STANDSTILL_STEP.  A vehicle enters the box (front past its edge) only in a
  green of its phase, or in the amber after it when at the amber's onset it could not have stopped
  before the box at ``comfort_accel``; at least one saturation headway 1 / ``saturation_flow`` after the
  vehicle ahead in its lane entered (the lane discharges at the flow Webster's timing assumes, 2 s by
  default, as SUMO's drivers with tau = 1 s do: 2.0-2.3 s); its rear leaves the box BOX_TIME_MARGIN
  before the next green of any phase serving a conflicting movement (amber + all-red are the clearance;
  docs/design.md, note 14).
- ``all_way_stop``: stops at the stop line only, holding at least ``stop_time``, leaving as early as
  possible (arriving braking at ``comfort_accel`` and holding, or braking gently to arrive late and
  holding ``stop_time``).  First stopped, first to go: no vehicle leaves the stop line before one
  that stopped there earlier.  Conflicts are resolved where the paths actually cross, as SUMO's
  ``allway_stop`` junction resolves them at its conflict points: vehicles of conflicting movements
  may be in the box together while the reservation's footprint check keeps them apart (an earlier
  version kept conflicting movements out of the box together, which halved the capacity:
  17-18 veh/min against SUMO's 31-33 on the same arrivals).
  Vehicles queue on the approach by slowing early (no second stop behind a vehicle at the line).

**Unmet demand.**  :func:`check_demand` refuses, before any scheduling, demand that cannot be
met by construction: a turn that cannot slow from M to its box speed on the approach, or more
vehicles than can enter the map within the horizon even one closest headway apart.
:func:`build_scenario` warns (:class:`UnmetDemandWarning`) when fewer vehicles could be
scheduled than the demand asked for, and shows a progress bar while it schedules many.

**Set-point.**  With the PD loop and coupling of (2), the set-point that makes the vehicle
follow s(t) exactly in the fault-free case is

.. math:: r^*_p = s + \big(\ddot s + k_d \dot s - \rho\, k_c(\dot s_j - \dot s)\big)/k_p,
          \qquad r^*_q = 0,

which includes the lead (k_d/k_p) v of docs/design.md, note 1 and cancels the coupling term
(``j`` the coupled predecessor, rho = 1 while coupled).
"""

from .demand import UnmetDemandWarning, check_demand, draw_demand, same_lane_spacing
from .profiles import (
    DIP_SPEED_STEP,
    MAX_STANDSTILL,
    N_PHASES,
    STANDSTILL_STEP,
    box_speed,
    make_phases,
    make_stop_phases,
    profile_eval,
    time_to_reach,
)
from .reservation import FAULT_NONE, INSERTION_WAIT, Scenario, build_scenario
from .setpoints import nominal_setpoints, plan_setpoints, setpoint_p

__all__ = ["DIP_SPEED_STEP", "FAULT_NONE", "INSERTION_WAIT", "MAX_STANDSTILL", "N_PHASES", "STANDSTILL_STEP",
           "Scenario", "UnmetDemandWarning", "box_speed", "build_scenario", "check_demand", "draw_demand",
           "make_phases", "make_stop_phases", "nominal_setpoints", "plan_setpoints", "profile_eval",
           "same_lane_spacing", "setpoint_p", "time_to_reach"]
