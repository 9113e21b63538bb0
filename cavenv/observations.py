"""Per-agent observation vectors, built for all vehicles at once by a compiled kernel.

Layout of one agent's observation (``obs_dim = 11 + 8 K``, K = ``n_neighbors``):

=====  ===============  ======  =======================================================
index  name             unit    meaning
=====  ===============  ======  =======================================================
0      p                m       own measured longitudinal position along the route, (1)
1      q                m       own lateral offset (left of the lane centre)
2      p_dot            m/s     own longitudinal speed
3      q_dot            m/s     own lateral speed
4      r*_p - p         m       nominal set-point ahead of the vehicle
5      r*_q - q         m       nominal lateral set-point offset
6      to_box           m       distance to the crossing box entry (negative once past)
7      to_exit          m       distance left to the end of the route
8      t                s       time since the start of the episode
9      f_hat            m/s^2   own fault estimate (:mod:`cavenv.diagnosis`)
10     detected         -       1 once the vehicle's fault has been declared
11+8k  dx, dy           m       k-th nearest received vehicle, in the ego frame (x ahead, y left)
       dvx, dvy         m/s     its velocity relative to ego, in the ego frame
       f_hat            m/s^2   the estimate of its fault
       detected         -       1 if its fault has been declared
       age              s       age of the newest message received from it (0: sent now)
       mask             -       1 if slot k holds a vehicle, else 0 (then the slot is all 0)
=====  ===============  ======  =======================================================

**Version 1** (``observation_version=1``, :mod:`cavenv.cavftc_v1`; ``obs_dim = 11 + 9 K + 15``): each
neighbour block gains a flag before its mask, and a block of route features follows the neighbours:

=========  ===============  ======  ===================================================
index      name             unit    meaning
=========  ===============  ======  ===================================================
11+9k      dx ... age       ...     as in version 0 (entries 0-6 of the block)
11+9k+7    stopped          -       1 if it is crashed, or its received speed is below 0.1 m/s
11+9k+8    mask             -       1 if slot k holds a vehicle
R+0        own              -       1 if a vehicle is ahead on the ego's own route
R+1        own_gap          m       its gap p_j - p_i - G (G the virtual-lane gap of one route)
R+2        own_closing      m/s     p_dot_i - p_dot_j (positive: closing in)
R+3        own_stopped      -       1 if it is crashed or stopped
R+4        own_margin       m       the braking-distance margin h_lane = gap - (phi_i - phi_j)_+
R+5        yield            -       1 if the ego yields to a vehicle on a route that meets its own
R+6        yield_gap        m       u_j - u_i - G_ab in their virtual lane
R+7        yield_closing    m/s     p_dot_i - p_dot_j
R+8        yield_stopped    -       1 if it is crashed or stopped
R+9        yield_margin     m       max(h_lane, h_zone), h_zone = z_lo_ab - 0.25 - u_i - phi_i
R+10       yield_to_zone    m       z_lo_ab - u_i: how far the ego is from where it can touch j's path
R+11       yield_in_zone    -       1 if j has reached its own zone (u_j >= z_lo_ba)
R+12       lead             -       1 if a vehicle on a route that meets its own yields to the ego
R+13       lead_gap         m       u_i - u_j - G_ba, of the nearest such vehicle
R+14       lead_closing     m/s     p_dot_j - p_dot_i
=========  ===============  ======  ===================================================

with R = 11 + 9 K.  The virtual lanes are the shared route-pair geometry of
:mod:`cavenv.route_pairs` (reference points c, gaps G, zones [z_lo, z_hi], touching distance D):
for the ego i on route a and a vehicle j on route b != a whose covers can touch a's,
u_i = p_i - c_ab, u_j = p_j - c_ba.  The ego *yields* to j when j is reserved to pass the pair's
reference point first (planned times of the reserved profiles, :func:`cavenv.schedule.time_to_reach`),
or is a wreck, and the ego is not a full gap past it (u_i - u_j < G_ba), or when j is reserved after
the ego but already a full gap ahead of it (u_j - u_i >= G_ab) -- the order of the CBF-QP's virtual
lanes once a planned leader has fallen behind -- while j has not cleared its zone
(u_j <= z_hi_ba + D) and the ego has not passed its own (u_i <= z_hi_ab); j yields to the ego
otherwise (not a wreck), while the ego has not cleared its zone (u_i <= z_hi_ab + D) and j has not
passed its own.  The margins are the CBF-QP's braking-distance barriers
(:mod:`cavftc.controllers.cbf_qp`) with one braking b = ``vehicle.max_brake`` for both cars:
phi = p_dot^2 / (2 b) [m] (0 for a wreck); h >= 0 says the ego, braking at b, stays a gap behind j
braking at b (or, for h_zone, stops before its conflict zone).  Of the own and the yield group the
vehicle with the smallest margin is reported, of the lead group the one with the smallest gap
(zeros and flag 0 where there is none).  Other vehicles enter as received (the neighbours' rule: on
the road, newest message at most ``channel.max_age`` old, within ``v2v_range``), the ego as it
measures itself; positions p are along each one's route, the gaps' sign says overlap (< 0: closer
than the virtual lane allows).

**Normalised observations** (``normalize_observations=True`` on every view of :mod:`cavenv.cavftc_v0`):
each entry divided by a fixed scale of the config (:func:`observation_scale`), so that all are O(1):
positions and distances by the longest route L [m]; q, q_dot by 1; speeds by M [m/s]; r*_p - p by
the loop's steady lead at M, (k_d/k_p) M [m] (:func:`steady_lead`: 26.8 m with the paper's loop,
53.6 m with the reproduction's); t by the horizon [s]; fault estimates by the brake limit
``vehicle.max_brake`` [m/s^2] (a fault as large as the brakes reads 1; the diagnosis saturates
estimates at ``f_max``, so they stay within f_max / max_brake); neighbour offsets by
min(``v2v_range``, L) [m]; message ages by ``channel.max_age`` [s]; flags by 1; in version 1 the
route gaps, margins and distances by min(``v2v_range``, L) [m] and the closing speeds by M.  The observation
space's bounds are divided by the same scales.  One entry is O(1) only while the car follows its
plan: r*_p - p grows while a car is held behind it (a car standing behind a wreck reads about 0.5
more per second: 13.5 after 25 s).

Neighbours are the vehicles on the road (driving or crashed) whose newest message
(:mod:`cavenv.v2v_channel`) is at most ``channel.max_age`` old and puts them within
``v2v_range``, nearest first; with the ideal channel that message is their measurement now.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .config import CAVConfig
from .geometry import C_LIN, C_LTOT, route_pose
from .route_pairs import GEOMETRY_STEP, footprint_lanes
from .schedule import setpoint_p, time_to_reach
from .status import CRASHED, DRIVING, WAITING, coupled_predecessor

OWN_DIM = 11
NEIGHBOUR_DIM = 8      # version 0's neighbour block
NEIGHBOUR_DIM_V1 = 9   # version 1's: a stopped flag before the mask
ROUTE_DIM = 15         # version 1's route features
STOPPED_SPEED = 0.1    # [m/s] a received speed below this reads "stopped"
NO_LANES = np.zeros((0, 0, 0))  # the route geometry argument of a version-0 build


def neighbour_dim(version: int) -> int:
    """Length of one neighbour block of observation ``version``."""
    return NEIGHBOUR_DIM if version == 0 else NEIGHBOUR_DIM_V1


def obs_dim(cfg: CAVConfig, version: int | None = None) -> int:
    """Length of one agent's observation vector (of ``cfg.observation_version`` unless ``version``)."""
    v = cfg.observation_version if version is None else version
    return OWN_DIM + neighbour_dim(v) * cfg.n_neighbors + (ROUTE_DIM if v else 0)


