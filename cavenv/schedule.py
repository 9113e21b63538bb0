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
through the box no faster than v_box; the same seven phases ``(t_k, s_k, v_k, a_k)``):

- ``fixed_time``: the FCFS dips that do not stand still, then stops, nearest place first, each with
  standstills growing in STANDSTILL_STEP.  A vehicle enters the box (front past its edge) only in a
  green of its phase, or in the amber after it when at the amber's onset it could not have stopped
  before the box at ``comfort_accel``; its rear leaves the box BOX_TIME_MARGIN before the next green
  of any phase serving a conflicting movement (amber + all-red are the clearance).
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

which includes the lead (k_d/k_p) v of DESIGN.md note 1 and cancels the coupling term
(``j`` the coupled predecessor, rho = 1 while coupled).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit
from tqdm import tqdm

from .config import FAULT_KINDS, CAVConfig
from .counter_rng import draw_key
from .geometry import APPROACHES, C_LBOX, C_LIN, C_LTOT, C_R, TURNS, Intersection, route_pose
from .safety import rectangles_overlap
from .signal_plan import BOX_TIME_MARGIN, box_span, route_conflicts, signal_plan, stop_line

N_PHASES = 7
FAULT_NONE = -1
DIP_SPEED_STEP = 0.2    # [m/s] between candidate dip speeds v_c
STANDSTILL_STEP = 0.1   # [s] between candidate standstill times T_h
MAX_STANDSTILL = 60.0   # [s] longest standstill tried before the entry waits
INSERTION_WAIT = 1.0    # [s] between insertion attempts of a vehicle that no dip fits
PROGRESS_MIN_VEHICLES = 50  # a build scheduling more vehicles than this shows a progress bar ...
PROGRESS_DELAY = 1.0        # [s] ... once it has run this long


class UnmetDemandWarning(UserWarning):
    """Fewer vehicles could be scheduled to enter within the horizon than the demand asked for."""


@njit(cache=True, inline="always")
def profile_eval(ph: np.ndarray, t: float) -> tuple:
    """Planned (s [m], s_dot [m/s], s_ddot [m/s^2]) at time t [s] of a phase table (P, 4)."""
    k = 0
    for m in range(1, ph.shape[0]):
        if ph[m, 0] <= t:
            k = m
    d = t - ph[k, 0]
    a = ph[k, 3]
    return ph[k, 1] + ph[k, 2] * d + 0.5 * a * d * d, ph[k, 2] + a * d, a


@njit(cache=True)
def _integrate_phases(out, t0, s0, v0, durations, accels, rest_after, s_rest):
    """Fill ``out`` (N_PHASES, 4) with the phase starts (t_k, s_k, v_k, a_k) of constant
    accelerations ``accels`` [m/s^2] held for ``durations`` [s] from (t0 [s], s0 [m], v0 [m/s]);
    after phase ``rest_after`` (-1: none) the vehicle is set exactly at rest at ``s_rest`` [m]."""
    t, s, v = t0, s0, v0
    for k in range(N_PHASES):
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = t, s, v, accels[k]
        d = durations[k]
        s += v * d + 0.5 * accels[k] * d * d
        v += accels[k] * d
        t += d
        if k == rest_after:
            s, v = s_rest, 0.0


@njit(cache=True)
def make_phases(out: np.ndarray, t0: float, s0: float, vmax: float, vc: float, th: float,
                b: float, vbox: float, acc: float, l_in: float, l_box: float) -> bool:
    """Fill ``out`` (P, 4) with the dip profile; False if the dip does not fit before the box."""
    d1 = (vmax * vmax - vc * vc) / (2.0 * acc)
    d3 = (vbox * vbox - vc * vc) / (2.0 * acc)
    s_ds = l_in - b - d1 - vc * th - d3
    if s_ds < s0 - 1e-9:
        return False
    durations = ((s_ds - s0) / vmax, (vmax - vc) / acc, th, (vbox - vc) / acc,
                 (b + l_box) / vbox, (vmax - vbox) / acc, 0.0)
    accels = (0.0, -acc, 0.0, acc, 0.0, acc, 0.0)
    _integrate_phases(out, t0, s0, vmax, durations, accels, -1, 0.0)
    return True


@njit(cache=True)
def _live_commitments(comm_on, n_comm, g_first):
    """Indices of the earlier reservations whose footprint is still on the grid after step
    ``g_first`` (``comm_on[j, 1]`` their last step), and how many: (indices, count)."""
    live = np.empty(n_comm, dtype=np.int64)
    n_live = 0
    for j in range(n_comm):
        if comm_on[j, 1] > g_first:
            live[n_live] = j
            n_live += 1
    return live, n_live


