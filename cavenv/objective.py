r"""The objective J of (12), defined once.

.. math::

    J = \int_{T_1}^{T_2} \sum_i \big[(M - \dot p_i)^2 + \vartheta\, \Delta r_i^T \Delta r_i\big]\, dt
    \quad [m^2/s],

summed over the vehicles on the road, with M the speed limit [m/s] and
:math:`\vartheta` = ``reward.setpoint_weight`` [1/s^2] (the paper's (12) weighs the tracking error
x~ = M - p_dot and the set-point increment Delta r of (16)).  :func:`objective_rate` is its
integrand for one vehicle, a numba ufunc: the kernel (:mod:`cavenv.simulator`) integrates it per
physics step, and :func:`cavenv.metrics.summarize` and :func:`~cavenv.metrics.per_vehicle_objective`
evaluate it on recorded arrays, so the env's reward, the metrics and the controllers that
optimise J use one definition.

The reward of the env is this integral over the env step scaled by
:func:`reward_scale` = ``reward.objective_weight`` / M^2 [s^2/m^2]: at M the speed term is then
((M - p_dot)/M)^2, dimensionless per second, and the Delta r term keeps (12)'s ratio to it.
"""

from __future__ import annotations

from numba import vectorize


@vectorize(["float64(float64, float64, float64, float64)"], cache=True)
def objective_rate(speed, dr2, speed_limit, vartheta):  # pragma: no cover - compiled
    """Integrand of (12) for one vehicle [m^2/s^2]: (M - p_dot)^2 + vartheta |Delta r|^2, with
    ``speed`` p_dot [m/s], ``dr2`` |Delta r|^2 [m^2], ``speed_limit`` M [m/s] and ``vartheta`` [1/s^2]."""
    e = speed_limit - speed
    return e * e + vartheta * dr2


def reward_scale(objective_weight: float, speed_limit: float) -> float:
    """[s^2/m^2] the factor from J of (12) [m^2/s] to the env reward: ``objective_weight`` / M^2."""
    return objective_weight / (speed_limit * speed_limit)
