r"""Counter-based random numbers: every draw is a pure function of (key, step, i, j, stream).

The simulator must be reproducible, run scenarios of a batch in parallel threads, and give
the same numbers whatever the batch size or the split of an episode into env steps.  A
sequential generator cannot do that without passing its state around; a counter-based one
can (the idea of Salmon et al., "Parallel random numbers: as easy as 1, 2, 3", SC 2011).
Here the bijection is SplitMix64's finaliser (Steele, Lea & Flood, OOPSLA 2014), applied twice:

.. math::

    c = ((k \cdot 512 + i) \cdot 512 + j) \cdot 16 + s,\qquad
    h = \mathrm{mix}(\mathrm{mix}(c) \oplus \kappa),\qquad u = \lfloor h / 2^{11} \rfloor\, 2^{-53}

with :math:`\kappa` the scenario's 64-bit key (drawn from the seeded generator when the
scenario is built), k the physics step, i, j < 512 vehicle (or link end) indices and
s < 16 a stream number.  Normal draws use the Box-Muller transform of two such uniforms.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# stream numbers (s above); each random quantity has its own
S_DROP, S_DELAY, S_GE, S_PROCESS_0, S_PROCESS_1, S_SENSOR_0, S_SENSOR_1 = 0, 1, 2, 3, 4, 5, 6

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 1.0 / 9007199254740992.0


@njit(cache=True, inline="always")
def _mix(z):
    z = z + _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def uniform(key, k, i, j, stream):
    """A uniform draw in [0, 1) for counter (k, i, j, stream) under ``key`` (uint64)."""
    c = np.uint64(((k * 512 + i) * 512 + j) * 16 + stream)
    h = _mix(_mix(c) ^ np.uint64(key))
    return float(h >> _S11) * _TWO_M53


@njit(cache=True, inline="always")
def normal_pair(key, k, i, j, stream):
    """Two independent standard normal draws (Box-Muller) from streams ``stream`` and ``stream + 1``."""
    u1 = 1.0 - uniform(key, k, i, j, stream)  # in (0, 1]: log is finite
    u2 = uniform(key, k, i, j, stream + 1)
    rad = np.sqrt(-2.0 * np.log(u1))
    return rad * np.cos(2.0 * np.pi * u2), rad * np.sin(2.0 * np.pi * u2)


@njit(cache=True)
def uniforms(key, k0, n, i, j, stream):
    """``n`` uniforms for steps k0 .. k0 + n - 1 (for tests and offline use)."""
    out = np.empty(n)
    for m in range(n):
        out[m] = uniform(key, k0 + m, i, j, stream)
    return out


def draw_key(rng: np.random.Generator) -> np.uint64:
    """A fresh 64-bit scenario key from a seeded generator."""
    return np.uint64(rng.integers(0, 2**63, dtype=np.int64)) * np.uint64(2) + np.uint64(rng.integers(0, 2))
