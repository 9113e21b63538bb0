r"""The V2V channel of (20): per-link packet drops, delays and range.

Every vehicle on the road sends a message every ``beacon_period`` (every physics step by default;
see :mod:`cavenv.diagnosis` for its content; it also repeats the inputs of the last
:data:`INPUT_HISTORY` steps).  Receivers are the other vehicles (row i < N) and the diagnosing coordinator
(row N, which is out of nobody's range).  For each directed link (i <- j) and message sent at
step s:

* **range**: vehicles farther apart than ``v2v_range`` at s do not hear each other;
* **drops** (:math:`\rho_{ij} = 0`): ``bernoulli``, independently with probability p; or
  ``gilbert_elliott``, a two-state Markov chain per link advanced at each message, with
  drop probability ``loss_good`` / ``loss_bad`` in its good / bad state, bad-to-good
  probability :math:`r = 1/\bar b` (``burst_length`` :math:`\bar b` messages) and good-to-bad
  probability :math:`g = r\,\pi_B/(1 - \pi_B)`, where
  :math:`\pi_B = (p - \ell_g)/(\ell_b - \ell_g)` makes the stationary drop rate p;
  the chain starts in its stationary distribution;
* **delay** :math:`\tau_{ij}`: ``delay`` plus a uniform whole number of steps up to
  ``delay_jitter`` (in steps of dt); the message arrives at :math:`s + \tau_{ij}`.

A receiver keeps the newest message that has arrived (``rx_s``: its send step, ``rx_y``: the
state in it); an older one arriving late is discarded.  ``rx_new`` marks the links on which a
newer message arrived at this step: (20) read literally applies :math:`C_{ij} X_j(t - \tau_{ij})`
only then.  All draws come from :mod:`cavenv.counter_rng`, so they do not depend on batch
size or on how an episode is split into env steps.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .config import CAVConfig
from .counter_rng import S_DELAY, S_DROP, S_GE, uniform

DROP_NONE, DROP_BERNOULLI, DROP_GE = 0, 1, 2


class ChannelParameters(NamedTuple):
    """The channel's parameters, by name; :func:`channel_parameters` packs them, in field
    order, into the float64 vector the kernel reads through the ``C_*`` indices."""

    model: float      # drop model: DROP_NONE, DROP_BERNOULLI or DROP_GE
    rate: float       # bernoulli: drop probability p
    g2b: float        # gilbert_elliott: good-to-bad probability g per message
    b2g: float        # gilbert_elliott: bad-to-good probability r = 1 / burst_length per message
    loss_good: float  # gilbert_elliott: drop probability in the good state
    loss_bad: float   # gilbert_elliott: drop probability in the bad state
    dmin: float       # smallest delay [steps]
    djit: float       # delay jitter [steps]: the delay is dmin + uniform{0, ..., djit}
    literal: float    # 1: (20) read literally (coupling only on a message arriving now), 0: hold
    v2v_range: float  # range [m] of a vehicle's radio
    max_age: float    # a message older than this [s] is stale
    period: float     # beacon period [steps], at least 1
    history: float    # steps of inputs a message repeats (input_history)


# indices into the channel parameter vector, by name; every field must have exactly one
_C = {name: i for i, name in enumerate(ChannelParameters._fields)}
C_MODEL, C_RATE, C_G2B, C_B2G = _C["model"], _C["rate"], _C["g2b"], _C["b2g"]
C_LOSS_GOOD, C_LOSS_BAD = _C["loss_good"], _C["loss_bad"]
C_DMIN, C_DJIT = _C["dmin"], _C["djit"]
C_LITERAL, C_RANGE, C_MAX_AGE = _C["literal"], _C["v2v_range"], _C["max_age"]
C_PERIOD, C_HISTORY = _C["period"], _C["history"]
if sorted(v for n, v in globals().items() if n.startswith("C_")) != list(range(len(_C))):
    raise ImportError("cavenv.v2v_channel: every field of ChannelParameters needs exactly one C_* index")

# columns of a message in the send ring: kind, y (4), u (5: cavenv.estimator_layout U_*), plane position (2)
M_KIND, M_Y, M_U, M_XY = 0, 1, 5, 10
N_MSG = 12
# a message also carries the inputs its sender applied over this many steps before it, so that
# a diagnoser can predict over a gap of lost messages with the inputs really applied
INPUT_HISTORY = 50
# what a vehicle does at a step: nothing; send (and receive) a diagnosable message; send a
# standing car's state (crashed: not diagnosed); only listen (it left the road during this env
# step, and its last observation is still to be made)
MSG_NONE, MSG_DRIVING, MSG_STANDING, MSG_LISTENING = 0, 1, 2, 3


def channel_parameters(cfg: CAVConfig) -> np.ndarray:
    """The kernel's parameter vector of the channel (module docstring; fields:
    :class:`ChannelParameters`)."""
    ch = cfg.channel
    model = ("none", "bernoulli", "gilbert_elliott").index(ch.drop_model)
    g2b = b2g = 0.0
    if model == DROP_GE:
        share_bad = (ch.drop_rate - ch.loss_good) / (ch.loss_bad - ch.loss_good)
        b2g = 1.0 / ch.burst_length
        g2b = b2g * share_bad / (1.0 - share_bad)
    values = ChannelParameters(
        model=model, rate=ch.drop_rate, g2b=g2b, b2g=b2g, loss_good=ch.loss_good, loss_bad=ch.loss_bad,
        dmin=round(ch.delay / cfg.dt), djit=round(ch.delay_jitter / cfg.dt),
        literal=float(ch.coupling == "literal"), v2v_range=cfg.v2v_range, max_age=ch.max_age,
        period=max(1, round(ch.beacon_period / cfg.dt)), history=input_history(cfg))
    return np.array(values, dtype=np.float64)


def input_history(cfg: CAVConfig) -> int:
    """Steps of inputs a message repeats: :data:`INPUT_HISTORY`, or one beacon period if longer."""
    return max(INPUT_HISTORY, round(cfg.channel.beacon_period / cfg.dt))


def ring_length(cfg: CAVConfig) -> int:
    """Slots of the send and arrival rings: the longest delay in steps, plus one, plus the
    input history a message carries."""
    ch = cfg.channel
    return int(round((ch.delay + ch.delay_jitter) / cfg.dt)) + 1 + input_history(cfg)


@njit(cache=True, inline="always")
def link_dropped(cpar, key, s, i, j, ge_state, b):
    """Whether the message sent at s on link (i <- j) is lost; advances the Gilbert-Elliott chain."""
    model = int(cpar[C_MODEL])
    if model == DROP_NONE:
        return False
    if model == DROP_BERNOULLI:
        return uniform(key, s, i, j, S_DROP) < cpar[C_RATE]
    g = ge_state[b, i, j]
    u = uniform(key, s, i, j, S_GE)
    if g < 0:  # first message on the link: the stationary distribution
        g2b, b2g = cpar[C_G2B], cpar[C_B2G]
        g = 1 if u < g2b / (g2b + b2g) else 0
    elif g == 1:
        g = 0 if u < cpar[C_B2G] else 1
    else:
        g = 1 if u < cpar[C_G2B] else 0
    ge_state[b, i, j] = g
    return uniform(key, s, i, j, S_DROP) < (cpar[C_LOSS_BAD] if g == 1 else cpar[C_LOSS_GOOD])


@njit(cache=True, inline="always")
def link_delay(cpar, key, s, i, j):
    """Delay [steps] of the message sent at s on link (i <- j)."""
    d = int(cpar[C_DMIN])
    jit = int(cpar[C_DJIT])
    if jit > 0:
        d += min(int(uniform(key, s, i, j, S_DELAY) * (jit + 1)), jit)
    return d


@njit(cache=True)
def channel_step(b, s, cpar, key, ring, arrivals, rx_s, rx_y, rx_new, ge_state):
    """Send the messages of step s (already in ``ring[b, :, s % D]``; only every
    ``beacon_period``) and deliver what arrives at s.

    ``arrivals`` (B, N + 1, D, N) holds, per receiver, arrival slot and sender, the newest send
    step due then (-1: none; the senders last, so that a step's deliveries read contiguous rows).
    Updates the receivers' ``rx_s``, ``rx_y``, ``rx_new`` in place.  A vehicle off the road at s
    (MSG_NONE: not yet entered, or gone since an earlier env step) is no receiver: it never
    drives again, so its rows are left as they are, pending arrivals included.
    """
    N = ring.shape[1]
    D = ring.shape[2]
    slot = s % D
    rng2 = cpar[C_RANGE] * cpar[C_RANGE]
    sending = s % int(cpar[C_PERIOD]) == 0
    for j in range(N if sending else 0):
        if ring[b, j, slot, M_KIND] == MSG_NONE or ring[b, j, slot, M_KIND] == MSG_LISTENING:
            continue
        xj, yj = ring[b, j, slot, M_XY], ring[b, j, slot, M_XY + 1]
        for i in range(N + 1):
            if i == j:
                continue
            if i < N:
                if ring[b, i, slot, M_KIND] == MSG_NONE:  # receiver not on the road
                    continue
                dx, dy = ring[b, i, slot, M_XY] - xj, ring[b, i, slot, M_XY + 1] - yj
                if dx * dx + dy * dy > rng2:
                    continue
            if link_dropped(cpar, key, s, i, j, ge_state, b):
                continue
            a = (s + link_delay(cpar, key, s, i, j)) % D
            if arrivals[b, i, a, j] < s:
                arrivals[b, i, a, j] = s
    for i in range(N + 1):
        if i < N and ring[b, i, slot, M_KIND] == MSG_NONE:  # off the road for good: nothing to deliver
            continue
        for j in range(N):
            a = arrivals[b, i, slot, j]
            arrivals[b, i, slot, j] = -1
            rx_new[b, i, j] = False
            if a > rx_s[b, i, j]:
                rx_s[b, i, j] = a
                for c in range(4):
                    rx_y[b, i, j, c] = ring[b, j, a % D, M_Y + c]
                rx_new[b, i, j] = True
