"""Safety, throughput and objective metrics of a :class:`~cavenv.rollout.Trajectory`.

All metrics are over vehicles while they drive; the distance metrics (``min_distance_m``,
``delta_violation_*``) also include the step of a crash (:func:`contact_rows`), and a driving
vehicle's distances include wrecks and the step it entered on.  ``energy_kJ`` is the total battery energy (25)
of all vehicles and ``energy_kJ_per_km`` that over the distance they drove.  ``max_decel_mps2`` is the hardest braking
[m/s^2] (an emergency stop shows as a value near ``vehicle.emergency_decel``; with the plant's limits on it is at
most ``vehicle.max_brake`` up to process noise), ``limit_s`` and ``governor_s`` the vehicle-seconds at an
acceleration or braking limit and at the speed governor (:mod:`cavenv.vehicle_limits`).  ``J`` is the objective of (12),
:math:`\\int (\\tilde x^T \\tilde x + \\vartheta \\Delta r^T \\Delta r) dt` with
:math:`\\tilde x_i = M - \\dot p_i`, in [m^2/s] (:mod:`cavenv.objective`), over the steps the kernel integrates
it on (:func:`driven_rows`: the steps a vehicle drove, including the one it crashed or left the road on),
so that it equals the sum of the env's ``info["objective"]``; ``mean_speed_ratio`` is the mean of
:math:`\\dot p_i / M`.
"""

from __future__ import annotations

import numpy as np

from .config import CAVConfig
from .geometry import C_LBOX, C_LIN, C_LTOT, C_R, Intersection
from .objective import objective_rate
from .rollout import Trajectory
from .schedule import box_speed
from .status import CRASHED, DRIVING, EXITED
from .vehicle_limits import LIMIT_ACCEL, LIMIT_BRAKE, LIMIT_GOVERNOR


def summarize(traj: Trajectory) -> dict:
    """A flat dict of metrics, ready for a table or JSON."""
    cfg = traj.config
    dt, M = cfg.dt, cfg.speed_limit
    act = traj.active
    speed = traj.X[..., 2]
    dr = traj.r - traj.r_nominal
    contact = contact_rows(traj)
    near = np.where(contact, traj.nearest, np.inf)
    viol = contact & (traj.nearest < cfg.delta)
    final = traj.status[-1] if len(traj.t) else np.zeros_like(traj.present, dtype=np.int8)
    n = int(traj.present.sum())
    accel = np.diff(speed, axis=0) / dt
    moving = act[1:] & act[:-1]
    rate = objective_rate(speed, np.sum(dr ** 2, -1), M, cfg.reward.setpoint_weight)
    J = float(np.sum(np.where(driven_rows(traj), rate, 0.0)) * dt)
    return {
        "controller": traj.controller,
        "seed": traj.seed,
        "vehicles": n,
        "exited": int(np.sum(final == EXITED)),
        "collisions": int(np.sum(final == CRASHED)),
        "min_distance_m": float(near.min()) if np.isfinite(near).any() else float("inf"),
        "delta_violation_steps": int(viol.sum()),
        "delta_violation_s": float(viol.any(axis=1).sum() * dt),
        "mean_speed_ratio": float(speed[act].mean() / M) if act.any() else 0.0,
        "speeding_s": float(np.sum(act & (speed > M + cfg.speed_tolerance)) * dt),
        "max_decel_mps2": float(-accel[moving].min()) if moving.any() else 0.0,
        "limit_s": float(np.sum(act & ((traj.limit == LIMIT_ACCEL) | (traj.limit == LIMIT_BRAKE))) * dt),
        "governor_s": float(np.sum(act & (traj.limit == LIMIT_GOVERNOR)) * dt),
        "J": J,
        "energy_kJ": float(traj.power.sum() * dt / 1e3),
        "energy_kJ_per_km": float(traj.power.sum() * dt / 1e3 / max(np.sum(np.where(act, speed, 0.0)) * dt / 1e3,
                                                                  1e-9)),
        "duration_s": float(traj.t[-1]) if len(traj.t) else 0.0,
        "J27_mean": float(np.nanmean(per_vehicle_objective(traj)["J"])) if act.any() else float("nan"),
    }


