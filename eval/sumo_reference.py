r"""Eclipse SUMO as a reference for delay and capacity on the library's own demand.

:func:`run_sumo` drives SUMO (through libsumo) on the same arrivals, geometry, routes, turn speeds and
signal plan as the library's scheduler (:mod:`cavenv.schedule`, :mod:`cavenv.signal_plan`), so its
delays and throughput can be set next to the library's.  Control delay is the traffic engineers'
one: SUMO's tripinfo ``departDelay`` (waiting to be inserted at the map edge) plus ``timeLoss``
(time lost on the road against driving the distance at the ideal speed, here the lane speed M).

**What is mapped how.**  Units are SI throughout: lengths [m], times [s], speeds [m/s].

- *Geometry* (:func:`export_network`): netconvert plain XML.  A centre node ``C`` at the origin with
  ``radius`` = ``intersection.corner_radius`` and four outer nodes ``N``, ``E``, ``S``, ``W`` at
  distance H + ``approach_length`` (H the box half side of :class:`~cavenv.geometry.Intersection`).
  Per approach an in edge ``<A>_in`` (outer node -> C) and an out edge ``<A>_out`` (C -> outer node),
  each with ``intersection.lanes`` lanes of ``lane_width``, speed M and its length forced with the
  ``length`` attribute to ``approach_length`` / ``exit_length``.  With ``radius`` = corner_radius
  netconvert cuts the edges exactly at the box edge H, so the edges' geometry matches the library's
  too (default geometry: lane ends at 11.50 m = H; :func:`export_network` checks it on every build).
  Right-hand traffic; SUMO numbers lanes from the right (index 0 = kerb side) and the library from
  the centre line (lane 0 next to it), so library lane k is SUMO lane ``lanes - 1 - k``.
- *Routes*: one explicit connection per library route (library lane k of the in edge to exit lane k
  of the out edge), no U-turns and no other connections, with ``speed`` = the library's planned box
  speed min(M, sqrt(lateral_accel R)) (M straight).  A SUMO route ``r<index>`` = [in edge, out edge].
- *Internal (junction) lanes*: SUMO draws its own paths through the box: straight ones are the 2H
  straight line of the library; turns are smoothed polylines instead of the library's quarter circles
  (a left turn may be split in two at an internal junction, where it waits for opposed traffic; its
  length is then the sum of both pieces).  On the default geometry (1 lane, 3.5 m, corner radius
  8 m) the internal lengths are 23.00 m straight (C_LBOX 23.00), 21.37 m left (20.81) and
  15.72 m right (15.32): turns are 2-3 % longer than C_LBOX (:func:`internal_lengths`).
- *Signal plan* (``traffic_light``, :func:`signal_program`): a static ``tlLogic`` ``cavftc`` with
  offset 0 whose phases are exactly :func:`cavenv.signal_plan.signal_plan`'s: per phase i, green g_i
  ('G' on the links of phase i's routes, 'r' elsewhere), amber ('y' on those links), all-red.
  Routes without a phase (a phase dropped for lack of demand) stay red.
- *Arrivals* (:func:`write_routes`): one ``<vehicle>`` per demanded vehicle (every scenario slot with
  a finite ``arrival``, also those the library could not schedule within the horizon), id = slot,
  ``depart`` = arrival rounded to the SUMO step, ``departPos="base"`` (the rear at the start of the
  in edge), ``departSpeed`` = M on its lane.  A vehicle that cannot be inserted at that speed waits
  (SUMO's insertion backlog, as the library's insertion wait).  Poisson demand only.
- *Vehicle type*: length, width, accel = decel = ``comfort_accel``, emergencyDecel = ``max_brake``,
  maxSpeed = M, speedFactor 1, speedDev 0 and sigma 0 (deterministic Krauss driving at the lane
  speed), minGap = the scheduler's closest same-lane centre spacing max(length + 2 margin,
  delta + margin) minus length, ``tau`` [s] a parameter (default 1 s, SUMO's), lane changing off
  (lcStrategic -1, lcSpeedGain, lcCooperative and lcKeepRight 0), the standstill at an all-way stop
  ``jmAllwayStopWait`` (and ``jmStopSignWait``) = ``scheduler.stop_time`` (at least one step: with a
  wait of 0 SUMO's vehicles roll through without stopping), and the stop line ``jmStoplineGap`` =
  ``schedule_margin`` before the box (where the library's vehicles stop, at red lights and stops).

**What differs from the library's model.**  SUMO's vehicles follow the Krauss car-following model
(safe speed from the leader's gap and ``tau``, accelerating at ``accel``) and junction rules instead
of the library's planned piecewise constant-acceleration profiles on a reservation; SUMO slows for a
turn only to the connection speed on the internal lane (it brakes before the junction to reach it)
and does not enforce the library's footprint-plus-margin reservation inside the box, only its link
foe relations.  The internal lanes are SUMO's, a few percent longer for turns (above).  At an
``allway_stop`` junction every vehicle stops ``schedule_margin`` before the box, waits
``jmAllwayStopWait`` and goes when SUMO's all-way-stop right-of-way model lets it (links SUMO deems
foes take turns; non-conflicting ones may go together); the library keeps first stopped, first to go
with its box-occupancy and footprint rule.  ``priority`` is netconvert's priority junction with the
N-S road major (edge priority 2, E-W 1): vehicles on the minor road slow down to look for foes even on an
empty net (about 3 s of time loss straight on the default geometry), major-road traffic drives through;
the library has no counterpart of it: it is the unsignalized rule-based reference.
The grade of ``intersection.grade`` is not exported (SUMO's Krauss ignores slope).

**Time loss and route length in SUMO.** A vehicle's ``routeLength`` is what it drove: from the rear at
the in edge's start (front at length + 0.1 m) to its front at the end of the out edge, i.e. approach +
internal + exit - length - 0.1 m. ``timeLoss`` is SUMO's integral of (1 - v / v_ideal) dt. Vehicles on
the map at the end are written by ``--tripinfo-output.write-unfinished`` with ``arrival`` -1
(``finished`` False, no ``exit``, time loss and route length so far). Vehicles never inserted by the end
are not written at all by SUMO 1.28 (a listing with depart -1 would be read the same way): their
``depart``, ``exit`` and ``route_length`` are NaN, ``depart_delay`` is t_end - arrival, ``time_loss``
and the waiting counts 0, so ``control_delay`` counts their whole wait so far. Inserted vehicles start
with their rear at the in edge's start (SUMO's ``base``), the library's with their centre at s = 0:
SUMO's vehicle is L/2 + 0.1 m ahead.

libsumo runs one simulation per process at a time; :func:`run_sumo` always closes it.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cavenv.config import CAVConfig
from cavenv.geometry import APPROACHES, C_R, Intersection
from cavenv.metrics import period_summary
from cavenv.schedule import Scenario, box_speed, same_lane_spacing
from cavenv.signal_plan import signal_plan

JUNCTIONS = ("traffic_light", "allway_stop", "priority")
# the SUMO junction that stands for each of the library's schedulers (``scheduler.kind``): the fixed-time
# light runs the library's own signal plan; the FCFS reservation has no SUMO counterpart, and the
# unsignalized rule-based junction it is compared with is netconvert's priority junction
JUNCTION_OF_SCHEDULER = {"fixed_time": "traffic_light", "all_way_stop": "allway_stop", "fcfs": "priority"}
DEFAULT_TAU = 1.0           # [s] Krauss tau of the vehicle type unless told otherwise (SUMO's own default)
CENTRE = "C"                # id of the centre node (and of its traffic light)
PROGRAM_ID = "cavftc"       # programID of the library's signal plan
VTYPE_ID = "cav"
MAJOR_ROADS = ("N", "S")    # the major road of a ``priority`` junction (edge priority 2; E and W: 1)
MAJOR_PRIORITY, MINOR_PRIORITY = 2, 1
SEED = 42                   # SUMO's --seed (nothing is random with sigma = 0 and speedDev = 0)
INSTALL_HINT = 'pip install -c constraints.txt -e ".[sumo]"'
# per approach: the unit vector from the centre towards the outer node (traffic comes from there)
_OUTWARD = {"N": (0.0, 1.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "W": (-1.0, 0.0)}


# ---------------------------------------------------------------------- SUMO install
def _sumo_home() -> str | None:
    try:
        import sumo

        return sumo.SUMO_HOME
    except (ImportError, AttributeError):
        return os.environ.get("SUMO_HOME")


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary (``netconvert``, ``sumo``) of the eclipse-sumo wheel, SUMO_HOME or PATH.

    :raises ImportError: naming the install command when it is not found.
    """
    home = _sumo_home()
    if home:
        for exe in (name, name + ".exe"):
            path = os.path.join(home, "bin", exe)
            if os.path.isfile(path) and os.access(path, os.X_OK):
                return path
    path = shutil.which(name)
    if path is None:
        raise ImportError(f"SUMO's {name} was not found (eclipse-sumo wheel, SUMO_HOME/bin or PATH); install the "
                          f"sumo extra: {INSTALL_HINT}")
    return path


