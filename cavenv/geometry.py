"""The 4-way intersection as data, and the map from route coordinates to the plane.

Right-hand traffic, centre of the crossing box at the origin, x east, y north.  Approaches
are named by where vehicles come from: ``N`` (heading south), ``E`` (west), ``S`` (north),
``W`` (east).  Lane ``k`` of a road (0 = next to the centre line) has its centre at offset
``(k + 1/2) * lane_width`` to the right of the road's centre line.  The crossing box is the
square ``|x|, |y| <= H`` with ``H = lanes * lane_width + corner_radius``.

A route is approach lane -> box -> exit lane: straight through (from every lane), left
(from lane 0, a quarter circle of radius ``H + o`` about the near-left box corner) or right
(from the outermost lane, radius ``H - o`` about the near-right corner), ``o`` the lane
offset.  Along a route, ``p`` [m] is arclength from the start of the approach and ``q`` [m]
is the lateral offset to the left of the lane centre, as in (1).  ``route_pose`` maps
(route, p, q) to the plane position [m] and heading [rad].

Everything a consumer needs (SUMO export, rendering, the scheduler) is in
:class:`Intersection`: node positions, edges with lanes, and the route table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import IntersectionConfig

APPROACHES = ("N", "E", "S", "W")
TURNS = ("straight", "left", "right")
# Heading unit vector of traffic coming from each approach.
_HEADING = {"N": (0.0, -1.0), "E": (-1.0, 0.0), "S": (0.0, 1.0), "W": (1.0, 0.0)}

# Columns of the route table.
C_LIN, C_LBOX, C_LOUT, C_X0, C_Y0, C_HX, C_HY, C_KIND, C_CX, C_CY, C_R, C_XE, C_YE, \
    C_EX, C_EY, C_LTOT, C_BX, C_BY, C_HEAD_IN, C_HEAD_OUT = range(20)
N_COLS = 20


@dataclass(frozen=True)
class Route:
    """One route: entry approach and lane, turn, exit approach-road and lane."""

    index: int
    approach: str
    lane: int
    turn: str
    exit_road: str
    exit_lane: int
    entry_lane_id: int  # approach index * lanes + lane: vehicles sharing it share the approach


class Intersection:
    """Geometry of one 4-way intersection built from an :class:`IntersectionConfig`.

    Attributes
    ----------
    routes : tuple of Route
    table : ndarray, shape (n_routes, N_COLS)
        Float parameters of each route, read by the compiled kernels.
    half_size : float
        H [m], half the side of the crossing box.
    """

    def __init__(self, cfg: IntersectionConfig):
        self.cfg = cfg
        w, lanes = cfg.lane_width, cfg.lanes
        self.half_size = H = lanes * w + cfg.corner_radius
        routes: list[Route] = []
        rows: list[np.ndarray] = []
        for a_idx, a in enumerate(APPROACHES):
            h = np.array(_HEADING[a])
            n = np.array([h[1], -h[0]])  # right of h
            for turn in TURNS:
                lanes_for_turn = {"straight": range(lanes), "left": [0], "right": [lanes - 1]}[turn]
                for k in lanes_for_turn:
                    o = (k + 0.5) * w
                    start = -(cfg.approach_length + H) * h + o * n
                    entry = -H * h + o * n
                    row = np.zeros(N_COLS)
                    row[C_LIN] = cfg.approach_length
                    row[C_X0:C_Y0 + 1] = start
                    row[C_HX:C_HY + 1] = h
                    row[C_BX:C_BY + 1] = entry
                    if turn == "straight":
                        row[C_KIND] = 0.0
                        row[C_LBOX] = 2 * H
                        exit_pt, exit_h = H * h + o * n, h
                    elif turn == "left":
                        centre, radius = -H * h - H * n, H + o
                        row[C_KIND] = 1.0
                        row[C_CX:C_CY + 1] = centre
                        row[C_R] = radius
                        row[C_LBOX] = radius * np.pi / 2
                        exit_pt, exit_h = -H * n + o * h, -n
                    else:
                        centre, radius = -H * h + H * n, H - o
                        row[C_KIND] = -1.0
                        row[C_CX:C_CY + 1] = centre
                        row[C_R] = radius
                        row[C_LBOX] = radius * np.pi / 2
                        exit_pt, exit_h = H * n - o * h, n
                    row[C_LOUT] = cfg.exit_length
                    row[C_XE:C_YE + 1] = exit_pt
                    row[C_EX:C_EY + 1] = exit_h
                    row[C_LTOT] = row[C_LIN] + row[C_LBOX] + row[C_LOUT]
                    row[C_HEAD_IN] = np.arctan2(row[C_HY], row[C_HX])
                    row[C_HEAD_OUT] = np.arctan2(row[C_EY], row[C_EX])
                    exit_road = _road_towards(exit_h)
                    routes.append(Route(len(routes), a, k, turn, exit_road, k, a_idx * lanes + k))
                    rows.append(row)
        self.routes = tuple(routes)
        self.table = np.ascontiguousarray(np.stack(rows))
        self.table.setflags(write=False)

    # ------------------------------------------------------------------ look-ups
    def route_index(self, approach: str, turn: str, lane: int | None = None) -> int:
        """Index of the route from ``approach`` with ``turn`` (lane: first that allows it)."""
        for r in self.routes:
            if r.approach == approach and r.turn == turn and (lane is None or r.lane == lane):
                return r.index
        raise ValueError(f"no route from approach {approach!r} with turn {turn!r} and lane {lane}; "
                         f"approaches are {APPROACHES}, turns {TURNS}, lanes 0..{self.cfg.lanes - 1}")

    def routes_for(self, approach: str, turn: str) -> list[int]:
        """All route indices from ``approach`` with ``turn``."""
        return [r.index for r in self.routes if r.approach == approach and r.turn == turn]

    @property
    def extent(self) -> float:
        """Half the side [m] of a square that holds the whole map."""
        c = self.cfg
        return self.half_size + max(c.approach_length, c.exit_length)

    def poses(self, route: np.ndarray, p: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """Plane poses ``[..., (x, y, heading)]`` of route coordinates (any matching shapes)."""
        route = np.asarray(route, dtype=np.int64)
        p = np.asarray(p, dtype=np.float64)
        q = np.zeros_like(p) if q is None else np.asarray(q, dtype=np.float64)
        shape = np.broadcast_shapes(route.shape, p.shape, q.shape)
        out = np.empty(shape + (3,))
        poses_into(self.table, np.broadcast_to(route, shape).ravel(),
                   np.broadcast_to(p, shape).ravel(), np.broadcast_to(q, shape).ravel(),
                   out.reshape(-1, 3))
        return out

    def network(self) -> dict:
        """Nodes, edges (with lane counts) and routes as plain data, e.g. for SUMO export."""
        H, c = self.half_size, self.cfg
        far = H + c.approach_length
        nodes = {"C": (0.0, 0.0)}
        edges = []
        for a in APPROACHES:
            h = np.array(_HEADING[a])
            nodes[a] = tuple(float(v) for v in (-far * h))
            edges.append({"id": f"{a}_in", "from": a, "to": "C", "lanes": c.lanes, "length": c.approach_length})
            edges.append({"id": f"{a}_out", "from": "C", "to": a, "lanes": c.lanes, "length": c.exit_length})
        routes = [{"index": r.index, "edges": [f"{r.approach}_in", f"{r.exit_road}_out"],
                   "lane": r.lane, "exit_lane": r.exit_lane, "turn": r.turn} for r in self.routes]
        return {"nodes": nodes, "edges": edges, "routes": routes, "box_half_size": H,
                "lane_width": c.lane_width}


def _road_towards(heading: np.ndarray) -> str:
    """Name of the road a vehicle with this heading leaves on (its far end)."""
    for a, h in _HEADING.items():
        if np.allclose(-np.array(h), heading):
            return a
    raise AssertionError(heading)


@njit(cache=True, inline="always")
def route_pose(table: np.ndarray, route: int, p: float, q: float) -> tuple:
    """Plane pose (x [m], y [m], heading [rad]) of route coordinates (p [m], q [m]).  The heading of a
    straight part is the table's (``C_HEAD_IN``, ``C_HEAD_OUT``: its arctan2, taken once); only a
    turn computes one."""
    row = table[route]
    l_in = row[C_LIN]
    hx, hy = row[C_HX], row[C_HY]
    if p <= l_in:
        x, y, heading = row[C_X0] + p * hx, row[C_Y0] + p * hy, row[C_HEAD_IN]
    elif p <= l_in + row[C_LBOX]:
        u = p - l_in
        kind = row[C_KIND]
        if kind == 0.0:
            x, y, heading = row[C_BX] + u * hx, row[C_BY] + u * hy, row[C_HEAD_IN]
        else:
            phi = kind * u / row[C_R]  # +: counter-clockwise (left), -: clockwise (right)
            c, s = np.cos(phi), np.sin(phi)
            rx, ry = row[C_BX] - row[C_CX], row[C_BY] - row[C_CY]
            x = row[C_CX] + c * rx - s * ry
            y = row[C_CY] + s * rx + c * ry
            hx, hy = c * hx - s * hy, s * hx + c * hy
            heading = np.arctan2(hy, hx)
    else:
        u = p - l_in - row[C_LBOX]
        hx, hy = row[C_EX], row[C_EY]
        x, y, heading = row[C_XE] + u * hx, row[C_YE] + u * hy, row[C_HEAD_OUT]
    # q is to the left of the direction of travel
    return x - q * hy, y + q * hx, heading


@njit(cache=True, inline="always")
def route_elevation(table: np.ndarray, route: int, p: float, grade: float) -> float:
    """Elevation h [m] at position p [m] along a route, relative to the crossing box.

    Every approach climbs to the box at ``grade`` (rise over run) and every exit road falls
    away from it at the same grade (a crest for grade > 0, a dip for grade < 0); the box is
    flat.  It enters the energy (24) through M g dh/dt.
    """
    row = table[route]
    l_in = row[C_LIN]
    if p <= l_in:
        return -grade * (l_in - p)
    if p <= l_in + row[C_LBOX]:
        return 0.0
    return -grade * (p - l_in - row[C_LBOX])


@njit(cache=True)
def poses_into(table: np.ndarray, route: np.ndarray, p: np.ndarray, q: np.ndarray,
               out: np.ndarray) -> None:
    """Fill ``out[k] = route_pose(table, route[k], p[k], q[k])`` for flat arrays."""
    for k in range(route.shape[0]):
        x, y, th = route_pose(table, route[k], p[k], q[k])
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = th