@njit(cache=True)
def _first_feasible(t0, s0, vmax, vbox, acc, l_in, l_box, l_tot, route, table, vcs, ths, bs,
                    grid_dt, n_grid, comm, comm_on, n_comm, hl, hw, dmin):
    """Index (m, k) of the first candidate (vcs[m], ths[m], bs[k]) without conflict, or (-1, -1).

    ``comm`` holds the planned poses of the ``n_comm`` reserved vehicles, vehicle j's grid points
    [comm_on[j, 0], comm_on[j, 1]) from row comm_on[j, 2] on.  Only those still on the map when
    the candidate enters are checked.  Conflicts of successive candidates tend to sit at the same
    time, so the grid points around the last conflict found are checked first.  Candidates share
    their start: all cruise at vmax from (t0, s0), and the standstills (vc = 0) of one stopping
    point b differ only in how long they hold.  A candidate is at the same pose as an earlier one
    until they part (the end of the cruise, or of the shorter hold), so a conflict the earlier
    one met before that is the later one's too (same answer, fewer checks).
    """
    ph = np.empty((N_PHASES, 4))
    dmin2 = dmin * dmin
    g_first = int(math.ceil(t0 / grid_dt - 1e-9))
    live, n_live = _live_commitments(comm_on, n_comm, g_first)
    hint = -1
    g_cruise = n_grid  # earliest conflict found while cruising
    g_hold = np.full(bs.shape[0], n_grid)  # per b: earliest conflict of a standstill before it drove on
    for m in range(vcs.shape[0]):
        for kb in range(bs.shape[0]):
            if not make_phases(ph, t0, s0, vmax, vcs[m], ths[m], bs[kb], vbox, acc, l_in, l_box):
                break
            bad = -1
            if g_cruise < n_grid and ph[1, 0] > g_cruise * grid_dt:
                bad = g_cruise
            elif vcs[m] == 0.0 and g_hold[kb] < n_grid and ph[3, 0] > g_hold[kb] * grid_dt:
                bad = g_hold[kb]
            elif hint >= 0:
                for g in range(max(g_first, hint - 10), min(n_grid, hint + 11)):
                    if _conflict_at(ph, g, grid_dt, l_tot, route, table, comm, comm_on, live, n_live, hl, hw, dmin2):
                        bad = g
                        break
            if bad < 0:
                for g in range(g_first, n_grid):
                    if profile_eval(ph, g * grid_dt)[0] >= l_tot:
                        break
                    if _conflict_at(ph, g, grid_dt, l_tot, route, table, comm, comm_on, live, n_live, hl, hw, dmin2):
                        bad = g
                        break
            if bad < 0:
                return m, kb
            if ph[1, 0] > bad * grid_dt:
                g_cruise = min(g_cruise, bad)
            if vcs[m] == 0.0 and ph[3, 0] > bad * grid_dt:
                g_hold[kb] = min(g_hold[kb], bad)
            hint = bad
            if vcs[m] >= vmax and ths[m] == 0.0:
                break  # no dip at all: every stopping point b gives the same profile
    return -1, -1


@njit(cache=True, inline="always")
def _conflict_at(ph, g, grid_dt, l_tot, route, table, comm, comm_on, live, n_live, hl, hw, dmin2):
    """Does the candidate ``ph`` meet a reserved vehicle ``live[:n_live]`` at grid point g?"""
    s, _, _ = profile_eval(ph, g * grid_dt)
    if s >= l_tot:
        return False
    x, y, h = route_pose(table, route, s, 0.0)
    for q in range(n_live):
        j = live[q]
        if g < comm_on[j, 0] or g >= comm_on[j, 1]:
            continue
        k = comm_on[j, 2] + g - comm_on[j, 0]
        dx, dy = comm[k, 0] - x, comm[k, 1] - y
        if dx * dx + dy * dy < dmin2 or rectangles_overlap(x, y, h, comm[k, 0], comm[k, 1], comm[k, 2], hl, hw):
            return True
    return False


@njit(cache=True)
def _fill_track(ph, route, table, l_tot, grid_dt, n_grid, out):
    """Planned poses on the grid into ``out`` (n_grid, 3) from row 0 on; returns the [first, end)
    grid range."""
    g0 = int(math.ceil(ph[0, 0] / grid_dt - 1e-9))
    g = g0
    while g < n_grid:
        s, _, _ = profile_eval(ph, g * grid_dt)
        if s >= l_tot:
            break
        x, y, h = route_pose(table, route, s, 0.0)
        out[g - g0, 0], out[g - g0, 1], out[g - g0, 2] = x, y, h
        g += 1
    return g0, g


RULE_FIXED_TIME, RULE_ALL_WAY_STOP = 1, 2  # the constraint a signalized scheduler adds to the search


@njit(cache=True)
def make_stop_phases(out: np.ndarray, t0: float, s0: float, vmax: float, dec: float, th: float,
                     s_stop: float, vbox: float, acc: float, l_in: float, l_box: float) -> bool:
    """Fill ``out`` (P, 4) with a stop profile; False if braking from vmax does not fit before s_stop.

    Cruise at vmax [m/s] from (t0 [s], s0 [m]), brake at ``dec`` [m/s^2] to a standstill at
    ``s_stop`` [m] (arriving at t_a), hold ``th`` [s], accelerate at ``acc`` to
    v_x = min(vbox, sqrt(2 acc (l_in + l_box - s_stop))) (so the box is never crossed faster than
    vbox), hold v_x to the box exit l_in + l_box, accelerate back to vmax.  The same seven phases
    as :func:`make_phases`; the standstill is the hold phase 2, from ``out[2, 0]`` = t_a to
    ``out[3, 0]`` = t_a + th.
    """
    s_ds = s_stop - vmax * vmax / (2.0 * dec)
    if s_ds < s0 - 1e-9:
        return False
    s_exit = l_in + l_box
    vx = min(vbox, math.sqrt(2.0 * acc * (s_exit - s_stop)))
    d3 = vx * vx / (2.0 * acc)
    durations = (max(s_ds - s0, 0.0) / vmax, vmax / dec, th, vx / acc, max(s_exit - s_stop - d3, 0.0) / vx,
                 (vmax - vx) / acc, 0.0)
    accels = (0.0, -dec, 0.0, acc, 0.0, acc, 0.0)
    _integrate_phases(out, t0, s0, vmax, durations, accels, 1, s_stop)  # exactly at rest at the stop
    return True