def _libsumo():
    """libsumo, imported quietly (it prints a pyarrow-version notice that concerns parquet output only)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
    except ImportError as exc:
        raise ImportError(f"libsumo is not installed ({exc}); install the sumo extra: {INSTALL_HINT}") from None
    return libsumo


def require_sumo() -> None:
    """Raise ImportError (naming the install command) unless netconvert, sumo and libsumo are there."""
    sumo_binary("netconvert")
    _libsumo()


def _sumo_env() -> dict:
    env = dict(os.environ)
    home = _sumo_home()
    if home:
        env["SUMO_HOME"] = home
    return env


# ---------------------------------------------------------------------- network
def _sumo_lane(cfg: CAVConfig, k: int) -> int:
    """SUMO lane index (0 = kerb side) of library lane k (0 = next to the centre line)."""
    return cfg.intersection.lanes - 1 - k


def _check_junction(junction: str) -> None:
    if junction not in JUNCTIONS:
        raise ValueError(f"junction: {junction!r} is not one of {list(JUNCTIONS)}")


def export_network(cfg: CAVConfig, folder: str | Path, junction: str) -> Path:
    """Write plain nodes, edges and connections of the library's intersection and run netconvert.

    Lengths are the library's: in edges ``approach_length`` [m], out edges ``exit_length`` [m], the box
    half side H [m] from the centre; speed M [m/s]; one connection per library route with the route's
    box speed [m/s] (module docstring).  SUMO's internal lanes are its own smoothed paths: straight ones
    equal C_LBOX = 2H, turns are a few percent longer (:func:`internal_lengths`).

    :param junction: ``traffic_light`` (netconvert's default program; :func:`run_sumo` replaces it by
        :func:`signal_program`), ``allway_stop`` or ``priority``.
    :returns: path of ``intersection.net.xml`` in ``folder``.
    :raises ValueError: for an unknown junction kind or a geometry netconvert cannot reproduce
        (naming the field).
    """
    _check_junction(junction)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ic = cfg.intersection
    inter = Intersection(ic)
    far = inter.half_size + ic.approach_length
    nodes = [f'    <node id="{CENTRE}" x="0.00" y="0.00" type="{junction}" radius="{ic.corner_radius:.6g}"/>']
    edges = []
    for a in APPROACHES:
        ux, uy = _OUTWARD[a]
        nodes.append(f'    <node id="{a}" x="{far * ux:.6f}" y="{far * uy:.6f}" type="dead_end"/>')
        prio = MAJOR_PRIORITY if a in MAJOR_ROADS else MINOR_PRIORITY
        for eid, src, dst, length in ((f"{a}_in", a, CENTRE, ic.approach_length),
                                      (f"{a}_out", CENTRE, a, ic.exit_length)):
            edges.append(f'    <edge id="{eid}" from="{src}" to="{dst}" numLanes="{ic.lanes}" priority="{prio}" '
                         f'speed="{cfg.speed_limit:.6f}" width="{ic.lane_width:.6g}" length="{length:.6f}" '
                         'spreadType="right"/>')
    cons = []
    for r in inter.routes:
        speed = box_speed(cfg, float(inter.table[r.index, C_R]))
        cons.append(f'    <connection from="{r.approach}_in" to="{r.exit_road}_out" '
                    f'fromLane="{_sumo_lane(cfg, r.lane)}" toLane="{_sumo_lane(cfg, r.exit_lane)}" '
                    f'speed="{speed:.6f}"/>')
    nod, edg, con = folder / "intersection.nod.xml", folder / "intersection.edg.xml", folder / "intersection.con.xml"
    nod.write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    edg.write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    con.write_text("<connections>\n" + "\n".join(cons) + "\n</connections>\n")
    net = folder / "intersection.net.xml"
    cmd = [sumo_binary("netconvert"), "--node-files", str(nod), "--edge-files", str(edg),
           "--connection-files", str(con), "--output-file", str(net),
           "--no-turnarounds", "true", "--offset.disable-normalization", "true",
           "--junctions.corner-detail", "10", "--tls.default-type", "static", "--precision", "4",
           "--no-warnings", "true", "--xml-validation", "never"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_sumo_env(), timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"netconvert failed ({proc.returncode}): {proc.stderr.strip() or proc.stdout.strip()}")
    _check_edge_ends(cfg, inter, net)
    return net


def _check_edge_ends(cfg: CAVConfig, inter: Intersection, net: Path) -> None:
    """The in edges must end (and the out edges start) at the box edge H [m], as the library's."""
    H = inter.half_size
    root = ET.parse(net).getroot()
    for lane in root.iter("lane"):
        lid = lane.get("id")
        if lid.startswith(":"):
            continue
        pts = [tuple(map(float, p.split(","))) for p in lane.get("shape").split()]
        end = pts[-1] if lid.split("_")[1] == "in" else pts[0]
        a = lid.split("_")[0]
        along = abs(end[0] * _OUTWARD[a][0] + end[1] * _OUTWARD[a][1])
        if abs(along - H) > 0.05 * cfg.intersection.lane_width + 0.01:
            raise ValueError(
                f"intersection.corner_radius: netconvert cuts lane {lid} {along:.3g} m from the centre instead of at "
                f"the box edge H = {H:.3g} m (lanes * lane_width + corner_radius); this geometry is not supported, "
                "use a larger intersection.corner_radius")


