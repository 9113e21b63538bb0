"""The conflict-aware first-come-first-served reservation: the FCFS search over dips and the build
of a :class:`Scenario` (demand, reservation in FCFS order, the insertion backlog, faults;
:mod:`cavenv.schedule`)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit
from tqdm import tqdm

from ..config import FAULT_KINDS, CAVConfig
from ..counter_rng import draw_key
from ..geometry import C_LBOX, C_LIN, C_LTOT, C_R, Intersection
from .conflict_grid import _conflict_at, _fill_track, _live_commitments
from .demand import UnmetDemandWarning, _unmet_demand, check_demand, draw_demand
from .profiles import (
    DIP_SPEED_STEP,
    MAX_STANDSTILL,
    N_PHASES,
    STANDSTILL_STEP,
    _time_at,
    box_speed,
    make_phases,
    profile_eval,
)
from .signal_search import _SignalSearch

FAULT_NONE = -1
INSERTION_WAIT = 1.0    # [s] between insertion attempts of a vehicle that no dip fits
PROGRESS_MIN_VEHICLES = 50  # a build scheduling more vehicles than this shows a progress bar ...
PROGRESS_DELAY = 1.0        # [s] ... once it has run this long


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
    (``inserted_late`` for a vehicle that entered at the start of its route).  ``attempts`` counts
    the reservation searches made for it (one per entry time tried; 0 for a vehicle not tried
    because the vehicle ahead in its lane could not enter before the horizon): the cost of
    scheduling it.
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
    attempts: np.ndarray    # (n,) int64: reservation searches made for the demanded vehicle
    key: np.ndarray         # () uint64: key of the episode's noise and channel draws (counter_rng)

    @property
    def n_present(self) -> int:
        return int(self.present.sum())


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
    attempts = np.zeros(n_max, dtype=np.int64)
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
            attempts[i] += 1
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
            signal.reserve(ph, r)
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
                  arrival=arrival, demand_route=demand_route, attempts=attempts,
                  key=np.array(draw_key(rng) if rng is not None else 0, dtype=np.uint64))
    for a in arrays.values():
        a.setflags(write=False)
    return Scenario(**arrays)
