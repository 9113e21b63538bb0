r"""A multiplicative actuator fault seen in a declared car's estimate: the estimate follows the command.

The diagnosis (:mod:`cavenv.diagnosis`) estimates an *additive* acceleration fault :math:`\hat f`
[m/s^2], and the FTC predicts a faulty car with :math:`\hat f` held over its window
(:mod:`cavftc.controllers.prediction`).  A loss of effectiveness (:mod:`cavenv.faults`) is not
additive: the actuator delivers :math:`(1 - m)` of the command, :math:`f = -m\, a^{cmd}`, so the
additive equivalent changes sign with the command.  Held over 10 s, an estimate of +14 m/s^2
taken while the faulty car braked (it brakes at a tenth of what it asks) had the car predicted to
run ahead of its plan, and the FTC moved the car behind it up by 21 m into the space the faulty car
then failed to leave when it could not accelerate (``configs/eval/compare.yaml``'s
``loss_of_effectiveness`` row, seeds 226015437 and 511042803: 3 and 5 cars crashed, none without
the FTC; predicted with the true loss, none).

The command of a car is known to everyone who knows its plan, its state and its predecessor's
(:func:`commanded_accel`: the loop of (2), :math:`a^{cmd} = k_p (r_p - p) - k_d \dot p + u^c`),
so a declared car's estimate can be compared with its command.  Over the last ``window`` seconds
of its declared fault (at the decision instants) two models of the estimate are fitted by least
squares:

* additive: :math:`\hat f(t) = \alpha + \beta t` (a bias, or a ramp);
* multiplicative: :math:`\hat f(t) = -m\, \bar a^{cmd}(t - \tau)`, :math:`\bar a^{cmd}` the
  command through the observer's own lag (the adaptive observer's estimate follows a fault as a
  first-order lag of time constant :math:`1/\Gamma_f`, 0.4 s at the default adaptation rate: 0.04
  m/s^2 RMS on the compare preset's car, against 0.35 for the best pure delay), and the delay
  :math:`\tau` (0 to ``max_lag`` [s], at the decision step) at which it fits best (a lossy
  channel's age; for the Kalman estimator the whole lag).  It has no
  intercept: a car has one fault (:mod:`cavenv.config`), and with one, over a window in which the
  command varied little, the fit traded the slope for it (a loss of 0.84 and +1.1 m/s^2 where the
  car had lost 0.64; predicted slower than it drove, the faulty car collided with car 8 at 18.3 s
  and 23 cars crashed, none with the estimate held: ``sample_draw(4242, 339)`` of the safety sweep).

The fault is taken as multiplicative when the command has varied (its standard deviation over the
window at least ``min_command_std`` [m/s^2]), the multiplicative model's residual sum of squares is
at most ``ratio`` of the additive one's, and :math:`\hat m` lies in [``min_loss``, 1.05]; the
prediction then has the car lose :math:`\min(\hat m, 1)` of its command instead of the estimate
held (:func:`cavftc.controllers.prediction.predict_window`, ``loss``), for as long as the
fault stays declared (a fault does not change its kind; the loss is updated whenever the fit
passes again).  A bias or ramp
does not pass: its estimate does not follow the command (the loop's compensation of a bias moves
the command while the estimate stays, so the multiplicative fit is no better than the additive one).

:class:`EffectivenessMonitor` keeps the history (batched arrays over the vehicle slots); a slot
whose car is not declared, or leaves, starts again.  Every change of a car's identification is
logged (``log``: t, vehicle, loss).
"""

from __future__ import annotations

import numpy as np

from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput, loop_command


def commanded_accel(cfg: CAVConfig, obs: ControllerInput, dr_p: np.ndarray) -> np.ndarray:
    r"""(N,) [m/s^2] the loop's command :math:`k_p (r^*_p + \Delta r_p - p) - k_d \dot p + u^c` of every
    vehicle from what ``obs`` holds (:func:`cavenv.controller.loop_command`, ``dr_p`` (N,) [m] the increments
    applied, the coupling while its predecessor is on the road); 0 for vehicles not driving."""
    return np.where(obs.active, loop_command(cfg, obs, slice(None), dr_p), 0.0)