def driven_rows(traj: Trajectory) -> np.ndarray:
    """(T, N) bool: the rows the objective integrates, as the kernel does (every physics step a
    vehicle starts driving: those it drove, and the ones it crashed or left the road on); the
    row a vehicle is placed on the road also counts, which adds nothing as it enters at M."""
    out = traj.active.copy()
    for code in (CRASHED, EXITED):
        now = traj.status == code
        out[0] |= now[0]
        out[1:] |= now[1:] & ~now[:-1]
    return out


def contact_rows(traj: Trajectory) -> np.ndarray:
    """(T, N) bool: the rows the distance metrics read, every step a vehicle drove and the
    step it crashed on (its status there is already CRASHED); a wreck's own rows after that
    are not counted again, but the driving vehicles' distances include wrecks."""
    crashed = traj.status == CRASHED
    first = crashed.copy()
    first[1:] &= ~crashed[:-1]
    return traj.active | first


def per_vehicle_objective(traj: Trajectory) -> dict[str, np.ndarray]:
    r"""The objective (27) of every vehicle, over its own interval on the road.

    .. math::

        J_i = \frac{1}{T_{2,i} - T_{1,i}} \int_{T_{1,i}}^{T_{2,i}}
              \big[(M - \dot p_i)^2 + \vartheta\, |\Delta r_i|^2\big] dt + E_{i},

    with :math:`T_{1,i}`, :math:`T_{2,i}` [s] when vehicle i entered and left (or the episode
    ended), :math:`\vartheta` = ``reward.setpoint_weight`` and :math:`E_i` its battery energy
    (23).  The paper adds (m/s)^2 and energy without a scale; here E_i is counted in kJ.  Returns
    arrays over the vehicle axis (NaN for vehicles that never drove): ``T1_s``, ``T2_s``,
    ``tracking`` [(m/s)^2] and ``setpoint`` [m^2] (time averages), ``energy_kJ`` and ``J``.
    """
    cfg = traj.config
    dt, M = cfg.dt, cfg.speed_limit
    act = traj.active
    steps = act.sum(axis=0)
    drove = steps > 0
    first = np.where(drove, np.argmax(act, axis=0), 0)
    duration = np.where(drove, steps * dt, np.nan)
    T1 = np.where(drove, traj.t[first] - dt, np.nan)
    driven = driven_rows(traj)
    speed_err = np.where(driven, objective_rate(traj.X[..., 2], 0.0, M, 0.0), 0.0).sum(axis=0) * dt
    dr2 = np.where(driven, np.sum((traj.r - traj.r_nominal) ** 2, axis=-1), 0.0).sum(axis=0) * dt
    with np.errstate(invalid="ignore", divide="ignore"):
        tracking, setpoint = speed_err / duration, dr2 / duration
    energy = np.where(drove, traj.power.sum(axis=0) * dt / 1e3, np.nan)
    return {"T1_s": T1, "T2_s": T1 + duration, "tracking": tracking, "setpoint": setpoint,
            "energy_kJ": energy, "J": tracking + cfg.reward.setpoint_weight * setpoint + energy}


# ---------------------------------------------------------------------------------------------- traffic metrics
STOP_SPEED = 0.1  # [m/s] a stop begins when a driving vehicle's speed falls to or below this (SUMO's halting speed)
GO_SPEED = 1.0    # [m/s] and ends only once the speed rises above this (hysteresis: a crawl counts once)
TTC_CHUNK_PAIR_STEPS = 200_000  # pair-steps per block of the vectorised TTC (temporaries of ~10 MB: cache-sized)