def route_geometry(cfg: CAVConfig, version: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The route-pair geometry a build of ``cfg``'s observation (of ``cfg.observation_version`` unless
    ``version``) takes: (4, R, R) (reference points, gaps, zone_lo, zone_hi [m] of
    :func:`cavenv.route_pairs.conflict_lanes`) and (2,) the touching distance D [m] and the braking
    b = ``vehicle.max_brake`` [m/s^2] of the margins; :data:`NO_LANES` for version 0."""
    if (cfg.observation_version if version is None else version) == 0:
        return NO_LANES, np.zeros(2)
    lanes, touch = footprint_lanes(cfg)
    return (np.ascontiguousarray(np.stack([lanes.ref, lanes.gap, lanes.zone_lo, lanes.zone_hi])),
            np.array([touch, cfg.vehicle.max_brake]))


F_HAT = 9  # index of the own fault estimate, and of a neighbour's within its block
F_HAT_NEIGHBOUR = 4


def steady_lead(cfg: CAVConfig) -> float:
    """(k_d / k_p) M [m]: how far the set-point of the loop (2) leads a car cruising at M."""
    return cfg.vehicle.kd * cfg.speed_limit / cfg.vehicle.kp


def observation_scale(cfg: CAVConfig, route_length: float, version: int | None = None) -> np.ndarray:
    """(obs_dim,) the fixed scales of the normalised observation (module docstring), for the longest
    route ``route_length`` [m] (of ``cfg.observation_version`` unless ``version``)."""
    version = cfg.observation_version if version is None else version
    M, f = cfg.speed_limit, cfg.vehicle.max_brake
    own = [route_length, 1.0, M, 1.0, steady_lead(cfg), 1.0, route_length, route_length, cfg.horizon, f, 1.0]
    rng = min(cfg.v2v_range, route_length)
    nb = [rng, rng, M, M, f, 1.0, max(cfg.channel.max_age, cfg.dt)] + [1.0] * (neighbour_dim(version) - 7)
    route = [1.0, rng, M, 1.0, rng, 1.0, rng, M, 1.0, rng, rng, 1.0, 1.0, rng, M] if version else []
    assert len(own) == OWN_DIM and len(route) in (0, ROUTE_DIM)
    return np.array(own + nb * cfg.n_neighbors + route)


def obs_bounds(cfg: CAVConfig, route_length_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite (low, high) that every observation stays within, from the geometry and M."""
    # positions and distances [m]; r* - p = (a + k_d v)/k_p + Delta r can be large for a slow loop
    P = 2.0 * route_length_max + 1000.0 + 10.0 * cfg.max_delta_r \
        + (cfg.vehicle.kd * 10.0 * cfg.speed_limit + 20.0) / cfg.vehicle.kp
    V = 10.0 * cfg.speed_limit + 100.0                          # speeds [m/s]
    F = cfg.diagnosis.f_max                                     # fault estimates [m/s^2], saturated
    own_hi = np.array([P, P, V, V, P, P, P, P, cfg.horizon + cfg.decision_dt, F, 1.0])
    own_lo = -own_hi
    own_lo[8] = own_lo[10] = 0.0
    flags = neighbour_dim(cfg.observation_version) - 7
    nb_hi = np.array([P, P, 2 * V, 2 * V, F, 1.0, cfg.channel.max_age] + [1.0] * flags)
    nb_lo = np.array([-P, -P, -2 * V, -2 * V, -F, 0.0, 0.0] + [0.0] * flags)
    route_hi, route_lo = np.zeros(0), np.zeros(0)
    if cfg.observation_version:  # own (flag, gap, closing, stopped, margin), yield (the same, to_zone, in_zone), lead
        route_hi = np.array([1.0, P, 2 * V, 1.0, P] * 2 + [P, 1.0] + [1.0, P, 2 * V])
        route_lo = np.array([0.0, -P, -2 * V, 0.0, -2 * P] * 2 + [-P, 0.0] + [0.0, -P, -2 * V])
    hi = np.concatenate([own_hi, np.tile(nb_hi, cfg.n_neighbors), route_hi]).astype(np.float32)
    lo = np.concatenate([own_lo, np.tile(nb_lo, cfg.n_neighbors), route_lo]).astype(np.float32)
    return lo, hi


