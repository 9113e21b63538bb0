r"""Signal timing of the signalized reference schedulers: movement conflicts, phases, Webster's cycle.

The scheduler (:mod:`cavenv.schedule`) compares the non-signalized FCFS reservation with two
signalized references for the same demand, ``scheduler.kind`` of :class:`~cavenv.config.SchedulerConfig`:
a fixed-time traffic light (``fixed_time``) and an all-way stop (``all_way_stop``).  This module
holds what both derive from the intersection and the demand; the timing rules themselves are
constraints in the scheduler's candidate-profile search.

**Box occupancy.**  A vehicle (centre at arclength s [m] of its route, length L) is *in the box*
from the time its front reaches the box edge, s = l_in - L/2, until its rear leaves it,
s = l_in + l_box + L/2 (:func:`box_span`).  Its *stop line* is one ``schedule_margin`` before the box
edge: a vehicle stopped there has its centre at s = l_in - L/2 - margin (:func:`stop_line`).

**Conflicting movements** (:func:`route_conflicts`) come from the route-pair geometry shared with
the FTC and the CBF-QP (:mod:`cavenv.route_pairs`, footprint covers sampled every 0.25 m): routes
r and r' conflict when the stretch along which their covers can touch overlaps the box span of
each: crossing, merging into one exit lane, or passing too close.  Routes sharing an entry lane
are never in conflict (they queue, and the reservation's footprint check keeps them apart), nor
is a route with itself.

**Phases** (``scheduler.phase_plan``) are groups of mutually non-conflicting routes, served in
this order:

- ``approach``: one phase per approach, N, E, S, W (every movement of an approach diverges
  from the others, so it is conflict-free on any geometry);
- ``protected``: NS straight + right, NS left, EW straight + right, EW left (opposed lefts pass
  each other on the default geometry; a plan whose phase holds conflicting routes is refused).

**Webster's cycle.**  With q [veh/s] the demand per approach (``demand.rate`` in poisson mode;
in batch mode the mean number of vehicles (n_min + n_max)/2 spread over the four approaches and
the horizon), route r carries q P(turn_r) / (routes of that turn on its approach) and the
critical flow ratio of phase i is the largest over its entry lanes of the lane's flow in phase i
over the saturation flow s of a lane, y_i = max_lane q_lane,i / s.  With Y = sum_i y_i and the
lost time L = n (amber + all_red) of the n phases (the start-up loss taken as equal to the amber
used), Webster's optimum cycle is

.. math:: C_0 = \frac{1.5 L + 5}{1 - Y},

clipped to [max(30 s, L + n s), 120 s] (the upper bound when Y >= 1, an oversaturated
intersection).  The effective green C - L is split over the phases in proportion to y_i
(``green_split`` overrides it); a phase without demand (y_i = 0, e.g. left turns of probability 0)
is left out of the cycle unless a split is given.  Phase i shows green for g_i, then amber, then
all-red; the cycle starts with phase 0's green at t = 0.

Webster's delay formula (:func:`webster_delay`) gives the plan's expected steady-state delay below
capacity, a reference for the light's simulated delay.

References: F. V. Webster, *Traffic signal settings*, Road Research Technical Paper 39 (1958);
the Highway Capacity Manual's critical flow ratio y = v / s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import CAVConfig
from .geometry import APPROACHES, C_LBOX, C_LIN, Intersection
from .route_pairs import conflict_lanes

WEBSTER_MIN_CYCLE = 30.0   # [s] shortest cycle Webster's formula is clipped to
WEBSTER_MAX_CYCLE = 120.0  # [s] longest cycle Webster's formula is clipped to (also when Y >= 1)
MIN_GREEN = 1.0            # [s] per phase: the lower clip keeps at least this much effective green
BOX_TIME_MARGIN = 0.1      # [s] a fixed-time light clears the box this long before a conflicting green
PHASE_PLAN_MOVES = {       # phase plan -> per phase, the (approaches, turns) it serves
    "approach": tuple(((a,), ("straight", "left", "right")) for a in APPROACHES),
    "protected": ((("N", "S"), ("straight", "right")), (("N", "S"), ("left",)),
                  (("E", "W"), ("straight", "right")), (("E", "W"), ("left",))),
}


def box_span(cfg: CAVConfig, inter: Intersection, route: int) -> tuple[float, float]:
    """Arclengths [m] of the centre at which a vehicle on ``route`` enters (front at the box edge)
    and leaves (rear out of the box) the crossing box."""
    row, half = inter.table[route], 0.5 * cfg.vehicle.length
    return row[C_LIN] - half, row[C_LIN] + row[C_LBOX] + half


def stop_line(cfg: CAVConfig, inter: Intersection, route: int) -> float:
    """Arclength [m] of the centre of a vehicle stopped at the stop line, one margin before the box."""
    return inter.table[route, C_LIN] - 0.5 * cfg.vehicle.length - cfg.schedule_margin


def route_conflicts(cfg: CAVConfig, inter: Intersection) -> np.ndarray:
    """(R, R) bool: which pairs of routes conflict in the box (module docstring); symmetric."""
    lanes = conflict_lanes(cfg)
    span = np.array([box_span(cfg, inter, r) for r in range(len(inter.routes))])
    # on route a (rows): does the stretch where its cover can touch route b's reach into its box span?
    # (NaN where the two never touch compares False)
    inside = (lanes.ref + lanes.zone_lo <= span[:, 1:]) & (lanes.ref + lanes.zone_hi >= span[:, :1])
    lane = np.array([r.entry_lane_id for r in inter.routes])
    out = inside & inside.T & (lane[:, None] != lane[None, :])
    out.setflags(write=False)
    return out


def plan_phases(cfg: CAVConfig, inter: Intersection, conflicts: np.ndarray | None = None) -> tuple:
    """Routes of each phase of ``scheduler.phase_plan``, in plan order (a tuple of tuples).

    :raises ValueError: naming ``scheduler.phase_plan`` when a phase holds two conflicting routes.
    """
    plan = cfg.scheduler.phase_plan
    conflicts = route_conflicts(cfg, inter) if conflicts is None else conflicts
    phases = []
    for approaches, turns in PHASE_PLAN_MOVES[plan]:
        routes = tuple(r.index for r in inter.routes if r.approach in approaches and r.turn in turns)
        for a in routes:
            for b in routes:
                if a < b and conflicts[a, b]:
                    ra, rb = inter.routes[a], inter.routes[b]
                    raise ValueError(
                        f"scheduler.phase_plan: {plan!r} puts conflicting movements in one phase on this geometry "
                        f"({ra.approach} {ra.turn} lane {ra.lane} and {rb.approach} {rb.turn} lane {rb.lane}); "
                        "use 'approach' (one phase per approach) or change the intersection")
        phases.append(routes)
    return tuple(phases)


def approach_flow(cfg: CAVConfig) -> float:
    """Demand q [veh/s] per approach that Webster's cycle is set for (module docstring)."""
    d = cfg.demand
    if d.mode == "poisson":
        return d.rate
    return 0.5 * (d.n_min + d.n_max) / 4.0 / cfg.horizon


