"""The signalized references' candidate search: the fixed-time light's and the all-way stop's rule
on a candidate profile, the search over dips and stops, and the state a build keeps while it
reserves (:mod:`cavenv.schedule`; timing and conflicts in :mod:`cavenv.signal_plan`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..config import CAVConfig
from ..geometry import C_LBOX, C_LIN, C_LTOT, Intersection
from ..signal_plan import BOX_TIME_MARGIN, box_span, route_conflicts, signal_plan, stop_line
from .conflict_grid import _grid_conflict, _live_commitments
from .profiles import MAX_STANDSTILL, STANDSTILL_STEP, make_phases, make_stop_phases, profile_eval, time_to_reach

RULE_FIXED_TIME, RULE_ALL_WAY_STOP = 1, 2  # the constraint a signalized scheduler adds to the search


@njit(cache=True)
def _signal_rule_ok(ph, rule, route, s_edge, t_in, t_out, acc, cycle, g_start, g_len, amber, route_phase,
                    conflicting, res, n_res, margin, t_in_min):
    """Does the candidate ``ph`` (entering the box at t_in, leaving at t_out [s]) keep the rule?

    RULE_FIXED_TIME: entry in a green of its phase p, or in the amber after it if at the amber's
    onset it cannot stop before the box edge ``s_edge`` (v^2 / (2 acc) > s_edge - s); not before
    ``t_in_min``, one saturation headway 1 / s after the vehicle ahead in its lane entered (a lane
    discharges at the saturation flow its timing is set for); out of the box ``margin`` before the
    next green of any phase serving a conflicting route.
    RULE_ALL_WAY_STOP (``res`` rows of the reserved vehicles' standstills, t_a and t_go): first
    stopped, first to go: never stopped after and gone before a reserved vehicle, nor stopped before
    and gone after one (standstill from t_a = ph[2, 0] to t_go = ph[3, 0]).  Conflicting movements
    are kept apart where their paths cross, by the footprint check of the reservation, not here.
    """
    if rule == RULE_FIXED_TIME:
        if t_in < t_in_min:
            return False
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
def _first_feasible_signal(out, rule, t0, s0, vmax, vbox, acc, l_in, l_box, l_tot, route, table, vcs, bs,
                           n_hold, s_line, s_edge, s_leave, grid_dt, n_grid, comm, comm_on, n_comm, hl, hw, dmin,
                           cycle, g_start, g_len, amber, route_phase, conflicting, stop_time, res, n_res,
                           margin, t_in_min):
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
                               conflicting, res, n_res, margin, t_in_min):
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
        self.headway = 1.0 / sch.saturation_flow  # [s] between a light's box entries of one lane
        self.lane_box_entry: dict[int, float] = {}  # the light: entry lane -> its last reserved box entry [s]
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
        t_in_min = -math.inf  # the earliest box entry of the light's saturation headway (unused by the all-way stop)
        if self.rule == RULE_FIXED_TIME:
            t_in_min = self.lane_box_entry.get(self.inter.routes[r].entry_lane_id, -math.inf) + self.headway
        return _first_feasible_signal(
            ph, self.rule, t0, s0, cfg.speed_limit, vbox, cfg.vehicle.comfort_accel, row[C_LIN], row[C_LBOX],
            row[C_LTOT], r, self.inter.table, dips, bs, self.n_hold, s_line, s_edge, s_leave, cfg.schedule_dt,
            n_grid, comm, comm_on, n_comm, self.hl, self.hw, self.dmin, cycle, g_start, g_len, amber, route_phase,
            conflicting, cfg.scheduler.stop_time, self.res, self.n_res, BOX_TIME_MARGIN, t_in_min)

    def reserve(self, ph: np.ndarray, r: int) -> None:
        """Record the profile ``ph`` just reserved on route r: its standstill (first stopped, first to go) and,
        under the light, its box entry (the next vehicle of its lane enters one saturation headway later)."""
        self.res[self.n_res] = ph[2, 0], ph[3, 0]
        self.n_res += 1
        if self.rule == RULE_FIXED_TIME:
            self.lane_box_entry[self.inter.routes[r].entry_lane_id] = time_to_reach(ph, self._spans(r)[1])