@njit(cache=True, inline="always")
def _plane_state(x, y, h, v_p, v_q, out, row):
    """Plane position and velocity of route speeds (v_p, v_q) at heading h, into out[row, :4]
    (indexed, not through a view: this runs for every pair of vehicles)."""
    c, s = np.cos(h), np.sin(h)
    out[row, 0], out[row, 1] = x, y
    out[row, 2] = v_p * c - v_q * s
    out[row, 3] = v_p * s + v_q * c


@njit(cache=True)
def _route_features(i, Y, status, route, phases, lanes, consts, dist, ideal, rx_y, row, base):
    """Version 1's route block (module docstring) of ego ``i`` into ``row[base:base + ROUTE_DIM]``
    (zeros on entry), over the vehicles j heard within range (``dist[j]`` finite); ``consts`` = (D, b)."""
    touch, two_b = consts[0], 2.0 * consts[1]
    a = route[i]
    pi, vi = Y[i, 0], Y[i, 2]
    stop_i = vi * vi / two_b  # the ego's braking distance at b [m]
    best_own, best_yield, best_lead = np.inf, np.inf, np.inf
    for j in range(Y.shape[0]):
        if not dist[j] < np.inf:
            continue
        b = route[j]
        g_ab = lanes[1, a, b]
        if not np.isfinite(g_ab):  # the two routes' covers never touch
            continue
        if ideal:
            pj, vj = Y[j, 0], Y[j, 2]
        else:
            pj, vj = rx_y[i, j, 0], rx_y[i, j, 2]
        stopped = 1.0 if status[j] == CRASHED or abs(vj) < STOPPED_SPEED else 0.0
        phi = max(stop_i - (0.0 if status[j] == CRASHED else vj * vj / two_b), 0.0)
        if b == a:
            gap = pj - pi - g_ab
            if pj > pi and gap - phi < best_own:
                best_own = gap - phi
                row[base + 0], row[base + 1], row[base + 2], row[base + 3] = 1.0, gap, vi - vj, stopped
                row[base + 4] = gap - phi
            continue
        ui, uj = pi - lanes[0, a, b], pj - lanes[0, b, a]
        g_ba = lanes[1, b, a]
        if status[j] == CRASHED or time_to_reach(phases[j], lanes[0, b, a]) < time_to_reach(phases[i],
                                                                                          lanes[0, a, b]):
            j_first = ui - uj < g_ba  # reserved first (a wreck: always), unless the ego is a full gap past it
        else:
            j_first = uj - ui >= g_ab  # reserved after the ego, but already a full gap ahead of it
        if j_first:
            gap = uj - ui - g_ab
            margin = max(gap - phi, lanes[2, a, b] - GEOMETRY_STEP - ui - stop_i)  # max(h_lane, h_zone)
            if uj <= lanes[3, b, a] + touch and ui <= lanes[3, a, b] and margin < best_yield:
                best_yield = margin
                row[base + 5], row[base + 6], row[base + 7], row[base + 8] = 1.0, gap, vi - vj, stopped
                row[base + 9] = margin
                row[base + 10] = lanes[2, a, b] - ui
                row[base + 11] = 1.0 if lanes[2, b, a] <= uj else 0.0
        elif status[j] != CRASHED:
            gap = ui - uj - g_ba
            if ui <= lanes[3, a, b] + touch and uj <= lanes[3, b, a] and gap < best_lead:
                best_lead = gap
                row[base + 12], row[base + 13], row[base + 14] = 1.0, gap, vj - vi


