r"""A position-sensor fault seen in the V2V messages: a jump of a car's reported position that no
actuator can produce.

A ``sensor_bias`` fault (:mod:`cavenv.faults`) offsets the measured and broadcast position of a
car by m [m] from its onset on; the car's own loop then acts as if an actuator fault
:math:`f = -k_p m` [m/s^2] drove it.  The adaptive observer cannot tell (its estimate
:math:`\hat f` is a transient of a few tenths of a second that decays to 0,
:mod:`cavenv.adaptive_observer`), so the car is predicted at a position m from its true one.
The messages can tell: between two messages of one car, sent :math:`\Delta t` [s] apart, the
car's position moves from the first one's extrapolation at its speed by no more than

.. math::

    |p_2 - (p_1 + \dot p_1 \Delta t)| \le \tfrac12 (\max(a_{max}, b_{max}) + a^d_{max})\,\Delta t^2
        + n_\sigma \big(\sqrt2\,\sigma_p + \sigma_v \Delta t + \sigma_w \Delta t^{3/2}\big)
        =: \beta(\Delta t),

whatever its command (the applied acceleration lies in :math:`[-b_{max}, a_{max}]`, the speed
floor and the governor only shorten the excursion; :math:`a^d_{max}` the air drag at the
governor's speed, :math:`\sigma_p, \sigma_v` the sensor noise, :math:`\sigma_w` the process
noise intensity, :math:`n_\sigma` = ``N_SIGMA``).  A residual beyond :math:`\beta` is a sensor
fault, and the residual is its estimate :math:`\hat m` (within :math:`\beta`): at 10 Hz on the
sweep's lossy channel :math:`\beta(0.1) \approx` 0.17 m (0.57 m over 0.3 s), so the sweep's
biases (:math:`|m| \ge` 0.5 m) are found at their onset unless the messages around it are more
than ~0.25 s apart; the larger ones even then (147 of 147 on root 4242, within 0.47 s and
0.31 m).  Without the plant's limits (``vehicle.limits: false``) no acceleration bound exists and
nothing is identified.

:class:`PositionJumpMonitor` keeps, per car, the newest message and its sending time (batched
arrays), and the identified offsets; a car that leaves the road, or a slot taken by a new car,
starts again.  Every identification is logged (``log``: t, vehicle, offset).
"""

from __future__ import annotations

import numpy as np

from cavenv.config import CAVConfig

#: standard deviations of the noise terms in the bound (Gaussian: a false identification on
#: one residual has probability ~1e-15)
N_SIGMA = 8.0


def jump_bound(cfg: CAVConfig, dt: np.ndarray) -> np.ndarray:
    r""":math:`\beta(\Delta t)` [m] of the module docstring for message spacings dt [s]."""
    v, n = cfg.vehicle, cfg.noise
    e = cfg.energy
    drag = 0.0
    if v.air_drag:
        drag = 0.5 * e.air_density * e.drag_coefficient * e.frontal_area / e.mass \
            * (cfg.speed_limit + cfg.speed_tolerance) ** 2
    a = max(v.max_accel, v.max_brake) + drag
    dt = np.asarray(dt, dtype=float)
    return 0.5 * a * dt ** 2 + N_SIGMA * (np.sqrt(2.0) * n.position + n.speed * dt + n.process_accel * dt ** 1.5)


class PositionJumpMonitor:
    """The identified position-sensor offsets :math:`\\hat m` [m] of the cars (module docstring)."""

    def __init__(self, cfg: CAVConfig):
        self.cfg = cfg
        N = cfg.max_vehicles
        self.offset = np.zeros(N)                  # identified m_hat [m] (0: none)
        self.identified = np.zeros(N, dtype=bool)
        self._sent = np.full(N, -np.inf)           # sending time of the newest message [s]
        self._last = np.zeros((N, 4))              # that message [m, m, m/s, m/s]
        self._route = np.full(N, -1)
        self.log: list[dict] = []                 # every identification: t [s], vehicle, offset [m]

    def update(self, t: float, X: np.ndarray, age: np.ndarray | None, active: np.ndarray,
               route: np.ndarray) -> np.ndarray:
        """Take the newest received states X (N, 4), sent ``age`` [s] before t (None: now), of the
        cars ``active`` on ``route``; return the cars identified by this update (N,) bool."""
        start = ~active | (route != self._route)
        self._sent[start] = -np.inf
        self.offset[start] = 0.0
        self.identified[start] = False
        self._route = np.where(active, route, -1)
        age = np.zeros(len(X)) if age is None else age
        sent = t - age
        new = active & np.isfinite(age) & (sent > self._sent + 1e-9)
        found = np.zeros(len(X), dtype=bool)
        if self.cfg.vehicle.limits:
            seen = new & np.isfinite(self._sent) & ~self.identified
            dt = np.subtract(sent, self._sent, out=np.zeros(len(X)), where=seen)
            residual = X[:, 0] - (self._last[:, 0] + self._last[:, 2] * dt)
            found = seen & (np.abs(residual) > jump_bound(self.cfg, dt))
            self.offset[found] = residual[found]
            self.identified |= found
            self.log += [{"t": t, "vehicle": int(i), "offset": float(residual[i])} for i in np.flatnonzero(found)]
        self._sent[new] = sent[new]
        self._last[new] = X[new]
        return found