@njit(cache=True)
def time_to_reach(ph: np.ndarray, target: float) -> float:
    """First time [s] the planned profile ``ph`` (P, 4) reaches ``target`` [m] (closed form per phase;
    ``ph[0, 0]`` if it starts beyond).  Within phase k, the first whose end is at or beyond the
    target: s_k + v_k d + a_k d^2 / 2 = target, d = 2 (target - s_k) / (v_k + sqrt(v_k^2 + 2 a_k
    (target - s_k))).  A target at a standstill is reached when the standstill begins."""
    n = ph.shape[0]
    if target <= ph[0, 1]:
        return ph[0, 0]
    for k in range(n):
        if k == n - 1 or ph[k + 1, 1] >= target:
            ds = target - ph[k, 1]
            v, a = ph[k, 2], ph[k, 3]
            root = math.sqrt(max(v * v + 2.0 * a * ds, 0.0))
            if v + root <= 0.0:  # at rest at s_k < target with a <= 0: never reached
                return math.inf
            return ph[k, 0] + 2.0 * ds / (v + root)
    return math.inf


@njit(cache=True)
def _signal_rule_ok(ph, rule, route, s_edge, t_in, t_out, acc, cycle, g_start, g_len, amber, route_phase,
                    conflicting, res, n_res, margin):
    """Does the candidate ``ph`` (entering the box at t_in, leaving at t_out [s]) keep the rule?

    RULE_FIXED_TIME: entry in a green of its phase p, or in the amber after it if at the amber's
    onset it cannot stop before the box edge ``s_edge`` (v^2 / (2 acc) > s_edge - s); out of the
    box ``margin`` before the next green of any phase serving a conflicting route.
    RULE_ALL_WAY_STOP (``res`` rows of the reserved vehicles' standstills, t_a and t_go): first
    stopped, first to go: never stopped after and gone before a reserved vehicle, nor stopped before
    and gone after one (standstill from t_a = ph[2, 0] to t_go = ph[3, 0]).  Conflicting movements
    are kept apart where their paths cross, by the footprint check of the reservation, not here.
    """
    if rule == RULE_FIXED_TIME:
        p = route_phase[route]
        n_cycle = math.floor((t_in - g_start[p]) / cycle)
        green_at = g_start[p] + n_cycle * cycle
        tau = t_in - green_at
        if tau >= g_len[p]:
            if tau >= g_len[p] + amber:
                return False
            s, v, _ = profile_eval(ph, green_at + g_len[p])
            if v * v / (2.0 * acc) <= s_edge - s:
                return False  # it could have stopped when the amber came on
        for q in range(g_start.shape[0]):
            if conflicting[route, q]:
                nxt = g_start[q] + math.ceil((green_at - g_start[q]) / cycle) * cycle
                if nxt <= green_at:
                    nxt += cycle
                if t_out + margin > nxt:
                    return False
        return True
    t_a, t_go = ph[2, 0], ph[3, 0]
    for j in range(n_res):
        if (res[j, 0] < t_a and res[j, 1] > t_go) or (t_a < res[j, 0] and t_go > res[j, 1]):
            return False
    return True


@njit(cache=True)
def _grid_conflict(ph, g_first, hint, grid_dt, n_grid, l_tot, route, table, comm, comm_on, live, n_live, hl, hw,
                   dmin2):
    """First grid point at which ``ph`` meets a reserved vehicle (around ``hint`` first), or -1."""
    if hint >= 0:
        for g in range(max(g_first, hint - 10), min(n_grid, hint + 11)):
            if _conflict_at(ph, g, grid_dt, l_tot, route, table, comm, comm_on, live, n_live, hl, hw, dmin2):
                return g
    for g in range(g_first, n_grid):
        if profile_eval(ph, g * grid_dt)[0] >= l_tot:
            break
        if _conflict_at(ph, g, grid_dt, l_tot, route, table, comm, comm_on, live, n_live, hl, hw, dmin2):
            return g
    return -1


