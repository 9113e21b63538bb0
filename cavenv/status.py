"""Status codes of a vehicle slot, and the coupling rule that reads them.

=====  =========  ==================================================================
code   name       meaning
=====  =========  ==================================================================
0      WAITING    not on the road yet (not due, its entry not clear, or not present)
1      DRIVING    on the road and controlled
2      EXITED     has passed the end of its route and left the road (final)
3      CRASHED    its footprint touched another's; stays on the road, stopped, as an
                  obstacle (final)
=====  =========  ==================================================================

A slot goes WAITING -> DRIVING -> EXITED or CRASHED and never back.  "On the road" means
DRIVING or CRASHED (:func:`on_road`): those are the vehicles the safety checks, the entry check
and the neighbour lists see.  The codes are ordered so that ``status <= DRIVING`` means "not
finished", but code should name the statuses it means rather than rely on the order.
"""

from __future__ import annotations

from numba import njit

WAITING, DRIVING, EXITED, CRASHED = 0, 1, 2, 3


@njit(cache=True, inline="always")
def on_road(s):
    """Whether status ``s`` is on the road (DRIVING or CRASHED)."""
    return s == DRIVING or s == CRASHED


@njit(cache=True, inline="always")
def coupled_predecessor(pred, status, i):
    r"""The vehicle i is coupled to: its same-lane predecessor ``pred[i]`` while that one is
    DRIVING, else -1 (no predecessor, not entered yet, left, or crashed).

    ``pred`` (N,) and ``status`` (N,) are one scenario's rows.  This is the coupling term
    :math:`u^c_i = k_c (\dot p_j - \dot p_i)` of (4) switched on or off; the channel may still
    switch it off for a stale predecessor (:mod:`cavenv.simulator`).

    Inlined into loops: an array argument read only on one branch keeps numba's reference
    counting of the argument in the loop (atomic operations per call), hence the read first.
    """
    j = pred[i]
    s = status[j]  # read unconditionally (j = -1 reads the last slot, unused then), see above
    return j if j >= 0 and s == DRIVING else -1