def traffic_metrics(traj: Trajectory, stop_speed: float = STOP_SPEED, go_speed: float = GO_SPEED,
                    ttc_distance: float | None = None) -> dict:
    r"""Throughput, control delay, queues, stops and time to collision of one episode, as a flat
    JSON-ready dict.

    Vehicle counts (they add up to ``vehicles``, the present slots of :func:`summarize`):
    ``completed`` (left the map at the end of their route, status EXITED), ``crashed``,
    ``unfinished`` (still driving at the end of the recording) and ``never_entered`` (present but
    never placed on the road, e.g. an entry that stayed blocked).  ``entered`` = all but the last.
    ``unscheduled``: vehicles demanded whose entry the schedule could not fit in the horizon (slots
    not present, still waiting off the map at the horizon).

    **Analysis period** [w, t_end]: w = the config's ``warmup`` [s], t_end = ``t[-1]``, the end of
    the recording (the horizon, or the decision step the last vehicle left on when
    ``rollout(stop_when_done=True)`` ended early).

    * ``throughput_veh_per_min`` [veh/min]: vehicles that left the map at the end of their route
      within the analysis period, over its length ``throughput_window_s`` = t_end - w, times 60.
    * ``delay_s_per_veh`` [s]: mean **control delay** (HCM: the time lost against free flow through
      the intersection, waiting to enter included) over the vehicles that *arrived* at the map edge
      in the analysis period (:attr:`Trajectory.arrival` >= w; all of them when w = 0, also batch
      vehicles standing on an approach at t = 0, which arrived before), crashed ones aside
      (:func:`control_delays`):

      .. math:: d_i = (t^{out}_i - a_i) - T^{ff}_i(L_i),

      with :math:`a_i` the arrival, :math:`t^{out}_i` the exit (:func:`exit_times`) and
      :math:`T^{ff}_i(p)` the free-flow time to route position p at the route's own speed limits,
      M on the approach and the exit and the planned box speed of its turn,
      :math:`v_{box} = \min(M, \sqrt{a_{lat} R})`, in the box (:func:`free_flow_time`).  So a lone
      car that slows for its turn loses only the time of slowing and speeding up again, as in
      SUMO, where this is ``departDelay + timeLoss`` of its tripinfo (ideal speed = each lane's
      speed limit; the junction's internal lanes carry the turn speed).  A vehicle that has not
      finished by t_end counts with its delay so far, :math:`(t_{end} - a_i) - T^{ff}_i(p_i(t_{end}))`
      (0 progress for one still waiting to enter; for an unscheduled one the horizon replaces
      t_end, which it could not have entered before); ``delay_unfinished`` says how many of the
      ``delay_vehicles`` averaged did so (a lower bound of their delay).  ``delay_max_s`` is the
      largest.  NaN when no vehicle arrived in the period.
    * ``insertion_wait_s_per_veh`` [s]: mean over the same vehicles of the time from arrival to
      entering the map (SUMO's ``departDelay``), :math:`t^{in}_i - a_i - p^{in}_i / M`; so far, for
      one that had not entered.
    * ``backlog_veh``: time-mean over the analysis period of the vehicles arrived but waiting off
      the map; ``queue_veh``: that plus the vehicles stopped (speed <= ``stop_speed``) on an
      approach, the queue a loop detector upstream would see (SUMO: halting vehicles on the
      incoming edges plus those pending insertion).
    * ``stops_per_veh`` and ``stopped_s_per_veh``: mean over the ``entered`` vehicles of the number
      of stops (:func:`count_stops`: the speed :math:`\dot p` falls to ``stop_speed`` [m/s] or
      below while driving, and the stop lasts until it rises above ``go_speed`` [m/s]) and of the
      time [s] driven at ``stop_speed`` or below (a car held by a ``stop`` fault is stopped; a wreck
      no longer drives and is not).  NaN when no vehicle entered.
    * ``ttc_min_s`` [s]: the smallest time to collision over the episode
      (:func:`min_time_to_collision`): per recorded step, every pair of vehicles on the road with
      at least one of them driving (a wreck stands still), their plane positions extrapolated at
      constant velocity until the centre distance reaches delta of (6) (``ttc_distance``, when
      given); inf when no pair ever closes on a course that brings it within that distance.
      Footprints (5 m x 1.8 m) crossing at an angle touch at centre distances well above delta,
      so an episode with a crossing collision can keep a ``ttc_min_s`` above 0: read it beside
      ``collisions``, or pass a larger ``ttc_distance`` (e.g. the vehicle length).

    Entry detail: a vehicle placed on the road at the end of a physics step is recorded in that
    step's row with its entry state, and did not drive in it; one on the road from t = 0 (placed
    before the first step) drove in its first row, and its entry point is taken as
    :math:`p - \dot p\, dt` of that row (off by at most :math:`|\ddot p| dt^2 / 2`).  The two are
    told apart by the rule :func:`cavenv.rollout.rollout` records them with: r*_p is 0 in a row
    the vehicle did not drive in.

    :param traj: a recorded episode (:func:`cavenv.rollout`).
    :param stop_speed: [m/s] speed at or below which a driving vehicle is stopped (> 0).
    :param go_speed: [m/s] speed above which a stop ends (>= ``stop_speed``).
    :param ttc_distance: [m] centre distance that counts as a collision for ``ttc_min_s``;
        None: the config's delta.
    :raises ValueError: for thresholds or a ``ttc_distance`` out of range.
    """
    cfg = traj.config
    dt = cfg.dt
    T, N = traj.active.shape
    inter = Intersection(cfg.intersection)
    final = traj.status[-1] if T else np.zeros(N, dtype=np.int8)
    act = traj.active
    entered = traj.present & act.any(axis=0) if T else np.zeros(N, dtype=bool)
    completed = entered & (final == EXITED)
    crashed = entered & (final == CRASHED)
    unfinished = entered & (final == DRIVING)
    t_end = float(traj.t[-1]) if T else 0.0
    d = control_delays(traj, inter)
    backlog, queue = queue_lengths(traj, inter, d, stop_speed)
    period = period_summary(traj.arrival, d["delay"], d["insertion_wait"], d["finished"], d["exit"], crashed,
                            cfg.warmup, t_end, backlog, queue)
    stops = count_stops(traj.X[..., 2], act, stop_speed, go_speed)[entered]
    stopped_s = (np.sum(act & (traj.X[..., 2] <= stop_speed), axis=0) * dt)[entered]
    reach = cfg.delta if ttc_distance is None else ttc_distance
    ttc = min_time_to_collision(traj.xy, world_velocity(traj.X, traj.heading), traj.status, reach)
    return {
        "vehicles": int(traj.present.sum()),
        "entered": int(entered.sum()),
        "completed": int(completed.sum()),
        "crashed": int(crashed.sum()),
        "unfinished": int(unfinished.sum()),
        "never_entered": int(np.sum(traj.present & ~entered)),
        "unscheduled": int(np.sum(np.isfinite(traj.arrival) & ~traj.present)),
        **period,
        "stops_per_veh": float(stops.mean()) if stops.size else float("nan"),
        "stopped_s_per_veh": float(stopped_s.mean()) if stopped_s.size else float("nan"),
        "ttc_min_s": float(ttc.min()) if ttc.size else float("inf"),
    }