@njit(cache=True)
def _first_feasible_signal(out, rule, t0, s0, vmax, vbox, acc, l_in, l_box, l_tot, route, table, vcs, bs,
                           n_hold, s_line, s_edge, s_leave, grid_dt, n_grid, comm, comm_on, n_comm, hl, hw, dmin,
                           cycle, g_start, g_len, amber, route_phase, conflicting, stop_time, res, n_res,
                           margin):
    """Fill ``out`` with the first candidate that keeps ``rule`` and meets no reserved vehicle; False if none.

    Candidates, in order (``bs`` the stopping offsets b of the FCFS search, multiples of b_step):

    - RULE_FIXED_TIME: first the FCFS dips without a standstill (v_c in ``vcs``, for each b), which
      pass on green; then stops (:func:`make_stop_phases` braking at ``acc``) at the stop line
      ``s_line`` or a queue place s_line - b behind it, the nearest place first and, at each place,
      standstills growing in STANDSTILL_STEP (a place whose approach meets a vehicle standing
      ahead is given up at once: the short cut below);
    - RULE_ALL_WAY_STOP: stops at the stop line, leaving at t_a,min + stop_time + j STANDSTILL_STEP
      (t_a,min: arrival braking at ``acc``), either arriving as early as possible and holding, or
      arriving as late as possible (braking gently, at vmax / (2 (D + vmax / (2 acc))) for an arrival
      D later, from s0 at the latest) and holding ``stop_time``.

    ``s_edge`` / ``s_leave`` are the arclengths [m] at which the vehicle enters / leaves the box.
    The conflict check and its short cuts are those of :func:`_first_feasible`: a conflict met
    while cruising is every later candidate's that cruises past it, and one met during a standstill
    every longer standstill's at the same place.
    """
    ph = out
    dmin2 = dmin * dmin
    g_first = int(math.ceil(t0 / grid_dt - 1e-9))
    live, n_live = _live_commitments(comm_on, n_comm, g_first)
    hint = -1
    g_cruise = n_grid
    g_hold = np.full(bs.shape[0] + 1, n_grid)  # per stop place: earliest conflict before the standstill ends
    n_dips = vcs.shape[0] if rule == RULE_FIXED_TIME else 0
    n_places = bs.shape[0] if rule == RULE_FIXED_TIME else 1
    # t_fast = (s_line - s0) / vmax + vmax / (2 acc): from t0 to the stop line braking at acc; braking at
    # dec instead arrives D = vmax / (2 dec) - vmax / (2 acc) later, at most d_max (braking from s0 on)
    d_max = (s_line - s0) / vmax - vmax / (2.0 * acc)
    n_cand = n_dips * bs.shape[0] + n_hold * (n_places if rule == RULE_FIXED_TIME else 2)
    for c in range(n_cand):
        place = -1  # stop place of a standstill candidate (its short-cut slot), -1: a dip
        if c < n_dips * bs.shape[0]:
            m, kb = c // bs.shape[0], c % bs.shape[0]
            if kb > 0 and vcs[m] >= vmax:
                continue  # no dip at all: every b gives the same profile
            if not make_phases(ph, t0, s0, vmax, vcs[m], 0.0, bs[kb], vbox, acc, l_in, l_box):
                continue
        else:
            c2 = c - n_dips * bs.shape[0]
            if rule == RULE_FIXED_TIME:
                place, j = c2 // n_hold, c2 % n_hold
                if not make_stop_phases(ph, t0, s0, vmax, acc, j * STANDSTILL_STEP, s_line - bs[place], vbox, acc,
                                        l_in, l_box):
                    continue
            else:
                j, late = c2 // 2, c2 % 2
                go = stop_time + j * STANDSTILL_STEP  # the standstill ends at t0 + t_fast + go
                if d_max < 0.0:
                    return False  # cannot stop before the stop line from here
                if late == 0:
                    place = 0
                    dec, th = acc, go
                else:
                    d = min(d_max, go - stop_time)
                    if d <= 0.0:
                        continue
                    dec, th = vmax / (2.0 * (d + vmax / (2.0 * acc))), go - d
                make_stop_phases(ph, t0, s0, vmax, dec, th, s_line, vbox, acc, l_in, l_box)
        if g_cruise < n_grid and ph[1, 0] > g_cruise * grid_dt:
            continue
        if place >= 0 and g_hold[place] < n_grid and ph[3, 0] > g_hold[place] * grid_dt:
            continue
        t_in, t_out = time_to_reach(ph, s_edge), time_to_reach(ph, s_leave)
        if not _signal_rule_ok(ph, rule, route, s_edge, t_in, t_out, acc, cycle, g_start, g_len, amber, route_phase,
                               conflicting, res, n_res, margin):
            continue
        bad = _grid_conflict(ph, g_first, hint, grid_dt, n_grid, l_tot, route, table, comm, comm_on, live, n_live,
                             hl, hw, dmin2)
        if bad < 0:
            return True
        if ph[1, 0] > bad * grid_dt:
            g_cruise = min(g_cruise, bad)
        if place >= 0 and ph[3, 0] > bad * grid_dt:
            g_hold[place] = min(g_hold[place], bad)
        hint = bad
    return False


@dataclass(frozen=True)
class Scenario:
    """Everything static about one episode, as arrays over the vehicle axis (n_max).

    ``present[i]`` is False for vehicle slots unused this episode.  ``start_step[i]`` is the
    physics step at which vehicle i enters at ``phases[i, 0, 1]`` with speed M.

    Slot i < (number of vehicles demanded) holds the i-th demanded vehicle in FCFS order, also
    when it could not be scheduled to enter within the horizon (``present`` False): ``arrival``
    is when it reaches the start of its route (the map edge) at free flow, t_start - s_start / M
    (batch vehicles standing on their approach at t = 0 arrived in the past, at -s_start / M),
    and ``demand_route`` its route.  Its insertion wait is its entry time minus ``arrival``
    (``inserted_late`` for a vehicle that entered at the start of its route).
    """

    present: np.ndarray     # (n,) bool
    route: np.ndarray       # (n,) int64
    entry_lane: np.ndarray  # (n,) int64
    phases: np.ndarray      # (n, N_PHASES, 4) float64: t_k [s], s_k [m], v_k [m/s], a_k [m/s^2]
    start_step: np.ndarray  # (n,) int64
    pred: np.ndarray        # (n,) int64, coupled same-lane predecessor or -1
    fault: np.ndarray       # (n, 4) float64: kind code (-1 none), onset [s], magnitude, duration [s]
    delay: np.ndarray       # (n,) float64 [s]: planned delay at the box against free flow
    inserted_late: np.ndarray  # (n,) float64 [s]: insertion wait when no dip fitted
    arrival: np.ndarray     # (n,) float64 [s]: demanded arrival at the map edge (NaN: no demand in the slot)
    demand_route: np.ndarray  # (n,) int64: the demanded vehicle's route, also when it is never scheduled (-1: none)
    key: np.ndarray         # () uint64: key of the episode's noise and channel draws (counter_rng)

    @property
    def n_present(self) -> int:
        return int(self.present.sum())


