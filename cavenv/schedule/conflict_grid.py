"""The reserved vehicles' planned footprints on the scheduler's time grid, and the test of a
candidate profile against them (centres more than delta + margin apart and footprints, inflated by
the margin, that never touch; :mod:`cavenv.schedule`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..geometry import route_pose
from ..safety import rectangles_overlap
from .profiles import profile_eval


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