def period_summary(arrival: np.ndarray, delay: np.ndarray, insertion_wait: np.ndarray, finished: np.ndarray,
                   exit_time: np.ndarray, crashed: np.ndarray, warmup: float, t_end: float, backlog: float,
                   queue: float) -> dict:
    """The analysis-period columns of :func:`traffic_metrics` from per-vehicle (N,) arrays: ``arrival``
    [s] (NaN: no demand), control ``delay`` [s] and ``insertion_wait`` [s] (so far, for one not
    ``finished``), ``exit_time`` [s] (NaN: did not leave the end of its route), ``crashed``; the
    period [``warmup``, ``t_end``] [s] and the time-mean ``backlog`` and ``queue`` [veh] over it.
    One definition for every simulator measured (ours, SUMO's tripinfo)."""
    window = t_end - warmup
    use = np.isfinite(arrival) & ~crashed & (window > 0.0)  # an empty recording has no analysis period
    if warmup > 0.0:  # with none, batch vehicles standing on the road at t = 0 (arrived before) count too
        use &= arrival >= warmup
    dly, wait, done = delay[use], insertion_wait[use], finished[use]
    with np.errstate(invalid="ignore"):
        exits = finished & (exit_time >= warmup) & (exit_time <= t_end)
    nan = float("nan")
    return {
        "throughput_window_s": window,
        "throughput_veh_per_min": float(exits.sum() / window * 60.0) if window > 0 else nan,
        "delay_s_per_veh": float(dly.mean()) if dly.size else nan,
        "delay_max_s": float(dly.max()) if dly.size else nan,
        "delay_vehicles": int(dly.size),
        "delay_unfinished": int(np.sum(~done)),
        "insertion_wait_s_per_veh": float(wait.mean()) if wait.size else nan,
        "backlog_veh": backlog,
        "queue_veh": queue,
    }