class _SignalSearch:
    """A signalized scheduler's state while :func:`build_scenario` reserves: the rule, the signal
    plan or the standstills of the reserved vehicles, and the search of
    :func:`_first_feasible_signal` with the build's grid and footprints."""

    def __init__(self, cfg: CAVConfig, inter: Intersection, routes: list[int]):
        sch, n_routes = cfg.scheduler, len(inter.routes)
        self.cfg, self.inter = cfg, inter
        self.conflicts = route_conflicts(cfg, inter)
        if sch.kind == "fixed_time":
            self.rule = RULE_FIXED_TIME
            plan = signal_plan(cfg, inter, self.conflicts)
            for r in sorted(set(routes)):
                if plan.route_phase[r] < 0:
                    route = inter.routes[r]
                    raise ValueError(
                        f"vehicles: route {r} ({route.approach} {route.turn}) has no green: its phase was left out of "
                        "the cycle because demand.turn_probs gives that turn no demand; give scheduler.green_split "
                        "to keep every phase")
            self.plan = plan
            self.timing = (plan.cycle, np.ascontiguousarray(plan.green_start), np.ascontiguousarray(plan.green),
                           plan.amber, np.ascontiguousarray(plan.route_phase), np.ascontiguousarray(plan.conflicting))
        else:
            self.rule = RULE_ALL_WAY_STOP
            self.plan = None
            self.timing = (1.0, np.zeros(1), np.zeros(1), 0.0, np.zeros(n_routes, dtype=np.int64),
                           np.zeros((n_routes, 1), dtype=np.bool_))
        self.res = np.zeros((max(len(routes), 1), 2))  # per reserved vehicle: standstill t_a, t_go [s]
        self.n_res = 0
        self.hl = 0.5 * cfg.vehicle.length + cfg.schedule_margin
        self.hw = 0.5 * cfg.vehicle.width + 0.25 * cfg.schedule_margin
        self.dmin = cfg.delta + cfg.schedule_margin
        self.n_hold = int(round(MAX_STANDSTILL / STANDSTILL_STEP)) + 1

    def _spans(self, r: int) -> tuple[float, float, float]:
        """Stop line, box entry and box exit [m] of a vehicle's centre on route r."""
        s_edge, s_leave = box_span(self.cfg, self.inter, r)
        return stop_line(self.cfg, self.inter, r), s_edge, s_leave

    def search(self, ph, t0, s0, r, vbox, dips, bs, comm, comm_on, n_comm, n_grid) -> bool:
        """Fill ``ph`` with the first feasible candidate from (t0 [s], s0 [m]) on route r; False if none."""
        cfg, row = self.cfg, self.inter.table[r]
        s_line, s_edge, s_leave = self._spans(r)
        cycle, g_start, g_len, amber, route_phase, conflicting = self.timing
        return _first_feasible_signal(
            ph, self.rule, t0, s0, cfg.speed_limit, vbox, cfg.vehicle.comfort_accel, row[C_LIN], row[C_LBOX],
            row[C_LTOT], r, self.inter.table, dips, bs, self.n_hold, s_line, s_edge, s_leave, cfg.schedule_dt,
            n_grid, comm, comm_on, n_comm, self.hl, self.hw, self.dmin, cycle, g_start, g_len, amber, route_phase,
            conflicting, cfg.scheduler.stop_time, self.res, self.n_res, BOX_TIME_MARGIN)

    def reserve(self, ph: np.ndarray) -> None:
        """Record the standstill of the profile ``ph`` just reserved (first stopped, first to go)."""
        self.res[self.n_res] = ph[2, 0], ph[3, 0]
        self.n_res += 1


def draw_demand(cfg: CAVConfig, inter: Intersection, rng: np.random.Generator):
    """Random demand: lists of (route, t_start [s], s_start [m]) for one episode."""
    d = cfg.demand
    probs = np.asarray(d.turn_probs, dtype=float)
    vehicles = []
    if d.mode == "batch":
        n = int(rng.integers(d.n_min, d.n_max + 1))
        approach = rng.integers(0, 4, size=n)
        turn = rng.choice(3, size=n, p=probs)
        routes = [int(rng.choice(inter.routes_for(APPROACHES[a], TURNS[t])))
                  for a, t in zip(approach, turn, strict=True)]
        lanes = [inter.routes[r].entry_lane_id for r in routes]
        front_hi = _batch_front(cfg)
        for lane in sorted(set(lanes)):
            members = [k for k in range(n) if lanes[k] == lane]
            s = rng.uniform(0.4 * front_hi, front_hi)
            for k in members:
                t_start = 0.0 if s >= 0 else -s / cfg.speed_limit
                vehicles.append((routes[k], t_start, max(s, 0.0)))
                s -= d.batch_gap + rng.uniform(0.0, 0.5 * d.batch_gap)
    else:
        arrivals = []
        for a in range(4):
            t = 0.0
            while True:
                t += rng.exponential(1.0 / d.rate)
                if t >= cfg.horizon:
                    break
                arrivals.append((t, a))
        arrivals.sort()
        arrivals = arrivals[:d.n_max]
        t_first = arrivals[0][0] if arrivals else 0.0
        for t, a in arrivals:
            turn = int(rng.choice(3, p=probs))
            route = int(rng.choice(inter.routes_for(APPROACHES[a], TURNS[turn])))
            vehicles.append((route, t - t_first, 0.0))
        if not vehicles:  # always at least one vehicle
            vehicles.append((int(rng.integers(0, len(inter.routes))), 0.0, 0.0))
    return vehicles


