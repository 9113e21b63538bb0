r"""The physical limit of safety: an oracle that brakes every vehicle that needs it at b_max.

``oracle_brake`` bounds from below the collisions any set-point law can avoid on the limited plant
(:mod:`cavenv.vehicle_limits`): it knows every fault of the schedule from its onset (a privileged
controller, like ``oracle_ftc``) and, one decision step after the first onset, brakes at the
plant's limit b_max = ``vehicle.max_brake`` every vehicle whose path can still meet a faulty or a
braking one, and holds it at a standstill to the end.  It is one strong attempt at avoiding
a collision with the brakes alone; the tables count a draw as **unavoidable** when no controller
they ran, this oracle included, got through it without a collision ("k of n, unavoidable u": an
upper bound of what physics makes unavoidable).  The oracle alone is no bound: braking everyone in
dense traffic can cause collisions that a milder law avoids (measured: 8 crashed cars on a
near-capacity Poisson run with a -1 m/s^2 bias, where nominal has none).  It is a reference for
reading the tables, not a controller to deploy (it stops the traffic).

**Who brakes.**  The set B starts as the faulty vehicles (their own actuators do what they can
with the fault) and grows to a fixed point: a driving vehicle i on route a joins B when, for some
j in B on route b whose footprints can touch route a's (the virtual lanes of
:func:`cavenv.route_pairs.virtual_lanes`, with coordinates :math:`u_a = p_a - c_{ab}` [m] and
zones :math:`[z^{lo}_{ab}, z^{hi}_{ab}]`),

* a = b (the same lane): i is behind j, :math:`p_i < p_j`;
* a != b (a crossing, a merge, a diverge): j has not cleared its zone, :math:`u_j \le z^{hi}_{ba}`,
  and can still reach it (a faulty j always, its motion is the fault's; a braking healthy one
  while its stopping point :math:`u_j + \dot p_j^2 / (2 b_{max})` is not short of
  :math:`z^{lo}_{ba}`), and i has not entered its own zone, :math:`u_i < z^{lo}_{ab}`, or follows
  j in the virtual lane, :math:`u_i < u_j` (routes that share an approach or an exit overlap
  along it: there i is behind j as in one lane).

A vehicle inside a conflict zone ahead of the braking ones keeps its plan (stopping there would
block the zone), and so does one ahead of every braking car.  **Braking**: the full brake of the learned policy's action
map, :math:`\Delta r_p = -(r^*_p - p + m)` [m] with the hold margin m
(:func:`cavftc.controllers.learned.hold_margin`), so the loop commands far below -b_max and the plant
brakes at b_max, then holds the car still.  This needs ``max_delta_r`` above
:math:`r^*_p - p + m` (the loop's lead (k_d/k_p) M plus m: the presets set 1000 m); with less the
env clips the brake and the bound is not tight, so :meth:`OracleBrake.reset` refuses it.
"""

from __future__ import annotations

import numpy as np

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput
from cavenv.route_pairs import footprint_lanes

from .learned import hold_margin


class OracleBrake:
    """The oracle of the module docstring (privileged: it reads the fault schedule of the config).

    :param delay: decision steps between the first fault's onset and the brake (default 1).
    :param n_circles: circles per footprint of the virtual-lane geometry.
    :param margin: clearance [m] added to touching in that geometry.
    """

    name = "oracle_brake"
    privileged = True

    def __init__(self, delay: int = 1, n_circles: int = 3, margin: float = 0.5):
        if not isinstance(delay, int) or isinstance(delay, bool) or delay < 0:
            raise ValueError(f"OracleBrake: delay must be a whole number of decision steps >= 0, got {delay!r}")
        self.delay, self.n_circles, self.margin = delay, n_circles, float(margin)

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        v = config.vehicle
        need = v.kd / v.kp * config.speed_limit + hold_margin(config)
        if config.max_delta_r < need:
            raise ValueError(f"OracleBrake: max_delta_r = {config.max_delta_r} m cannot brake a car at M to a "
                             f"standstill (the loop's lead (k_d/k_p) M plus the hold margin is {need:.3g} m); set "
                             "max_delta_r to 1000 m as the eval presets do")
        self.lanes = footprint_lanes(config, self.n_circles, self.margin)[0]
        self.cfg = config
        self._hold = hold_margin(config)
        onsets = [f.onset for f in config.faults]
        self._start = min(onsets) + self.delay * config.decision_dt if onsets else np.inf
        self._faulty = np.zeros(config.max_vehicles, dtype=bool)
        self._faulty[[f.vehicle for f in config.faults]] = True
        self._braking = np.zeros(config.max_vehicles, dtype=bool)

    def braking_set(self, obs: ControllerInput) -> np.ndarray:
        """(N,) bool: the vehicles that brake now (module docstring), grown to its fixed point from
        the faulty ones; vehicles that joined stay in it.  Each round tests every driving vehicle
        not yet braking against every braking one at once (arrays over the pairs)."""
        lanes, route, p = self.lanes, obs.route, obs.X[:, 0]
        on = obs.active
        B = (self._braking | self._faulty) & on
        stop_at = p + obs.X[:, 2] ** 2 / (2.0 * self.cfg.vehicle.max_brake)  # braking at b_max [m]
        while True:
            i, j = np.flatnonzero(on & ~B), np.flatnonzero(B)
            if not len(i) or not len(j):
                return B
            a, b = route[i][:, None], route[j][None, :]
            u_i, u_j = p[i][:, None] - lanes.ref[a, b], p[j][None, :] - lanes.ref[b, a]
            reach = self._faulty[j][None, :] | (stop_at[j][None, :] - lanes.ref[b, a] >= lanes.zone_lo[b, a])
            cross = reach & (u_j <= lanes.zone_hi[b, a]) & ((u_i < lanes.zone_lo[a, b]) | (u_i < u_j))
            hit = np.where(a == b, p[i][:, None] < p[j][None, :], cross) & ~np.isnan(lanes.gap[a, b])
            grow = hit.any(axis=1)
            if not grow.any():
                return B
            B[i[grow]] = True

    def act(self, obs: ControllerInput) -> np.ndarray:
        dr = np.zeros((len(obs.active), 2))
        if obs.t + 1e-9 < self._start:
            return dr
        self._braking = self.braking_set(obs)
        ahead = obs.r_nominal[:, 0] - obs.X[:, 0]
        dr[self._braking, 0] = -(np.maximum(ahead[self._braking], 0.0) + self._hold)
        return dr