def free_flow_time(cfg: CAVConfig, inter: Intersection, route: np.ndarray, p: np.ndarray) -> np.ndarray:
    r"""Free-flow time [s] from the start of route ``route`` to position ``p`` [m] along it, at the
    route's own speed limits: M on the approach (length :math:`l_{in}`) and the exit, the planned box
    speed :math:`v_{box}` of its turn (:func:`cavenv.schedule.box_speed`) over the box (length
    :math:`l_{box}`), with instant speed changes (as SUMO's ideal speed for ``timeLoss``):

    .. math:: T^{ff}(p) = \frac{\min(p, l_{in})}{M} + \frac{\mathrm{clip}(p - l_{in}, 0, l_{box})}{v_{box}}
              + \frac{\max(p - l_{in} - l_{box}, 0)}{M}.

    Arrays broadcast; ``route`` indexes the route table."""
    M = cfg.speed_limit
    row = inter.table[np.asarray(route, dtype=np.int64)]
    l_in, l_box = row[..., C_LIN], row[..., C_LBOX]
    vbox = np.array([box_speed(cfg, r) for r in inter.table[:, C_R]])[np.asarray(route, dtype=np.int64)]
    p = np.asarray(p, dtype=float)
    return (np.minimum(p, l_in) / M + np.clip(p - l_in, 0.0, l_box) / vbox
            + np.maximum(p - l_in - l_box, 0.0) / M)


def control_delays(traj: Trajectory, inter: Intersection | None = None) -> dict[str, np.ndarray]:
    r"""Per demanded vehicle (N,) arrays for :func:`traffic_metrics`: ``delay`` [s], the control
    delay (or the delay so far of one that had not finished), ``insertion_wait`` [s], ``finished``
    (bool), ``entry`` [s] when it entered the map (NaN: never) and ``exit`` [s] when it left the
    end of its route (NaN: not).  NaN delay and wait for slots without demand.

    Vehicles that did not finish are measured at t_end = ``t[-1]``: a driving or crashed one at its
    position then, one waiting to enter with no progress; an unscheduled one (not ``present``) at the
    horizon, before which it could not enter.
    """
    cfg = traj.config
    inter = Intersection(cfg.intersection) if inter is None else inter
    dt, M = cfg.dt, cfg.speed_limit
    T, N = traj.active.shape
    act = traj.active
    arrival = traj.arrival
    demanded = np.isfinite(arrival)
    route = np.where(traj.present, traj.route, 0)
    route_length = inter.table[route, C_LTOT]
    final = traj.status[-1] if T else np.zeros(N, dtype=np.int8)
    entered = traj.present & act.any(axis=0) if T else np.zeros(N, dtype=bool)
    completed = entered & (final == EXITED)
    t_end = float(traj.t[-1]) if T else 0.0
    t_in, p_in = entry_points(traj.t, traj.X[..., 0], traj.X[..., 2], act, traj.r_nominal[..., 0], dt)
    exit_row = np.where(completed, np.argmax(traj.status == EXITED, axis=0), -1) if T else np.full(N, -1)
    t_out = exit_times(traj.t, traj.X[..., 0], exit_row, route_length, p_in, dt)
    p_end = np.where(entered, traj.X[-1, :, 0], 0.0) if T else np.zeros(N)
    until = np.where(traj.present, t_end, cfg.horizon)
    with np.errstate(invalid="ignore"):
        delay = np.where(completed, t_out - arrival - free_flow_time(cfg, inter, route, route_length),
                         until - arrival - free_flow_time(cfg, inter, route, np.minimum(p_end, route_length)))
        wait = np.where(entered, t_in - arrival - np.nan_to_num(p_in) / M, until - arrival)
    return {"delay": np.where(demanded, delay, np.nan), "insertion_wait": np.where(demanded, wait, np.nan),
            "finished": completed, "entry": np.where(entered, t_in, np.nan), "exit": t_out}