@njit(cache=True)
def build_observations(Y, status, route, table, phases, pred, f_hat, detected, k, dt, kp, kd, kc, n_neighbors,
                       v2v_range, rx_s, rx_y, max_age, lanes, consts, out, pose):
    """Fill ``out`` (N, obs_dim) for one scenario at step k (rows of vehicles not yet entered are
    zero) and ``pose`` (N, 3) with the plane poses the vehicles measure.

    ``Y`` (N, 4) are the measured states; ``rx_s`` (N, N) / ``rx_y`` (N, N, 4) what each
    vehicle has received from each other (empty arrays: the ideal channel, Y itself).  ``lanes``
    and ``consts``: :func:`route_geometry` (:data:`NO_LANES`: version 0's layout, else version 1's).
    """
    v1 = lanes.shape[0] > 0
    nd = NEIGHBOUR_DIM_V1 if v1 else NEIGHBOUR_DIM
    N = Y.shape[0]
    t = k * dt
    ideal = rx_s.shape[0] == 0
    out[:] = 0.0
    pose[:] = 0.0
    on_road = np.zeros(N, dtype=np.bool_)
    own = np.zeros((N, 5))  # x, y, vx, vy, age 0 of each vehicle as it measures itself
    for i in range(N):
        if status[i] != WAITING:  # entered: pose of a finished vehicle is where it left the road
            on_road[i] = status[i] == DRIVING or status[i] == CRASHED
            x, y, h = route_pose(table, route[i], Y[i, 0], Y[i, 1])
            pose[i, 0], pose[i, 1], pose[i, 2] = x, y, h
            _plane_state(x, y, h, Y[i, 2], Y[i, 3], own, i)
    dist = np.empty(N)
    nb = own.copy() if ideal else np.zeros((N, 5))  # the neighbours as received (ideal: measured)
    for i in range(N):
        if status[i] == WAITING:
            continue
        row = out[i]
        for c in range(4):
            row[c] = Y[i, c]
        j = coupled_predecessor(pred, status, i)
        row[4] = setpoint_p(phases, i, j, t, kp, kd, kc) - Y[i, 0]
        row[5] = -Y[i, 1]
        row[6] = table[route[i], C_LIN] - Y[i, 0]
        row[7] = table[route[i], C_LTOT] - Y[i, 0]
        row[8] = t
        row[9] = f_hat[i]
        row[10] = 1.0 if detected[i] else 0.0
        for j in range(N):
            dist[j] = np.inf
            if j == i:
                continue
            if not on_road[j]:  # (with the channel: a vehicle that has left says so, and is forgotten)
                continue
            if not ideal:
                if rx_s[i, j] < 0 or (k - rx_s[i, j]) * dt > max_age + 1e-9:
                    continue
                x, y, h = route_pose(table, route[j], rx_y[i, j, 0], rx_y[i, j, 1])
                _plane_state(x, y, h, rx_y[i, j, 2], rx_y[i, j, 3], nb, j)
                nb[j, 4] = (k - rx_s[i, j]) * dt
            dx, dy = nb[j, 0] - pose[i, 0], nb[j, 1] - pose[i, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d <= v2v_range:
                dist[j] = d
        if v1 and status[i] == DRIVING:
            _route_features(i, Y, status, route, phases, lanes, consts, dist, ideal, rx_y, row,
                            OWN_DIM + nd * n_neighbors)
        c, s = np.cos(pose[i, 2]), np.sin(pose[i, 2])
        vxi, vyi = own[i, 2], own[i, 3]
        for k2 in range(n_neighbors):  # the K nearest, nearest first (a selection: K << N, no sort)
            j = -1
            best = np.inf
            for m in range(N):
                if dist[m] < best:
                    best, j = dist[m], m
            if j < 0:
                break
            dist[j] = np.inf
            base = OWN_DIM + nd * k2
            dx, dy = nb[j, 0] - pose[i, 0], nb[j, 1] - pose[i, 1]
            dvx, dvy = nb[j, 2] - vxi, nb[j, 3] - vyi
            row[base + 0] = c * dx + s * dy
            row[base + 1] = -s * dx + c * dy
            row[base + 2] = c * dvx + s * dvy
            row[base + 3] = -s * dvx + c * dvy
            row[base + 4] = f_hat[j]
            row[base + 5] = 1.0 if detected[j] else 0.0
            row[base + 6] = nb[j, 4]
            if v1:
                speed = np.sqrt(nb[j, 2] * nb[j, 2] + nb[j, 3] * nb[j, 3])
                row[base + 7] = 1.0 if status[j] == CRASHED or speed < STOPPED_SPEED else 0.0
            row[base + nd - 1] = 1.0


@njit(cache=True, parallel=True)
def build_observations_batch(Y, status, route, table, phases, pred, f_hat, detected, k, dt, kp, kd, kc, n_neighbors,
                             v2v_range, rx_s, rx_y, max_age, lanes, consts, rows, out, pose):
    """:func:`build_observations` for the scenarios b with ``rows[b]`` of a batch, in parallel:
    ``Y`` (B, N, 4), ``status`` ... ``detected`` (B, N), ``k`` (B,) per-scenario steps, ``rx_s``
    (B, N + 1, N) / ``rx_y`` (B, N + 1, N, 4) the channel state (row N the coordinator, not
    used; empty arrays (B, 0, 0): the ideal channel), ``lanes`` / ``consts`` as there, ``out``
    (B, N, obs_dim) (float32 is fine) and ``pose`` (B, N, 3)."""
    ideal = rx_s.shape[1] == 0
    for b in prange(Y.shape[0]):
        if not rows[b]:
            continue
        if ideal:
            rs, ry = rx_s[b], rx_y[b]
        else:
            rs, ry = rx_s[b, :-1], rx_y[b, :-1]
        build_observations(Y[b], status[b], route[b], table, phases[b], pred[b], f_hat[b], detected[b], k[b], dt,
                           kp, kd, kc, n_neighbors, v2v_range, rs, ry, max_age, lanes, consts, out[b], pose[b])