class EffectivenessMonitor:
    """The identified losses of effectiveness of the declared cars (module docstring).

    :param window: [s] the history fitted.
    :param max_lag: [s] the largest lag of the estimate behind the command tried.
    :param min_command_std: [m/s^2] the command must have varied this much over the window.
    :param ratio: the multiplicative model must leave at most this share of the additive one's
        residual.
    :param min_loss: the smallest loss identified.
    """

    def __init__(self, config: CAVConfig, window: float = 3.0, max_lag: float = 0.6,
                 min_command_std: float = 1.0, ratio: float = 0.1, min_loss: float = 0.05):
        self.cfg = config
        h = config.decision_dt
        d = config.diagnosis
        tau = 1.0 / d.adaptation_rate if d.estimator == "adaptive_observer" else 0.0
        self._a = 1.0 - np.exp(-h / tau) if tau > 0.0 else 1.0  # the observer's lag on the command
        self.n_window = max(int(round(window / h)), 3)
        self.n_lag = int(round(max_lag / h))
        self.min_command_std, self.ratio, self.min_loss = min_command_std, ratio, min_loss
        H = self.n_window + self.n_lag
        N = config.max_vehicles
        self._t = np.full(H, np.nan)               # the last H decision instants [s]
        self._cmd = np.zeros((H, N))               # the lagged command at each [m/s^2]
        self._f = np.zeros((H, N))                 # the estimate at each [m/s^2]
        self._on = np.zeros((H, N), dtype=bool)    # in the car's unbroken declared run
        self._lagged = np.zeros(N)  # the command through the observer's lag [m/s^2]
        self._active = np.zeros(N, dtype=bool)
        self.loss = np.zeros(N)   # identified loss m (0: additive)
        self.log: list[dict] = []

    def update(self, t: float, cmd: np.ndarray, f_hat: np.ndarray, declared: np.ndarray,
               active: np.ndarray) -> None:
        """Record the decision instant t [s] (the commands ``cmd`` and estimates ``f_hat`` (N,) [m/s^2]
        of the ``active`` cars) and re-identify the ``declared`` ones."""
        declared = declared & active
        self._lagged = np.where(self._active & active, self._lagged + self._a * (cmd - self._lagged), cmd)
        self._active = active.copy()
        self._t = np.roll(self._t, -1)
        self._cmd = np.roll(self._cmd, -1, axis=0)
        self._f = np.roll(self._f, -1, axis=0)
        self._on = np.roll(self._on, -1, axis=0)
        self._t[-1], self._cmd[-1], self._f[-1], self._on[-1] = t, self._lagged, f_hat, declared
        # a car's history is the unbroken run of declared instants up to now
        self._on &= np.logical_and.accumulate(self._on[::-1], axis=0)[::-1]
        for i in np.flatnonzero(declared | (self.loss > 0.0)):
            if not declared[i]:  # the declared run has ended (the car left, or a new one is in the slot)
                loss = 0.0
            else:  # an identification stands while the fault is declared, updated when the fit passes again
                loss = self._identify(i) or self.loss[i]
            if (loss > 0.0) != (self.loss[i] > 0.0):
                self.log.append({"t": t, "vehicle": int(i), "loss": loss})
            self.loss[i] = loss

    def _identify(self, i: int) -> float:
        """The loss of car i from its history (0: additive)."""
        W, L = self.n_window, self.n_lag
        if not self._on[-W:, i].all():
            return 0.0
        f = self._f[-W:, i]
        t = self._t[-W:] - self._t[-1]
        A0 = np.stack([np.ones(W), t], axis=1)
        rss0 = _rss(A0, f)
        best = (np.inf, 0.0)
        for lag in range(L + 1):
            if not self._on[len(self._t) - W - lag, i]:
                break
            cmd = self._cmd[len(self._t) - W - lag:len(self._t) - lag, i]
            if cmd.std() < self.min_command_std:
                continue
            m = -float(cmd @ f) / float(cmd @ cmd)
            r = f + m * cmd
            rss = float(r @ r)
            if rss < best[0]:
                best = (rss, m)
        rss1, m = best
        if rss1 <= self.ratio * rss0 and self.min_loss <= m <= 1.05:
            return min(m, 1.0)
        return 0.0


def _rss(A: np.ndarray, y: np.ndarray) -> float:
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ coef
    return float(r @ r)