def queue_lengths(traj: Trajectory, inter: Intersection, delays: dict[str, np.ndarray],
                  stop_speed: float = STOP_SPEED) -> tuple[float, float]:
    """Time-means over the analysis period [warmup, t_end] of (vehicles waiting off the map,
    that plus the vehicles stopped on an approach): ``backlog_veh`` and ``queue_veh`` of
    :func:`traffic_metrics`; NaN for an empty period.  ``delays`` is :func:`control_delays`'s."""
    cfg = traj.config
    T = traj.t.shape[0]
    w = cfg.warmup
    t_end = float(traj.t[-1]) if T else 0.0
    if t_end <= w:
        return float("nan"), float("nan")
    arrival = traj.arrival
    demanded = np.isfinite(arrival)
    left = np.where(np.isfinite(delays["entry"]), delays["entry"], t_end)  # waiting until it entered
    overlap = np.clip(np.minimum(left, t_end) - np.maximum(np.where(demanded, arrival, t_end), w), 0.0, None)
    backlog = float(overlap[demanded].sum() / (t_end - w))
    rows = traj.t > w
    l_in = inter.table[np.where(traj.present, traj.route, 0), C_LIN]
    stopped = traj.active[rows] & (traj.X[rows, :, 0] < l_in) & (traj.X[rows, :, 2] <= stop_speed)
    return backlog, backlog + float(stopped.sum(axis=1).mean()) if stopped.shape[0] else backlog


def entry_points(t: np.ndarray, p: np.ndarray, v: np.ndarray, active: np.ndarray, r_nominal_p: np.ndarray,
                 dt: float) -> tuple[np.ndarray, np.ndarray]:
    r"""(N,) time t_in [s] and route position p_in [m] at which each vehicle was placed on the road
    (NaN for one never on it), from (T, N) arrays: p [m], speed v [m/s], ``active`` and the
    recorded r*_p [m] (0 in a row the vehicle did not drive in).

    The first active row k of vehicle i holds its entry state when it did not drive in it
    (placed at the end of step k: t_in = t[k], p_in = p[k]); otherwise the vehicle was on the road
    from t = 0 and drove in row k = 0: t_in = t[0] - dt, p_in = p[0] - v[0] dt.
    """
    T, N = active.shape
    drove = active.any(axis=0)
    if T == 0:
        return np.full(N, np.nan), np.full(N, np.nan)
    first = np.argmax(active, axis=0)
    cols = np.arange(N)
    moved = r_nominal_p[first, cols] != 0.0
    t_in = t[first] - np.where(moved, dt, 0.0)
    p_in = p[first, cols] - np.where(moved, v[first, cols] * dt, 0.0)
    return np.where(drove, t_in, np.nan), np.where(drove, p_in, np.nan)


def exit_times(t: np.ndarray, p: np.ndarray, exit_row: np.ndarray, route_length: np.ndarray, p_in: np.ndarray,
               dt: float) -> np.ndarray:
    r"""(N,) time [s] at which p crossed the end of the route, linearly interpolated inside the
    physics step of ``exit_row`` (the first row a vehicle is EXITED in; -1 for none: NaN).

    Row e holds the state at t[e] with :math:`p_e \ge L` [m]; the step started at t[e] - dt [s]
    from :math:`p_{e-1} < L` (``p_in`` when row e is the vehicle's first); then
    :math:`t^{out} = t_e - dt + dt\,(L - p_{e-1}) / (p_e - p_{e-1})`.
    """
    N = exit_row.shape[0]
    done = exit_row >= 0
    if not done.any():
        return np.full(N, np.nan)
    e = np.where(done, exit_row, 0)
    cols = np.arange(N)
    p_e = p[e, cols]
    p_prev = np.where(e > 0, p[np.maximum(e - 1, 0), cols], p_in)
    with np.errstate(invalid="ignore"):
        p_prev = np.where(np.isfinite(p_prev) & (p_prev < route_length), p_prev, np.minimum(p_e, route_length))
    step = p_e - p_prev
    frac = np.divide(route_length - p_prev, step, out=np.ones(N), where=step > 0)
    return np.where(done, t[e] - dt + dt * np.clip(frac, 0.0, 1.0), np.nan)


