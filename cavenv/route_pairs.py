r"""Which routes conflict, and where: the route-pair geometry that the signalized schedulers, the
collaborative FTC and the CBF-QP share, computed once per intersection and vehicle size.

**Footprint cover** (:func:`circle_cover`).  A footprint of length L and width W [m] is covered
by n circles of radius :math:`\varrho = \sqrt{(L/2n)^2 + (W/2)^2}` [m] centred on its heading at
the offsets :math:`o_k = (k - (n-1)/2)\, L/n` [m], k = 0 ... n-1 (n = 3: -L/3, 0, L/3; 5 m x 1.8 m:
:math:`\varrho` = 1.23 m).  Two footprints *touch* when two of their circles are closer than
:math:`D = 2\varrho + \text{clearance}` [m].

**Virtual lanes** (:func:`virtual_lanes`, virtual vehicle mapping).  Every route's centre line
(q = 0) is sampled every :data:`GEOMETRY_STEP` = 0.25 m from its start to its end; for every
ordered pair of routes (a, b):

* the *overlap set* :math:`O_{ab}` = the sampled positions :math:`(p_a, p_b)` [m] at which the
  covers on the two routes touch (empty: the routes never meet, e.g. opposite lanes 3.5 m apart);
* a *reference point* :math:`c_{ab}` [m] on route a: the meeting point of the two centre lines
  (a crossing: the middle of the stretch within :data:`MEET_TOL` = 0.25 m of route b; a merge:
  where it begins; a diverge: where it ends; no meeting: the closest approach; one route: 0),
  and :math:`c_{ba}` the point of route b nearest to it;
* the virtual-lane coordinates :math:`u_a = p_a - c_{ab}`, :math:`u_b = p_b - c_{ba}` [m] and the
  *gap* :math:`G_{ab} = \sup_{O_{ab}} (u_b - u_a) + 0.25` [m] for a car on route a following one
  on route b: every configuration with :math:`u_b - u_a \ge G_{ab}` is free of overlap (the two
  cars as a platoon in one virtual lane);
* the *zone* of a, :math:`[z^{lo}_{ab}, z^{hi}_{ab}]`, the hull of :math:`u_a` over :math:`O_{ab}`:
  the stretch of route a along which its cover can touch one on route b.

**Which routes conflict.**  With the shared cover (:data:`N_CIRCLES` = 3 circles,
``clearance`` = :data:`CONFLICT_CLEARANCE` = 0.5 m, :func:`conflict_lanes`):

* :func:`routes_meet`: cars on routes a and b can touch somewhere (the same route, a shared
  approach or exit, a merge, a crossing), i.e. :math:`O_{ab}` is not empty.  The FTC constrains
  and scopes only such pairs (:mod:`cavftc.controllers.collaborative_ftc`).
* :func:`cavenv.signal_plan.route_conflicts`: movements that conflict *in the box*: routes from
  different entry lanes whose zones overlap the box span of each (a signal phase must not hold
  both; cars of one entry lane queue and the reservation's footprint check keeps them apart).
* The CBF-QP (:mod:`cavftc.controllers.cbf_qp`) reads the whole geometry, for its own
  ``n_circles`` and ``margin`` (the shared one at its defaults), and so do the route features of
  the observation of version 1 (:mod:`cavenv.observations`, ``cavftc_v1``).

One sampling (0.25 m), one cover and one clearance for all three; the reservation itself checks
the exact footprint rectangles on its time grid (:mod:`cavenv.schedule.conflict_grid`), which
decides plans, not route pairs.  On the default intersection these matrices are those the three
computed before they shared this module, each its own way (the signal plan with the reservation's
rectangles on the box spans, the FTC with centre lines within W + 0.5 m, 1 m apart, the CBF-QP with
this cover): every preset's result is unchanged (a test holds the box conflicts' known answer).

**Conservatism, stated.**  The cover is wider than the car (2 rho = 2.45 m against W = 1.8 m for
5 m x 1.8 m), so it never misses a pair whose centre lines come within W + 0.5 m (tested on
random geometries), and on lanes narrower than about 3.2 m it makes cars side by side in adjacent
lanes touch: at ``lane_width`` 3 m a straight and the opposite approach's right turn conflict
(the ``protected`` phase plan, which serves both in one phase, is then refused), and the FTC
constrains 16 more route pairs of 66 than centre lines within W + 0.5 m would.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .config import CAVConfig, IntersectionConfig
from .geometry import C_LTOT, Intersection

__all__ = ["CONFLICT_CLEARANCE", "GEOMETRY_STEP", "MEET_TOL", "N_CIRCLES", "VirtualLanes", "circle_cover",
           "conflict_lanes", "footprint_lanes", "routes_meet", "virtual_lanes"]

GEOMETRY_STEP = 0.25      # [m] sampling of the route centre lines
MEET_TOL = 0.25           # [m] centre lines closer than this meet (crossing, merge, diverge)
N_CIRCLES = 3             # circles of the shared footprint cover
CONFLICT_CLEARANCE = 0.5  # [m] added to 2 rho: covers closer than this touch, in "which routes conflict"


def circle_cover(length: float, width: float, n: int) -> tuple[np.ndarray, float]:
    """Offsets o_k [m] along the heading and radius rho [m] of the ``n`` circles covering a
    footprint ``length`` x ``width`` [m] (module docstring)."""
    offsets = (np.arange(n) - (n - 1) / 2.0) * (length / n)
    return offsets, float(np.hypot(length / (2.0 * n), width / 2.0))


@dataclass(frozen=True)
class VirtualLanes:
    """Virtual-lane geometry of every ordered route pair (a, b) (module docstring), (R, R) arrays,
    NaN where the covers on the two routes never touch: ``ref`` c_ab [m] along route a,
    ``gap`` G_ab [m] (a follows b), ``zone_lo`` / ``zone_hi`` the hull [m] of u_a over O_ab."""

    ref: np.ndarray
    gap: np.ndarray
    zone_lo: np.ndarray
    zone_hi: np.ndarray


@njit(cache=True)
def _overlap_extent(ca, pa, cb, pb, touch, reach):
    """Over the pairs of samples (pa[m], pb[n]) whose circles ca[m, k], cb[n, l] (.., 2) come closer
    than ``touch`` [m]: (min pa, max pa, min pb, max pb, max(pb - pa), min(pb - pa)); NaN if none.
    Pose pairs whose first circles are farther than ``reach`` apart are skipped."""
    out = np.full(6, np.nan)
    t2, r2 = touch * touch, reach * reach
    nc = ca.shape[1]
    for m in range(ca.shape[0]):
        for n in range(cb.shape[0]):
            dx, dy = ca[m, 0, 0] - cb[n, 0, 0], ca[m, 0, 1] - cb[n, 0, 1]
            if dx * dx + dy * dy > r2:
                continue
            hit = False
            for k in range(nc):
                for q in range(nc):
                    ex, ey = ca[m, k, 0] - cb[n, q, 0], ca[m, k, 1] - cb[n, q, 1]
                    if ex * ex + ey * ey < t2:
                        hit = True
                        break
                if hit:
                    break
            if hit:
                d = pb[n] - pa[m]
                if np.isnan(out[0]):
                    out[:] = pa[m], pa[m], pb[n], pb[n], d, d
                else:
                    out[0], out[1] = min(out[0], pa[m]), max(out[1], pa[m])
                    out[2], out[3] = min(out[2], pb[n]), max(out[3], pb[n])
                    out[4], out[5] = max(out[4], d), min(out[5], d)
    return out


@functools.lru_cache(maxsize=16)
def virtual_lanes(intersection: IntersectionConfig, length: float, width: float, n_circles: int,
                  touch: float) -> VirtualLanes:
    """:class:`VirtualLanes` of the routes of ``intersection`` for footprints ``length`` x ``width`` [m]
    covered by ``n_circles`` circles, touching closer than ``touch`` [m] (module docstring)."""
    inter = Intersection(intersection)
    R = len(inter.routes)
    offsets, _ = circle_cover(length, width, n_circles)
    step = GEOMETRY_STEP
    ps, lines, circles = [], [], []
    for r in range(R):
        p = np.arange(0.0, inter.table[r, C_LTOT] + step, step)
        pose = inter.poses(np.full(p.shape, r), p)
        head = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=-1)
        ps.append(p)
        lines.append(pose[:, :2])
        circles.append(np.ascontiguousarray(pose[:, None, :2] + offsets[None, :, None] * head[:, None, :]))
    trees = [cKDTree(x) for x in lines]
    reach = touch + (offsets[-1] - offsets[0]) + 2.0 * step
    shape = (R, R)
    ref, gap, lo, hi = (np.full(shape, np.nan) for _ in range(4))
    for a in range(R):
        for b in range(a, R):
            ext = _overlap_extent(circles[a], ps[a], circles[b], ps[b], touch, reach)
            if np.isnan(ext[0]):
                continue
            if a == b:
                ca = cb = 0.0
            else:
                d, _ = trees[b].query(lines[a])
                meet = ps[a][d < MEET_TOL]
                end = ps[a][-1]
                if meet.size == 0:
                    ca = ps[a][np.argmin(d)]
                elif meet.max() >= end - 1.0:
                    ca = meet.min()  # a merge: from where the centre lines meet on
                elif meet.min() <= 1.0:
                    ca = meet.max()  # a diverge: up to where they part
                else:
                    ca = 0.5 * (meet.min() + meet.max())  # a crossing
                _, nb = trees[b].query(lines[a][int(round(ca / step))])
                cb = ps[b][nb]
            ref[a, b], ref[b, a] = ca, cb
            # u_b - u_a = (p_b - p_a) - (cb - ca); G_ab = sup (u_b - u_a), G_ba = sup (u_a - u_b)
            gap[a, b] = ext[4] - (cb - ca) + step
            gap[b, a] = -ext[5] + (cb - ca) + step
            lo[a, b], hi[a, b] = ext[0] - ca, ext[1] - ca
            lo[b, a], hi[b, a] = ext[2] - cb, ext[3] - cb
    for x in (ref, gap, lo, hi):
        x.setflags(write=False)
    return VirtualLanes(ref, gap, lo, hi)


def footprint_lanes(config: CAVConfig, n_circles: int = N_CIRCLES,
                    clearance: float = CONFLICT_CLEARANCE) -> tuple[VirtualLanes, float]:
    """(:class:`VirtualLanes`, touching distance D = 2 rho + ``clearance`` [m]) of ``config``'s
    intersection and vehicle footprint covered by ``n_circles`` circles (cached)."""
    v = config.vehicle
    _, radius = circle_cover(v.length, v.width, n_circles)
    touch = 2.0 * radius + clearance
    return virtual_lanes(config.intersection, float(v.length), float(v.width), n_circles, round(touch, 9)), touch


def conflict_lanes(config: CAVConfig) -> VirtualLanes:
    """The shared route-pair geometry (:data:`N_CIRCLES` circles, :data:`CONFLICT_CLEARANCE`)."""
    return footprint_lanes(config)[0]


def routes_meet(config: CAVConfig) -> np.ndarray:
    """(R, R) bool, read-only: can cars on the two routes touch anywhere (module docstring)?"""
    out = np.isfinite(conflict_lanes(config).gap)
    out.setflags(write=False)
    return out