def _read_net(net_path: str | Path) -> tuple[dict, dict, dict]:
    """(connections keyed (from, to, fromLane, toLane) -> attributes, internal lane lengths, tlLogics)."""
    root = ET.parse(net_path).getroot()
    conns, lengths = {}, {}
    for lane in root.iter("lane"):
        lengths[lane.get("id")] = float(lane.get("length"))
    for c in root.iter("connection"):
        key = (c.get("from"), c.get("to"), int(c.get("fromLane")), int(c.get("toLane")))
        conns[key] = dict(c.attrib)
    tls = {t.get("id"): t for t in root.iter("tlLogic")}
    return conns, lengths, tls


def _route_key(cfg: CAVConfig, r) -> tuple:
    return (f"{r.approach}_in", f"{r.exit_road}_out", _sumo_lane(cfg, r.lane), _sumo_lane(cfg, r.exit_lane))


def route_connections(cfg: CAVConfig, net_path: str | Path) -> list[dict]:
    """Per library route (in route order), the attributes of its SUMO connection in the built net.

    :raises ValueError: when a route has no connection (a net not built from this cfg).
    """
    conns, _, _ = _read_net(net_path)
    out = []
    for r in Intersection(cfg.intersection).routes:
        key = _route_key(cfg, r)
        if key not in conns:
            raise ValueError(f"net_path: {net_path} has no connection {key} for route {r.index}; "
                             "expected a net built by export_network from the same cfg")
        out.append(conns[key])
    return out