def count_stops(speed: np.ndarray, active: np.ndarray, stop_speed: float = STOP_SPEED,
                go_speed: float = GO_SPEED) -> np.ndarray:
    r"""(N,) number of stops of each vehicle from (T, N) speeds [m/s] and the ``active`` mask.

    A two-threshold latch per vehicle: it sets when a driving vehicle's speed is at or below
    ``stop_speed`` [m/s] and clears when the speed is above ``go_speed`` [m/s] (or the vehicle is
    not driving); between the two thresholds it holds.  Every setting of the latch is one stop, so
    a speed that crawls around ``stop_speed`` counts once, and a vehicle that is stopped in its
    first row counts one stop.  SUMO counts a halt at 0.1 m/s (its ``waitingCount``) without the
    hysteresis.  Vectorised: the latch value of a row is that of the last row at or before it where
    a threshold decides (a forward fill of decisive row indices).

    :raises ValueError: unless 0 < stop_speed <= go_speed, or for mismatched shapes.
    """
    speed, active = np.asarray(speed, dtype=float), np.asarray(active, dtype=bool)
    if speed.shape != active.shape or speed.ndim != 2:
        raise ValueError(f"speed: shape {speed.shape} must be (T, N) and equal that of active, {active.shape}")
    if not (0.0 < stop_speed <= go_speed < np.inf):
        raise ValueError(f"stop_speed, go_speed: {stop_speed!r}, {go_speed!r} [m/s]; expected "
                         f"0 < stop_speed <= go_speed, both finite")
    T, N = speed.shape
    if T == 0:
        return np.zeros(N, dtype=np.int64)
    stopped = active & (speed <= stop_speed)
    decisive = stopped | ~active | (speed > go_speed)
    rows = np.where(decisive, np.arange(T)[:, None], -1)
    np.maximum.accumulate(rows, axis=0, out=rows)
    latch = np.take_along_axis(stopped, np.maximum(rows, 0), axis=0) & (rows >= 0)
    return latch[0].astype(np.int64) + np.sum(latch[1:] & ~latch[:-1], axis=0)


def world_velocity(X: np.ndarray, heading: np.ndarray) -> np.ndarray:
    r"""(..., 2) plane velocity [m/s] from route states X [..., (p, q, p_dot, q_dot)] and the
    heading [rad] of the route tangent: :math:`\dot p\,(\cos h, \sin h) + \dot q\,(-\sin h, \cos h)`
    (q is to the left; the curvature term :math:`-\kappa q \dot p` of a turn is left out)."""
    c, s = np.cos(heading), np.sin(heading)
    vp, vq = X[..., 2], X[..., 3]
    return np.stack([vp * c - vq * s, vp * s + vq * c], axis=-1)


def pair_time_to_collision(dx: np.ndarray, dv: np.ndarray, delta: float) -> np.ndarray:
    r"""Time to collision [s] of pairs at relative position ``dx`` [m] and velocity ``dv`` [m/s]
    (arrays [..., 2], of j relative to i), both extrapolated at constant velocity: the smallest
    :math:`\tau \ge 0` with :math:`|dx + dv\,\tau| = \delta`, the root of

    .. math:: a\tau^2 + 2b\tau + c = 0,\quad a = |dv|^2,\ b = dx \cdot dv,\ c = |dx|^2 - \delta^2,

    :math:`\tau = c / (-b + \sqrt{b^2 - ac})` (the smaller root, in the form without cancellation).
    inf when the pair is not closing (b >= 0) or passes wider than delta (b^2 < ac); 0 when it is
    closing and already within delta (c <= 0).  Two vehicles 10 m apart closing at 2 m/s along
    the line between them, delta = 2 m: tau = (10 - 2) / 2 = 4 s.

    The pair is two discs of diameter delta around the centres, the distance of (6): this is the
    circle form of the two-dimensional TTC (Hayward 1972 defined TTC as the time to collision if
    speeds and paths are kept; Hou, List & Guo, Comput. Intell. Neurosci. 2014, 761047, for the
    plane).  Along a lane it is the classical gap over closing speed, (d - delta) / |dv|.
    """
    dx, dv = np.asarray(dx, dtype=float), np.asarray(dv, dtype=float)
    if dx.shape != dv.shape or dx.shape[-1:] != (2,):
        raise ValueError(f"dx, dv: shapes {dx.shape} and {dv.shape}; expected the same shape (..., 2)")
    return _ttc(dx[..., 0], dx[..., 1], dv[..., 0], dv[..., 1], delta)


