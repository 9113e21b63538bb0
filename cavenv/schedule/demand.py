"""Demand: batch vehicles on the approaches or Poisson arrivals (:func:`draw_demand`), the checks
that refuse demand no schedule can meet (:func:`check_demand`), and the warning when fewer vehicles
could be scheduled than asked for (:mod:`cavenv.schedule`)."""

from __future__ import annotations

import math

import numpy as np

from ..config import CAVConfig
from ..geometry import APPROACHES, C_LIN, C_R, TURNS, Intersection
from .profiles import box_speed


class UnmetDemandWarning(UserWarning):
    """Fewer vehicles could be scheduled to enter within the horizon than the demand asked for."""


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


def same_lane_spacing(cfg: CAVConfig) -> float:
    """The scheduler's closest centre spacing [m] of two vehicles in one lane: max(length + 2 margin,
    delta + margin) (footprints inflated by ``schedule_margin`` that do not touch, centres farther apart
    than delta + margin)."""
    return max(cfg.vehicle.length + 2.0 * cfg.schedule_margin, cfg.delta + cfg.schedule_margin)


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
    gap = same_lane_spacing(cfg)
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