def critical_flow_ratios(cfg: CAVConfig, inter: Intersection, phases: tuple) -> np.ndarray:
    """Critical flow ratio y_i = max over entry lanes of (lane flow in phase i) / s, per phase."""
    s = cfg.scheduler.saturation_flow
    return np.array([max(lane_flows(cfg, inter, routes).values(), default=0.0) / s for routes in phases])


def lane_flows(cfg: CAVConfig, inter: Intersection, routes: tuple) -> dict[int, float]:
    """Flow [veh/s] per entry lane of the demand on ``routes`` (route r carries q P(turn_r) over the
    routes of that turn on its approach, q = :func:`approach_flow`)."""
    q = approach_flow(cfg)
    probs = dict(zip(("straight", "left", "right"), cfg.demand.turn_probs, strict=True))
    flow: dict[int, float] = {}
    for r in routes:
        route = inter.routes[r]
        share = probs[route.turn] / len(inter.routes_for(route.approach, route.turn))
        flow[route.entry_lane_id] = flow.get(route.entry_lane_id, 0.0) + q * share
    return flow


def webster_cycle(lost_time: float, flow_ratio_sum: float) -> float:
    """Webster's optimum cycle C_0 = (1.5 L + 5) / (1 - Y) [s], unclipped; inf when Y >= 1.

    :param lost_time: L [s], the total lost time per cycle.
    :param flow_ratio_sum: Y, the sum of the phases' critical flow ratios.
    """
    if flow_ratio_sum >= 1.0:
        return math.inf
    return (1.5 * lost_time + 5.0) / (1.0 - flow_ratio_sum)


def webster_delay(cfg: CAVConfig, inter: Intersection, plan: SignalPlan | None = None) -> float:
    r"""Webster's (1958) mean delay [s/veh] of the fixed-time plan for the demand of ``cfg``: per
    movement group (an entry lane's routes in one phase, flow q [veh/s] of :func:`lane_flows`,
    green ratio :math:`\lambda = g_i / C`, degree of saturation
    :math:`x = q / (\lambda s)`),

    .. math:: d = \frac{C (1 - \lambda)^2}{2 (1 - \lambda x)} + \frac{x^2}{2 q (1 - x)}
              - 0.65 \Big(\frac{C}{q^2}\Big)^{1/3} x^{2 + 5 \lambda},

    weighted by flow; the effective green is taken as the displayed green (the start-up loss equal
    to the amber used, as in the cycle).  NaN when a group is saturated (x >= 1: the formula holds
    only below capacity) or there is no demand.  A reference for the light's steady-state delay
    against the saturation flow it was planned for, ``scheduler.saturation_flow``.
    """
    plan = signal_plan(cfg, inter) if plan is None else plan
    s = cfg.scheduler.saturation_flow
    total = weight = 0.0
    for i, routes in enumerate(plan.phases):
        lam = plan.green[i] / plan.cycle
        for q in lane_flows(cfg, inter, routes).values():
            if q <= 0.0:
                continue
            x = q / (lam * s)
            if x >= 1.0:
                return math.nan
            d = (plan.cycle * (1.0 - lam) ** 2 / (2.0 * (1.0 - lam * x)) + x * x / (2.0 * q * (1.0 - x))
                 - 0.65 * (plan.cycle / (q * q)) ** (1.0 / 3.0) * x ** (2.0 + 5.0 * lam))
            total, weight = total + q * d, weight + q
    return total / weight if weight > 0.0 else math.nan