def _batch_front(cfg: CAVConfig) -> float:
    """Furthest start [m] of a batch-mode vehicle on its approach at t = 0."""
    return max(0.0, cfg.intersection.approach_length - cfg.speed_limit ** 2 / cfg.vehicle.comfort_accel - 10.0)


def box_speed(cfg: CAVConfig, turn_radius: float) -> float:
    """Planned speed [m/s] through the crossing box on a route of turn radius [m] (0: straight)."""
    M = cfg.speed_limit
    return M if turn_radius == 0.0 else min(M, math.sqrt(cfg.vehicle.lateral_accel * turn_radius))


def check_demand(cfg: CAVConfig, inter: Intersection, routes: list[int] | None = None) -> None:
    """Refuse demand that no schedule can meet, naming the config fields to change.

    Two cheap bounds, the same for every draw of the demand:

    - a vehicle enters at M and slows at ``comfort_accel`` to its box speed v_box before the
      box, which takes (M^2 - v_box^2) / (2 comfort_accel) [m] of the approach;
    - an entry lane admits a vehicle at most every h = g / M [s], g [m] the scheduler's closest
      same-lane spacing max(length + 2 margin, delta + margin), so within the horizon at most
      floor(horizon / h) + 1 vehicles enter a lane (batch mode: plus those standing on its
      approach at t = 0).  The demand may not ask for more vehicles than all its entry lanes
      admit: ``n_min`` in batch mode, the expected number of arrivals min(n_max, 4 rate
      horizon) in poisson mode.

    :param routes: the routes of given vehicles (only the first bound applies); None: drawn
        demand, every route of a turn with a positive probability in ``demand.turn_probs``.
    :raises ValueError: when either bound is broken.
    """
    d, M, acc = cfg.demand, cfg.speed_limit, cfg.vehicle.comfort_accel
    drawn = routes is None
    if drawn:
        routes = [r.index for r in inter.routes if d.turn_probs[TURNS.index(r.turn)] > 0.0]
    for r in sorted(set(routes)):
        row, route = inter.table[r], inter.routes[r]
        vbox = box_speed(cfg, row[C_R])
        need = (M * M - vbox * vbox) / (2.0 * acc)
        if need > row[C_LIN] + 1e-9:
            raise ValueError(
                f"demand: vehicles turning {route.turn} (route {r} from {route.approach}) must slow from "
                f"speed_limit = {M:g} m/s to {vbox:.3g} m/s before the box, which takes {need:.4g} m at "
                f"vehicle.comfort_accel = {acc:g} m/s^2, but intersection.approach_length is {row[C_LIN]:g} m; "
                f"raise vehicle.comfort_accel, vehicle.lateral_accel or intersection.approach_length, lower "
                f"speed_limit, or give {route.turn} turns probability 0 in demand.turn_probs")
    if cfg.scheduler.kind != "fcfs":
        line = cfg.intersection.approach_length - 0.5 * cfg.vehicle.length - cfg.schedule_margin
        stop = M * M / (2.0 * acc)
        if stop > line + 1e-9:
            raise ValueError(
                f"scheduler.kind: {cfg.scheduler.kind!r} makes vehicles stop at the stop line, {line:.4g} m into the "
                f"approach, but braking from speed_limit = {M:g} m/s at vehicle.comfort_accel = {acc:g} m/s^2 takes "
                f"{stop:.4g} m; raise vehicle.comfort_accel or intersection.approach_length, or lower speed_limit")
    if not drawn:
        return
    gap = max(cfg.vehicle.length + 2.0 * cfg.schedule_margin, cfg.delta + cfg.schedule_margin)
    headway = gap / M
    lanes = len({inter.routes[r].entry_lane_id for r in routes})
    per_lane = math.floor(cfg.horizon / headway) + 1
    if d.mode == "batch":
        per_lane += math.floor(_batch_front(cfg) / gap) + 1
        asked, what, fix = d.n_min, f"demand.n_min = {d.n_min}", "lower demand.n_min"
    else:
        asked = min(d.n_max, 4.0 * d.rate * cfg.horizon)
        what = (f"{asked:.4g} expected arrivals: demand.rate = {d.rate:g} veh/s on each of 4 approaches over "
                f"horizon = {cfg.horizon:g} s, at most demand.n_max = {d.n_max}")
        fix = "lower demand.rate or demand.n_max"
    if asked > lanes * per_lane:
        raise ValueError(
            f"demand: asks for {what}, but at most {lanes * per_lane} vehicles can enter within the horizon: "
            f"{lanes} entry lanes, each admitting a vehicle at most every {headway:.3g} s (a spacing of {gap:g} m "
            f"at speed_limit = {M:g} m/s); {fix}, or raise horizon, speed_limit or intersection.lanes")