def internal_lengths(cfg: CAVConfig, net_path: str | Path) -> np.ndarray:
    """(R,) length [m] of SUMO's internal lane chain of each library route (compare with C_LBOX)."""
    conns, lengths, _ = _read_net(net_path)
    by_from = {(k[0], k[2]): v for k, v in conns.items() if k[0].startswith(":")}
    out = np.zeros(len(Intersection(cfg.intersection).routes))
    for i, c in enumerate(route_connections(cfg, net_path)):
        via, total = c.get("via"), 0.0
        while via:
            total += lengths[via]
            edge, _, idx = via.rpartition("_")
            via = by_from.get((edge, int(idx)), {}).get("via")
        out[i] = total
    return out


def signal_program(cfg: CAVConfig, net_path: str | Path) -> str:
    """An additional file (XML text) with a static ``tlLogic`` of the library's signal plan.

    Phase i shows green g_i [s] ('G' on the links of the routes of phase i, 'r' elsewhere), then amber
    [s] ('y' on those links), then all-red [s] (zero-length phases left out); offset 0, so the cycle
    starts with phase 0's green at t = 0 as :class:`~cavenv.signal_plan.SignalPlan`.  Durations are
    rounded to SUMO's milliseconds on the cumulative times, so they sum to the cycle to 1 ms.

    :param net_path: a ``traffic_light`` net of :func:`export_network` (its linkIndex per route).
    """
    inter = Intersection(cfg.intersection)
    plan = signal_plan(cfg, inter)
    link = [int(c["linkIndex"]) if "linkIndex" in c else -1 for c in route_connections(cfg, net_path)]
    if min(link) < 0:
        raise ValueError(f"net_path: {net_path} is not a traffic_light net (its connections have no linkIndex)")
    n_links = max(link) + 1
    pieces = []  # (end time [s], state)
    t = 0.0
    for i, routes in enumerate(plan.phases):
        for dur, ch in ((plan.green[i], "G"), (plan.amber, "y"), (plan.all_red, "r")):
            state = ["r"] * n_links
            for r in routes:
                state[link[r]] = ch
            t += float(dur)
            pieces.append((t, "".join(state), float(dur)))
    lines = ["<additional>", f'    <tlLogic id="{CENTRE}" type="static" programID="{PROGRAM_ID}" offset="0">']
    prev = 0
    for end, state, dur in pieces:
        end_ms = int(round(end * 1000.0))
        if dur <= 0.0 or end_ms <= prev:
            continue
        lines.append(f'        <phase duration="{(end_ms - prev) / 1000.0:.3f}" state="{state}"/>')
        prev = end_ms
    lines += ["    </tlLogic>", "</additional>"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- demand
def min_gap(cfg: CAVConfig) -> float:
    """SUMO minGap [m]: the scheduler's closest same-lane centre spacing minus the vehicle length."""
    return same_lane_spacing(cfg) - cfg.vehicle.length


def _check_demand(cfg: CAVConfig, scenario: Scenario) -> None:
    if cfg.demand.mode != "poisson":
        raise ValueError(f"demand.mode: {cfg.demand.mode!r} is not supported; expected 'poisson' (batch vehicles stand "
                         "inside the approach at t = 0, which a SUMO insertion at the map edge cannot reproduce)")
    arr = np.asarray(scenario.arrival, dtype=float)
    if np.any(arr[np.isfinite(arr)] < 0.0):
        raise ValueError("scenario: vehicles that arrived before t = 0 (standing inside the approach) are not "
                         "supported; expected arrivals >= 0 s at the map edge")


def write_routes(cfg: CAVConfig, scenario: Scenario, path: str | Path, *, tau: float = DEFAULT_TAU,
                 step_length: float | None = None) -> Path:
    """Write the SUMO routes file: the vehicle type, one route per library route, one vehicle per demand.

    Vehicle ``i`` is scenario slot i (finite ``arrival``), departing at the arrival [s] rounded to the
    step ``step_length`` [s] (default ``cfg.decision_dt``) from the rear at the start of its in edge on
    its lane at M [m/s]; sorted by depart.

    :param tau: SUMO's Krauss driver reaction time / desired time headway [s] (default 1 s, SUMO's own).
    :raises ValueError: naming ``demand.mode`` for batch demand.
    """
    _check_demand(cfg, scenario)
    if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0.0):
        raise ValueError(f"tau: expected a positive number of seconds, got {tau!r}")
    step = cfg.decision_dt if step_length is None else float(step_length)
    v = cfg.vehicle
    stop_wait = max(cfg.scheduler.stop_time, step)  # SUMO does not stop at all with a zero wait
    inter = Intersection(cfg.intersection)
    lines = ["<routes>",
             f'    <vType id="{VTYPE_ID}" vClass="passenger" carFollowModel="Krauss" length="{v.length:.6g}" '
             f'width="{v.width:.6g}" accel="{v.comfort_accel:.6g}" decel="{v.comfort_accel:.6g}" '
             f'emergencyDecel="{v.max_brake:.6g}" apparentDecel="{v.comfort_accel:.6g}" '
             f'maxSpeed="{cfg.speed_limit:.6f}" speedFactor="1" speedDev="0" sigma="0" tau="{tau:.6g}" '
             f'minGap="{min_gap(cfg):.6g}" lcStrategic="-1" lcSpeedGain="0" lcCooperative="0" lcKeepRight="0" '
             f'jmStopSignWait="{stop_wait:.6g}" jmAllwayStopWait="{stop_wait:.6g}" '
             f'jmStoplineGap="{cfg.schedule_margin:.6g}"/>']
    for r in inter.routes:
        lines.append(f'    <route id="r{r.index}" edges="{r.approach}_in {r.exit_road}_out"/>')
    arr = np.asarray(scenario.arrival, dtype=float)
    slots = [i for i in range(len(arr)) if math.isfinite(arr[i])]
    depart = {i: round(arr[i] / step) * step for i in slots}
    for i in sorted(slots, key=lambda k: (depart[k], k)):
        r = inter.routes[int(scenario.demand_route[i])]
        lines.append(f'    <vehicle id="{i}" type="{VTYPE_ID}" route="r{r.index}" depart="{depart[i]:.6f}" '
                     f'departLane="{_sumo_lane(cfg, r.lane)}" departPos="base" '
                     f'departSpeed="{cfg.speed_limit:.6f}"/>')
    lines.append("</routes>")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------- run