def plan_capacity(cfg: CAVConfig, inter: Intersection, plan: SignalPlan | None = None) -> float:
    """Capacity [veh/s] of the fixed-time plan, the HCM's c = s g / C summed over the entry lanes: the
    saturation flow s times the share of the cycle that is green for the lane (its phases' greens
    over C; an upper bound when a lane's routes are served in different phases)."""
    plan = signal_plan(cfg, inter) if plan is None else plan
    green: dict[int, float] = {}
    for i, routes in enumerate(plan.phases):
        for lane in {inter.routes[r].entry_lane_id for r in routes}:
            green[lane] = green.get(lane, 0.0) + plan.green[i]
    return sum(cfg.scheduler.saturation_flow * g / plan.cycle for g in green.values())


@dataclass(frozen=True)
class SignalPlan:
    """A fixed-time signal plan: phase i is green over [green_start_i, green_start_i + green_i) of
    every cycle (times mod ``cycle``, [s]), then amber for ``amber``, then all-red for ``all_red``.

    ``route_phase[r]`` is the phase serving route r (-1: none); ``conflicting[r, i]`` whether phase i
    serves a route that conflicts with r.  ``flow_ratios`` are the phases' y_i, ``lost_time`` L [s].
    """

    cycle: float
    phases: tuple
    green: np.ndarray
    green_start: np.ndarray
    amber: float
    all_red: float
    lost_time: float
    flow_ratios: np.ndarray
    route_phase: np.ndarray
    conflicting: np.ndarray

    def windows(self, t_end: float) -> list[tuple[int, float, float]]:
        """Green windows (phase, start [s], end [s]) that start before ``t_end``, in time order."""
        out = []
        k = 0
        while k * self.cycle < t_end:
            for i in range(len(self.phases)):
                start = k * self.cycle + self.green_start[i]
                if start < t_end:
                    out.append((i, float(start), float(start + self.green[i])))
            k += 1
        return out

    def state(self, phase: int, t: float) -> str:
        """'green', 'amber' or 'red' of ``phase`` at time t [s]."""
        tau = (t - self.green_start[phase]) % self.cycle
        if tau < self.green[phase]:
            return "green"
        return "amber" if tau < self.green[phase] + self.amber else "red"


def signal_plan(cfg: CAVConfig, inter: Intersection, conflicts: np.ndarray | None = None) -> SignalPlan:
    """The fixed-time plan of ``cfg.scheduler`` for the demand of ``cfg`` (module docstring)."""
    sch = cfg.scheduler
    conflicts = route_conflicts(cfg, inter) if conflicts is None else conflicts
    phases = plan_phases(cfg, inter, conflicts)
    y = critical_flow_ratios(cfg, inter, phases)
    if sch.green_split:
        split = np.asarray(sch.green_split, dtype=float)
    else:
        keep = y > 0.0
        phases, y = tuple(p for p, k in zip(phases, keep, strict=True) if k), y[keep]
        split = y / y.sum()
    n = len(phases)
    lost = n * (sch.amber + sch.all_red)
    if sch.cycle is None:
        lo = max(WEBSTER_MIN_CYCLE, lost + n * MIN_GREEN)
        cycle = max(lo, min(WEBSTER_MAX_CYCLE, webster_cycle(lost, float(y.sum()))))
    else:
        cycle = sch.cycle
    green = (cycle - lost) * split
    start = np.concatenate([[0.0], np.cumsum(green + sch.amber + sch.all_red)[:-1]])
    route_phase = np.full(len(inter.routes), -1, dtype=np.int64)
    conflicting = np.zeros((len(inter.routes), n), dtype=np.bool_)
    for i, routes in enumerate(phases):
        for r in routes:
            route_phase[r] = i
        conflicting[:, i] = conflicts[:, list(routes)].any(axis=1)
    for a in (green, start, y, route_phase, conflicting):
        a.setflags(write=False)
    return SignalPlan(cycle=float(cycle), phases=phases, green=green, green_start=start, amber=sch.amber,
                      all_red=sch.all_red, lost_time=lost, flow_ratios=y, route_phase=route_phase,
                      conflicting=conflicting)


__all__ = ["BOX_TIME_MARGIN", "SignalPlan", "approach_flow", "box_span", "critical_flow_ratios", "lane_flows",
           "plan_capacity", "plan_phases", "route_conflicts", "signal_plan", "stop_line", "webster_cycle",
           "webster_delay"]
