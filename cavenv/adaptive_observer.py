r"""On-board fault diagnosis: the adaptive observer of (13)-(15), discretised exactly.

The paper's observer (13) with the adaptive law (15) is Wang & Daley's (IEEE TAC 41(7),
1996): :math:`\dot{\hat x} = A\hat x + Br + E\hat f + L(y - \hat y)`,
:math:`\dot{\hat f} = \Gamma F (y - \hat y)` with :math:`F = E^T P` and
:math:`(A-L)^T P + P(A-L) = -Q`.  Here the full state is measured (C = I, docs/design.md, note 2)
and the observer runs in discrete time on **the same exact ZOH model as the plant**
(:class:`~cavenv.group_model.DiscreteVehicle`; an Euler observer beside an exact plant is
biased).  For vehicle i with measured (received) state :math:`y_k`, applied set-point
:math:`r_k` and coupling input :math:`u^c_k`:

.. math::

    \hat x^-_{k+1} &= \Phi \hat x_k + \Gamma_r r_k + \Gamma_u(\hat f_k + u^c_k) + L_d (y_k - \hat x_k),
    \qquad L_d = \Phi - \lambda I,

    \hat f_{k+1} &= \hat f_k + \gamma\, F\,(y_{k+1} - \hat x^-_{k+1}),
    \qquad F = \Gamma_u^T / (\Gamma_u^T \Gamma_u),\quad \gamma = \Gamma_f\, dt,

    \hat x_{k+1} &= \hat x^-_{k+1}.

The prediction :math:`\hat x^-` then passes through the plant's nonlinearities
(:func:`cavenv.vehicle_limits.limit_prediction`): on a step the vehicle's message reports at an
acceleration or braking limit, at the speed governor or held standing on its brakes, the step
the plant made there, and always
the speed floor (:math:`\dot p < 0 \to 0` and p held, a car whose brakes hold it at a
standstill); inside the linear range they change nothing.  While a limit binds the applied
acceleration does not depend on the fault, so the adaptive law is off on that step,
:math:`\hat f_{k+1} = \hat f_k`.

With :math:`e = y - \hat x` and :math:`\tilde f = f - \hat f` the error obeys
:math:`e_{k+1} = \lambda e_k + \Gamma_u \tilde f_k`, so :math:`P = I` solves the discrete
Lyapunov equation :math:`(\Phi - L_d)^T P (\Phi - L_d) - P = (\lambda^2 - 1) I < 0` and
:math:`F = E_d^T P` up to the normalisation (the discrete Wang-Daley condition).  For a
constant fault the pair :math:`(z, \tilde f)`, :math:`z = F e`, evolves with the matrix
:math:`\begin{bmatrix}\lambda & 1\\ -\gamma\lambda & 1-\gamma\end{bmatrix}`, whose
characteristic polynomial :math:`s^2 - (1 + \lambda - \gamma)s + \lambda` is Schur stable
(Jury) **if and only if** :math:`-1 < \lambda < 1` and :math:`0 < \gamma < 2(1 + \lambda)`,
i.e. :math:`0 < \Gamma_f < 2(1+\lambda)/dt`; poles are taken in :math:`[0, 1)` here (no
oscillating state estimate).  With the defaults (:math:`\lambda = 0`,
:math:`\Gamma_f = 2.5\ s^{-1}`, dt = 0.01 s) :math:`\tilde f_{k} = (1-\gamma)^k \tilde f_0`:
f_hat settles within 5 % of a step fault in :math:`\ln 0.05/\ln(1-\gamma) \approx 119` steps
= 1.19 s.

**Detection and isolation.**  Vehicle i is declared faulty once
:math:`|\hat f_i| > h` (``threshold``, default 0.1 m/s^2) has held for ``hold`` seconds; the
flag then stays set.  Without noise, f_hat is exactly 0 in a fault-free run up to rounding,
so the false-alarm rate is zero; a ``sensor_bias`` fault is *not* observable this way (the
vehicle's own loop and its broadcast state agree), which the tests state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .estimator_layout import D_F, D_GR, D_GU, D_PHI, E_FHAT, E_XHAT, E_YLAST, W_PRED, W_Y
from .group_model import DiscreteVehicle
from .vehicle_limits import limit_prediction


@dataclass(frozen=True)
class ObserverGains:
    """Gains of the discrete adaptive observer (module docstring)."""

    lam: float         # observer pole lambda of Phi - L_d, in [0, 1)
    gamma: float       # adaptation gain per step, Gamma_f * dt
    F: np.ndarray      # (4,) Gamma_u^T / |Gamma_u|^2


def stable_rate_range(pole: float, dt: float) -> tuple[float, float]:
    """Open interval of adaptation rates Gamma_f [1/s] for which the observer is stable."""
    return 0.0, 2.0 * (1.0 + pole) / dt


def design_observer(model: DiscreteVehicle, pole: float, rate: float, dt: float) -> ObserverGains:
    """Gains for observer pole ``pole`` (per step, in [0, 1)) and adaptation rate ``rate`` [1/s].

    :raises ValueError: if the pair is outside the stable range, with the range.
    """
    if not 0.0 <= pole < 1.0:
        raise ValueError(f"diagnosis.observer_pole: {pole} is outside the stable range [0, 1)")
    lo, hi = stable_rate_range(pole, dt)
    if not lo < rate < hi:
        raise ValueError(f"diagnosis.adaptation_rate: {rate} 1/s makes the observer unstable at dt = {dt} s "
                         f"and observer_pole = {pole}; the stable range is ({lo:g}, {hi:g}) 1/s "
                         "(0 < rate * dt < 2 (1 + pole))")
    g = model.Gamma_u
    return ObserverGains(pole, rate * dt, np.ascontiguousarray(g / float(g @ g)))


@njit(cache=True, inline="always")
def observer_predict(dm, est, b, j, correct, lam, r_p, r_q, u_c, a_d, code, work):
    """The first line of the module docstring for vehicle j of scenario b, into
    ``work[W_PRED, :4]``: x_hat and f_hat from ``est[b, j]``, y from its ``y_last``, the matrices
    from the packed ``dm`` (:mod:`cavenv.estimator_layout`); ``u_c`` the coupling and ``a_d`` the
    drag [m/s^2], ``code`` the limit that bound the step (from the message).  With
    L_d = Phi - lambda I the correction is folded in: Phi x_hat + L_d (y - x_hat) = Phi y - lambda (y - x_hat).
    Without ``correct`` (a missing message) it predicts only: Phi x_hat.  Then the plant's limits,
    governor and speed floor (:func:`cavenv.vehicle_limits.limit_prediction`, from the state the step
    starts at); returns whether a limit bound the step (f_hat is then held)."""
    fh = est[b, j, E_FHAT]
    src = E_YLAST if correct else E_XHAT
    for c in range(4):
        acc = dm[D_GR, c, 0] * r_p + dm[D_GR, c, 1] * r_q + dm[D_GU, 0, c] * (fh + u_c + a_d)
        for m in range(4):
            acc += dm[D_PHI, c, m] * est[b, j, src + m]
        if correct:
            acc -= lam * (est[b, j, E_YLAST + c] - est[b, j, E_XHAT + c])
        work[W_PRED, c] = acc
    return limit_prediction(work[W_PRED], est[b, j, src], est[b, j, src + 2], code, a_d, dm)


@njit(cache=True, inline="always")
def observer_correct(dm, gamma, work, f_hat):
    """The adaptive law: f_hat + gamma * F (y_{k+1} - x_pred), y_{k+1} = ``work[W_Y]``."""
    innov = 0.0
    for c in range(4):
        innov += dm[D_F, 0, c] * (work[W_Y, c] - work[W_PRED, c])
    return f_hat + gamma * innov