@dataclass(frozen=True)
class SumoRun:
    """One SUMO run on a scenario: per-vehicle arrays over the scenario's slots (NaN where not
    applicable) and per-step arrays.

    ``arrival`` [s] demanded arrival at the map edge, ``depart`` [s] insertion (NaN: never inserted),
    ``exit`` [s] arrival at the end of the out edge (NaN: not arrived), ``finished``, ``time_loss`` [s],
    ``depart_delay`` [s], ``route_length`` [m] driven, ``waiting_count`` (times stopped), ``waiting_time``
    [s], ``route`` the library route (-1: no demand).  Per step: ``t`` [s] (after the step),
    ``halting_on_approaches`` (vehicles slower than 0.1 m/s on the four in edges), ``backlog``
    (vehicles due but not yet inserted) and ``colliding`` (vehicles in a collision SUMO detected in
    the step).  ``t_end`` [s] the end of the run.
    """

    arrival: np.ndarray
    depart: np.ndarray
    exit: np.ndarray
    finished: np.ndarray
    time_loss: np.ndarray
    depart_delay: np.ndarray
    route_length: np.ndarray
    waiting_count: np.ndarray
    waiting_time: np.ndarray
    route: np.ndarray
    t: np.ndarray
    halting_on_approaches: np.ndarray
    backlog: np.ndarray
    colliding: np.ndarray
    t_end: float
    junction: str
    sumo_version: str
    net_path: Path
    warnings: tuple = ()

    @property
    def demanded(self) -> np.ndarray:
        """(n,) bool: slots with a demanded vehicle."""
        return np.isfinite(self.arrival)

    @property
    def control_delay(self) -> np.ndarray:
        """(n,) control delay [s] = depart_delay + time_loss (NaN for slots without demand)."""
        return self.depart_delay + self.time_loss

    @property
    def throughput(self) -> float:
        """Vehicles that left the map per second of the run [veh/s]."""
        return float(self.finished.sum()) / self.t_end if self.t_end > 0 else 0.0