def _ttc(dxx: np.ndarray, dxy: np.ndarray, dvx: np.ndarray, dvy: np.ndarray, delta: float) -> np.ndarray:
    """:func:`pair_time_to_collision` on the components [m, m, m/s, m/s] of dx and dv."""
    b = dxx * dvx + dxy * dvy
    c = dxx * dxx + dxy * dxy - delta * delta
    disc = np.asarray(b * b - (dvx * dvx + dvy * dvy) * c)  # an array (also 0-d) to work in place
    hit = (b < 0.0) & (disc >= 0.0)
    out = np.full(b.shape, np.inf)
    np.sqrt(disc, out=disc, where=hit)
    np.subtract(disc, b, out=disc, where=hit)  # -b + sqrt(b^2 - ac) > 0 where hit
    np.divide(c, disc, out=out, where=hit & (c > 0.0))
    out[hit & (c <= 0.0)] = 0.0
    return out


def min_time_to_collision(xy: np.ndarray, velocity: np.ndarray, status: np.ndarray, delta: float) -> np.ndarray:
    r"""(T,) smallest time to collision [s] (:func:`pair_time_to_collision`) of each recorded step
    over the pairs of vehicles on the road (DRIVING or CRASHED) with at least one DRIVING; a
    CRASHED vehicle's velocity counts as 0.  inf for a step without such a closing pair.

    ``xy`` (T, N, 2) [m], ``velocity`` (T, N, 2) [m/s], ``status`` (T, N).  Vectorised over blocks
    of steps (:data:`TTC_CHUNK_PAIR_STEPS` pair-steps each) and, per block, over the pairs of the
    vehicles on the road in it, so the cost follows the traffic rather than the slot count.
    """
    if isinstance(delta, bool) or not isinstance(delta, (int, float, np.floating)) or not 0.0 < delta < np.inf:
        raise ValueError(f"delta (ttc_distance): {delta!r} [m]; expected a finite distance > 0")
    status = np.asarray(status)
    T, N = status.shape
    if xy.shape != (T, N, 2) or velocity.shape != (T, N, 2):
        raise ValueError(f"xy, velocity: shapes {xy.shape} and {velocity.shape}; expected (T, N, 2) = {(T, N, 2)} "
                         f"from status")
    out = np.full(T, np.inf)
    if T == 0 or N < 2:
        return out
    driving = status == DRIVING
    on = driving | (status == CRASHED)
    vel = np.where(driving[..., None], velocity, 0.0)
    seen = on.any(axis=0)
    first_on = np.where(seen, np.argmax(on, axis=0), T)  # a slot is on the road over one run of rows
    last_on = np.where(seen, T - 1 - np.argmax(on[::-1], axis=0), -1)
    k = 0
    while k < T:
        rows = T - k
        while True:  # the largest block (halving) whose pairs fit the budget
            cols = np.flatnonzero((first_on < k + rows) & (last_on >= k))
            pairs = cols.size * (cols.size - 1) // 2
            if pairs * rows <= TTC_CHUNK_PAIR_STEPS or rows == 1:
                break
            rows = max(1, min(rows // 2, TTC_CHUNK_PAIR_STEPS // pairs))
        sl = slice(k, k + rows)
        k += rows
        if cols.size < 2:
            continue
        i, j = np.triu_indices(cols.size, 1)
        i, j = cols[i], cols[j]
        on_b, drv_b = on[sl], driving[sl]
        use = on_b[:, i] & on_b[:, j] & (drv_b[:, i] | drv_b[:, j])
        px, py, vx, vy = xy[sl, :, 0], xy[sl, :, 1], vel[sl, :, 0], vel[sl, :, 1]
        ttc = _ttc(px[:, j] - px[:, i], py[:, j] - py[:, i], vx[:, j] - vx[:, i], vy[:, j] - vy[:, i], delta)
        ttc[~use] = np.inf
        out[sl] = ttc.min(axis=1)
    return out