def build_scenario(cfg: CAVConfig, inter: Intersection, rng: np.random.Generator,
                   vehicles: list | None = None) -> Scenario:
    """Draw demand (or take ``vehicles``: a list of (route, t_start, s_start)) and reserve.

    The scenario's key of noise and channel draws comes from ``rng`` after the demand (0 when
    ``vehicles`` are given without a generator).

    Vehicle slots are numbered in FCFS order, so ``cav_0`` reaches the box first.

    :raises ValueError: for demand that cannot be met by construction (:func:`check_demand`).
    :warns UnmetDemandWarning: when fewer vehicles than asked for can enter within the horizon.
    """
    drawn = vehicles is None
    if drawn:
        check_demand(cfg, inter)
        vehicles = draw_demand(cfg, inter, rng)
    if len(vehicles) > cfg.max_vehicles:
        raise ValueError(f"vehicles: {len(vehicles)} given but demand.n_max = {cfg.max_vehicles}")
    if not drawn:
        check_demand(cfg, inter, routes=[int(r) for r, _, _ in vehicles])
    M, acc = cfg.speed_limit, cfg.vehicle.comfort_accel
    table, dt = inter.table, cfg.dt
    # align entries with the physics grid, then FCFS order by free-flow box arrival
    vehicles = [(int(r), round(t / dt) * dt, float(s)) for r, t, s in vehicles]
    order = sorted(range(len(vehicles)),
                   key=lambda k: (vehicles[k][1] + (table[vehicles[k][0], C_LIN] - vehicles[k][2]) / M, k))
    vehicles = [vehicles[k] for k in order]

    n_max = cfg.max_vehicles
    grid_dt = cfg.schedule_dt
    n_grid = int(math.ceil(cfg.horizon / grid_dt)) + 1
    track = np.empty((n_grid, 3))  # one vehicle's planned poses on the grid
    comm = np.empty((4096, 3))  # the reserved vehicles' tracks, one after the other (grows)
    comm_on = np.zeros((max(len(vehicles), 1), 3), dtype=np.int64)  # [first, end) grid point, first row
    n_rows = 0
    hl = 0.5 * cfg.vehicle.length + cfg.schedule_margin
    hw = 0.5 * cfg.vehicle.width + 0.25 * cfg.schedule_margin
    dmin = cfg.delta + cfg.schedule_margin
    b_step = cfg.vehicle.length + cfg.schedule_margin + cfg.delta

    present = np.zeros(n_max, dtype=bool)
    route = np.zeros(n_max, dtype=np.int64)
    entry_lane = np.full(n_max, -1, dtype=np.int64)
    phases = np.zeros((n_max, N_PHASES, 4))
    phases[:, :, 0] = np.inf  # absent vehicles never start
    start_step = np.full(n_max, np.iinfo(np.int64).max // 2, dtype=np.int64)
    pred = np.full(n_max, -1, dtype=np.int64)
    delay = np.zeros(n_max)
    late = np.zeros(n_max)
    arrival = np.full(n_max, np.nan)
    demand_route = np.full(n_max, -1, dtype=np.int64)
    last_in_lane: dict[int, int] = {}
    lane_entry: dict[int, float] = {}  # entry lane -> time [s] its last reserved vehicle passes s = 0
    backed_up: set[int] = set()  # entry lanes whose backlog cannot enter before the horizon
    ph = np.empty((N_PHASES, 4))
    n_comm = 0
    signal = None if cfg.scheduler.kind == "fcfs" else _SignalSearch(cfg, inter, [r for r, _, _ in vehicles])
    progress = tqdm(vehicles, desc="scheduling", unit="veh", leave=False, delay=PROGRESS_DELAY,
                    disable=len(vehicles) <= PROGRESS_MIN_VEHICLES)
    for i, (r, t0, s0) in enumerate(progress):
        arrival[i], demand_route[i] = t0 - s0 / M, r
        lane = inter.routes[r].entry_lane_id
        if lane in backed_up:
            continue  # behind a vehicle that cannot enter before the horizon
        row = table[r]
        l_in, l_box, l_tot = row[C_LIN], row[C_LBOX], row[C_LTOT]
        vbox = box_speed(cfg, row[C_R])
        n_stand = int(round(MAX_STANDSTILL / STANDSTILL_STEP)) + 1
        dips = np.arange(vbox, 0.0, -DIP_SPEED_STEP)
        vcs = np.concatenate([dips, np.zeros(n_stand)])
        ths = np.concatenate([np.zeros(len(dips)), np.arange(n_stand) * STANDSTILL_STEP])
        bs = np.arange(0.0, l_in, b_step)
        t_try, s_try, wait = t0, s0, 0.0
        while t_try - s_try / M < lane_entry.get(lane, -math.inf) and t_try < cfg.horizon:
            wait += INSERTION_WAIT  # first in, first out: not onto the map before the vehicle ahead
            t_try, s_try = round((t0 + s0 / M + wait) / dt) * dt, 0.0
        found = False
        while t_try < cfg.horizon:  # past the horizon the vehicle cannot enter: its slot stays empty
            if signal is None:
                m, kb = _first_feasible(t_try, s_try, M, vbox, acc, l_in, l_box, l_tot, r, table,
                                        vcs, ths, bs, grid_dt, n_grid, comm, comm_on, n_comm, hl, hw, dmin)
                found = m >= 0
                if found:
                    make_phases(ph, t_try, s_try, M, vcs[m], ths[m], bs[kb], vbox, acc, l_in, l_box)
            else:
                found = signal.search(ph, t_try, s_try, r, vbox, dips, bs, comm, comm_on, n_comm, n_grid)
            if found:
                break
            wait += INSERTION_WAIT  # no dip fits: enter the map later, at its start
            t_try, s_try = round((t0 + s0 / M + wait) / dt) * dt, 0.0
        if not found:
            backed_up.add(lane)
            continue
        if signal is not None:
            signal.reserve(ph)
        g0, g1 = _fill_track(ph, r, table, l_tot, grid_dt, n_grid, track)
        if n_rows + g1 - g0 > comm.shape[0]:
            comm = np.concatenate([comm, np.empty((max(comm.shape[0], g1 - g0), 3))])
        comm[n_rows:n_rows + g1 - g0] = track[:g1 - g0]
        comm_on[n_comm] = g0, g1, n_rows
        n_rows += g1 - g0
        n_comm += 1
        present[i] = True
        route[i] = r
        entry_lane[i] = lane
        phases[i] = ph
        start_step[i] = int(round(t_try / dt))
        pred[i] = last_in_lane.get(lane, -1)
        last_in_lane[lane] = i
        lane_entry[lane] = t_try - s_try / M
        free_arrival = t0 + (l_in - s0) / M
        planned_arrival = _time_at(ph, l_in)
        delay[i] = planned_arrival - free_arrival
        late[i] = wait
    progress.close()
    if int(present.sum()) < len(vehicles):
        warnings.warn(_unmet_demand(cfg, len(vehicles), int(present.sum()), len(backed_up)), UnmetDemandWarning,
                      stacklevel=2)
    fault = np.zeros((n_max, 4))
    fault[:, 0] = FAULT_NONE
    for fc in cfg.faults:
        if not present[fc.vehicle]:
            warnings.warn(f"faults: vehicle {fc.vehicle} is not in this episode ({int(present.sum())} vehicles); "
                          "its fault does not happen", stacklevel=2)
        fault[fc.vehicle] = (FAULT_KINDS.index(fc.kind), fc.onset, fc.magnitude, fc.duration)
    arrays = dict(present=present, route=route, entry_lane=entry_lane, phases=phases,
                  start_step=start_step, pred=pred, fault=fault, delay=delay, inserted_late=late,
                  arrival=arrival, demand_route=demand_route,
                  key=np.array(draw_key(rng) if rng is not None else 0, dtype=np.uint64))
    for a in arrays.values():
        a.setflags(write=False)
    return Scenario(**arrays)


def _unmet_demand(cfg: CAVConfig, asked: int, scheduled: int, lanes: int) -> str:
    """The message of :class:`UnmetDemandWarning`: the counts and the config fields to change."""
    d, M, acc = cfg.demand, cfg.speed_limit, cfg.vehicle.comfort_accel
    fewer = "demand.rate or demand.n_max" if d.mode == "poisson" else "demand.n_min and demand.n_max"
    msg = (f"demand: only {scheduled} of the {asked} vehicles asked for can be scheduled to enter within "
           f"horizon = {cfg.horizon:g} s ({lanes} entry lane{'' if lanes == 1 else 's'} backed up past it); "
           f"the other {asked - scheduled} slots stay empty. Lower {fewer}, or raise horizon")
    stop = M * M / (2.0 * acc)
    if stop > cfg.intersection.approach_length:
        msg += (f". No vehicle can stop before the box: braking from speed_limit = {M:g} m/s at "
                f"vehicle.comfort_accel = {acc:g} m/s^2 takes {stop:.4g} m, more than intersection.approach_length "
                f"= {cfg.intersection.approach_length:g} m, so only waiting to enter resolves a conflict; raise "
                f"those two or lower speed_limit")
    return msg


def _time_at(ph: np.ndarray, s_target: float) -> float:
    """First time [s] the planned profile reaches s_target [m] (bisection on monotone s)."""
    lo, hi = ph[0, 0], ph[0, 0] + 1.0
    while profile_eval(ph, hi)[0] < s_target:
        hi = lo + 2.0 * (hi - lo)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if profile_eval(ph, mid)[0] < s_target:
            lo = mid
        else:
            hi = mid
    return hi


def nominal_setpoints(cfg: CAVConfig, sc: Scenario, t: np.ndarray) -> np.ndarray:
    """Planned r* (len(t), n, 2) [m] of a scenario at times t [s]; see :func:`plan_setpoints`."""
    return plan_setpoints(cfg, sc.phases, sc.pred, sc.present, t)


def plan_setpoints(cfg: CAVConfig, phases: np.ndarray, pred: np.ndarray, present: np.ndarray,
                   t: np.ndarray) -> np.ndarray:
    """Planned r* (len(t), n, 2) [m] at times t [s] from the reserved profiles ``phases``.

    The coupling is taken as on from the predecessor's start; the simulator evaluates the same
    law with the coupling that is actually on (both on the road), and the two differ only after
    a predecessor leaves.  Zeros before a vehicle starts.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    out = np.zeros((t.shape[0], phases.shape[0], 2))
    _setpoints_into(t, phases, pred, present, cfg.vehicle.kp, cfg.vehicle.kd, cfg.vehicle.kc, out)
    return out


@njit(cache=True)
def _setpoints_into(t, phases, pred, present, kp, kd, kc, out):
    for k in range(t.shape[0]):
        for i in range(phases.shape[0]):
            if present[i] and t[k] >= phases[i, 0, 0]:
                j = pred[i]
                coupled = j if j >= 0 and t[k] >= phases[j, 0, 0] else -1
                out[k, i, 0] = setpoint_p(phases, i, coupled, t[k], kp, kd, kc)


@njit(cache=True, inline="always")
def setpoint_p(phases, i, j, t, kp, kd, kc):
    """Longitudinal r*_p [m] of vehicle i at time t [s]; ``j`` is the vehicle it is coupled
    to at t (-1: none), whose planned speed the feedforward cancels (module docstring)."""
    s, v, a = profile_eval(phases[i], t)
    extra = a + kd * v
    if j >= 0:
        _, vj, _ = profile_eval(phases[j], t)
        extra -= kc * (vj - v)
    return s + extra / kp