def run_sumo(cfg: CAVConfig, scenario: Scenario, junction: str, *, tau: float = DEFAULT_TAU,
             step_length: float | None = None, workdir: str | Path | None = None) -> SumoRun:
    """Run SUMO on the scenario's demand to ``cfg.horizon`` [s] and read its tripinfo.

    :param junction: ``traffic_light`` (the library's signal plan), ``allway_stop`` or ``priority``.
    :param tau: Krauss reaction time [s] of the vehicle type.
    :param step_length: SUMO step [s]; default ``cfg.decision_dt``.
    :param workdir: folder for the net, routes, program and outputs (kept); None: a temporary folder
        (removed; ``net_path`` of the result then no longer exists).
    :raises ValueError: for an unknown junction or batch demand.
    :raises ImportError: without SUMO (naming the install command).
    :raises RuntimeError: when a libsumo simulation is already running in this process.
    """
    _check_junction(junction)
    _check_demand(cfg, scenario)
    step = cfg.decision_dt if step_length is None else float(step_length)
    if not (math.isfinite(step) and step > 0.0):
        raise ValueError(f"step_length: expected a positive number of seconds, got {step_length!r}")
    libsumo = _libsumo()
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="cavftc-sumo-") as tmp:
            return _run(cfg, scenario, junction, tau, step, Path(tmp), libsumo)
    return _run(cfg, scenario, junction, tau, step, Path(workdir), libsumo)


def _run(cfg, scenario, junction, tau, step, folder, libsumo) -> SumoRun:
    folder.mkdir(parents=True, exist_ok=True)
    net = export_network(cfg, folder, junction)
    rou = write_routes(cfg, scenario, folder / "demand.rou.xml", tau=tau, step_length=step)
    trip, log = folder / "tripinfo.xml", folder / "sumo.log"
    args = ["sumo", "--net-file", str(net), "--route-files", str(rou), "--begin", "0",
            "--end", f"{cfg.horizon:.6f}", "--step-length", f"{step:.6f}", "--seed", str(SEED),
            "--time-to-teleport", "-1", "--tripinfo-output", str(trip),
            "--tripinfo-output.write-unfinished", "true", "--no-step-log", "true", "--duration-log.disable", "true",
            "--error-log", str(log), "--xml-validation", "never"]
    if junction == "traffic_light":
        add = folder / "signal.add.xml"
        add.write_text(signal_program(cfg, net))
        args += ["--additional-files", str(add)]
    n_steps = int(math.ceil(cfg.horizon / step - 1e-9))
    t = np.zeros(n_steps)
    halting = np.zeros(n_steps, dtype=np.int64)
    backlog = np.zeros(n_steps, dtype=np.int64)
    colliding = np.zeros(n_steps, dtype=np.int64)
    in_edges = [f"{a}_in" for a in APPROACHES]
    try:
        loaded = libsumo.simulation.isLoaded()
    except AttributeError:  # an old libsumo
        loaded = False
    if loaded:
        raise RuntimeError("a libsumo simulation is already running in this process (libsumo runs one at a time)")
    libsumo.start(args)
    try:
        version = libsumo.getVersion()[1]
        if junction == "traffic_light":
            libsumo.trafficlight.setProgram(CENTRE, PROGRAM_ID)
        halt = libsumo.edge.getLastStepHaltingNumber
        pending = libsumo.simulation.getPendingVehicles
        k = 0
        while k < n_steps:
            libsumo.simulationStep()
            t[k] = libsumo.simulation.getTime()
            halting[k] = sum(halt(e) for e in in_edges)
            backlog[k] = len(pending())
            colliding[k] = libsumo.simulation.getCollidingVehiclesNumber()
            k += 1
        t_end = float(libsumo.simulation.getTime())
    finally:
        libsumo.close()
    messages = tuple(line for line in log.read_text().splitlines() if line.strip()) if log.exists() else ()
    return _read_tripinfo(scenario, trip, t, halting, backlog, colliding, t_end, junction, version, net, messages)


def _read_tripinfo(scenario, trip, t, halting, backlog, colliding, t_end, junction, version, net,
                   messages) -> SumoRun:
    arr = np.asarray(scenario.arrival, dtype=float).copy()
    n = len(arr)
    demanded = np.isfinite(arr)
    nan = np.full(n, np.nan)
    depart, exit_, time_loss, depart_delay, length, wcount, wtime = (nan.copy() for _ in range(7))
    finished = np.zeros(n, dtype=bool)
    seen = np.zeros(n, dtype=np.int64)
    for info in ET.parse(trip).getroot().iter("tripinfo"):
        i = int(info.get("id"))
        seen[i] += 1
        dep = float(info.get("depart"))
        if dep < 0.0:  # listed but never inserted
            continue
        depart[i] = dep
        depart_delay[i] = float(info.get("departDelay"))
        time_loss[i] = float(info.get("timeLoss"))
        length[i] = float(info.get("routeLength"))
        wcount[i] = float(info.get("waitingCount"))
        wtime[i] = float(info.get("waitingTime"))
        a = float(info.get("arrival"))
        finished[i] = a >= 0.0 and not info.get("vaporized")
        if finished[i]:
            exit_[i] = a
    if np.any(seen > 1):
        raise RuntimeError(f"tripinfo: vehicles {np.flatnonzero(seen > 1).tolist()} are listed more than once")
    never = demanded & np.isnan(depart)
    depart_delay[never] = t_end - arr[never]
    time_loss[never] = 0.0
    wcount[never] = 0.0
    wtime[never] = 0.0
    route = np.where(demanded, np.asarray(scenario.demand_route), -1).astype(np.int64)
    return SumoRun(arrival=arr, depart=depart, exit=exit_, finished=finished, time_loss=time_loss,
                   depart_delay=depart_delay, route_length=length, waiting_count=wcount, waiting_time=wtime,
                   route=route, t=t, halting_on_approaches=halting, backlog=backlog, colliding=colliding,
                   t_end=t_end, junction=junction,
                   sumo_version=version, net_path=net, warnings=messages)


def sumo_traffic_metrics(run: SumoRun, cfg: CAVConfig) -> dict:
    """The traffic columns of :func:`cavenv.metrics.traffic_metrics` from a SUMO run, by the same
    definitions (:func:`cavenv.metrics.period_summary`): control delay = ``departDelay + timeLoss``
    (so far, for a vehicle still on the map or waiting to be inserted at the end), insertion wait =
    ``departDelay``, throughput = vehicles that left the map in the analysis period [``cfg.warmup``,
    ``t_end``], ``backlog_veh`` and ``queue_veh`` the means over its steps of the vehicles pending
    insertion and of those plus the vehicles halting on the in edges; ``stops_per_veh`` SUMO's
    ``waitingCount`` (a halt below 0.1 m/s, no hysteresis) and ``stopped_s_per_veh`` its
    ``waitingTime``, over the inserted vehicles; ``collisions`` the vehicles SUMO saw collide."""
    rows = run.t > cfg.warmup
    backlog = float(run.backlog[rows].mean()) if rows.any() else float("nan")
    queue = backlog + float(run.halting_on_approaches[rows].mean()) if rows.any() else float("nan")
    inserted = run.demanded & np.isfinite(run.depart)
    out = {"vehicles": int(run.demanded.sum()), "entered": int(inserted.sum()), "completed": int(run.finished.sum()),
           "exited": int(run.finished.sum()), "collisions": int(run.colliding.sum()),
           "unfinished": int(np.sum(inserted & ~run.finished)), "never_entered": int(np.sum(run.demanded & ~inserted))}
    out.update(period_summary(run.arrival, run.control_delay, run.depart_delay, run.finished, run.exit,
                              np.zeros(run.arrival.shape, dtype=bool), cfg.warmup, run.t_end, backlog, queue))
    out["stops_per_veh"] = float(run.waiting_count[inserted].mean()) if inserted.any() else float("nan")
    out["stopped_s_per_veh"] = float(run.waiting_time[inserted].mean()) if inserted.any() else float("nan")
    out["duration_s"] = run.t_end
    return out


__all__ = ["DEFAULT_TAU", "JUNCTIONS", "JUNCTION_OF_SCHEDULER", "SumoRun", "export_network", "internal_lengths",
           "min_gap", "require_sumo", "route_connections", "run_sumo", "signal_program", "sumo_binary",
           "sumo_traffic_metrics", "write_routes"]
