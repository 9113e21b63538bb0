"""``cavftc bench``: how fast the simulator is, next to plain numpy, highway-env and SUMO.

One call of :func:`run_bench` measures, each for a fixed wall time after a warm-up
(``time.perf_counter``; about 3 s per figure, 0.5 s with ``quick``):

1. ``cavftc_v0.parallel_env`` env steps/s: 10 vehicles, ``decision_dt = dt = 0.01`` s, zero
   actions, a new seed at every episode end (the first reset, which compiles, is excluded;
   the later ones are included).
2. Single-scenario ``rollout(seed=s)`` physics steps/s (default config: 10 physics steps per
   controller call; each rollout draws its scenario), the same with pre-built scenarios, and
   the bare kernel: one ``advance`` call of 10,000 physics steps on a batch of one.
3. Batched vehicle-steps/s: 1024 scenarios x 10 vehicles (128 with ``quick``), ``advance``
   with ``n_sub = 100`` over the first 2000 physics steps, again and again; vehicle-steps
   count every vehicle slot, on the road or not.
4. The plain numpy limit for the same batch: one (1024, 40) @ (40, 40) matmul plus all
   pairwise distances of the 10 vehicles per step, and the ratio batched / numpy; and the cost
   of the plant's physical limits (:mod:`cavenv.vehicle_limits`): the same batched kernel with
   and without them, in alternation, as a ratio (target >= 0.9).
5. highway-env ``intersection-multi-agent-v1`` env steps/s with random actions (``external``), and
   the highway-env bridge (:mod:`cavenv.highway_bridge`): episodes of the paper's example
   (``configs/reproduce.yaml``, nominal, its scenario) on highway-env's vehicles, physics steps/s and
   vehicle-steps/s, the latter as a ratio to highway-env's own env's vehicle-steps/s (its physics
   steps/s times its mean vehicles on the road) in the same run.
6. SUMO through libsumo: 10 vehicles on a generated ring of 4 roads and 4 junctions at step
   length 0.01 s, raw ``simulationStep`` and with ``vehicle.setSpeed`` for every vehicle at
   every step (``external``).
7. The reproduce computation: the paper's example (``cavftc reproduce``) with the nominal
   controller and with the collaborative FTC, 10,000 physics steps each, without imports and
   plotting (best of 3 after a warm-up run).
8. The FTC's cost near capacity: the wall time of a whole episode with the collaborative FTC over the
   same episode with the nominal controller, on the near-capacity case of the physical-limits issue
   (``configs/paper.yaml`` over 300 s, Poisson demand of 0.3 veh/s per approach, up to 256 vehicles,
   a -1 m/s^2 bias on vehicle 20 at 19.36 s, seed 0), the two alternating, the median ratio of 2
   rounds (1 with ``quick``, on the same case: a shorter episode is mostly the FTC at work). Target
   <= 3: the FTC's cost per decision grows with the vehicles whose plans can meet the faulty one's,
   not with the road.
9. Sweep scaling: one sweep of N identical-cost cells (:mod:`cavftc.eval.sweep_engine`: the
   collaborative FTC on the reproduction scenario, the same traffic and the ideal channel, so
   only the cell key differs; N = 24 over 100 s, 6 over 20 s with ``quick``) run with 1 local
   worker (in this process, warmed up) and with 2 (the spawn pool), each into its own folder.
   The figure is the **steady-state speed-up**, the ratio of the cell throughputs once every
   worker has delivered its first cell (from the cell files' times: (N - w) cells between the
   w-th and the last completion); the end-to-end speed-up, worker start-up included, is in the
   note and the JSON.

A failure of an external system (not installed, cannot start, crashes) is recorded as its
message in the table and the JSON; it never stops the bench.  The result is printed as a
Markdown table and written, with the machine's description, to a JSON file (atomically).
"""

from __future__ import annotations

import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cavenv.atomic_io import write_json
from cavftc.presets import preset_path

SECONDS_FULL, SECONDS_QUICK = 3.0, 0.5
WARMUP_FULL, WARMUP_QUICK = 0.5, 0.1
BATCH_FULL, BATCH_QUICK = 1024, 128
NUMPY_BATCH = 1024
BATCH_NSUB = 100
BATCH_STEPS = 2000
KERNEL_STEPS = 10_000
ENV_TARGET = 21_000.0  # issue 20: the env view back to its speed before the episode layer
ENV_OVER_NULL_TARGET = 0.15  # the env view against a PettingZoo env that does nothing, in the same run
SUMO_RAW_REFERENCE = 100_000.0
BATCHED_TARGET = 20e6
RATIO_TARGET = 0.5
HIGHWAY_ENV_ID = "intersection-multi-agent-v1"
SUMO_STEP_LENGTH = 0.01
SUMO_VEHICLES = 10
SUMO_RING = ("A0B0", "B0B1", "B1A1", "A1A0")  # counter-clockwise round the 2x2 grid
SUMO_LAPS = 400  # ~320 km of route: far more than a full bench drives

# keys of the results, in table order
KEY_ENV = "cavftc_env_steps_per_s"
KEY_NULL_ENV = "null_pettingzoo_env_steps_per_s"
KEY_ENV_OVER_NULL = "cavftc_env_over_null_env"
KEY_ROLLOUT = "cavftc_rollout_physics_steps_per_s"
KEY_ROLLOUT_PREBUILT = "cavftc_rollout_prebuilt_physics_steps_per_s"
KEY_KERNEL = "cavftc_kernel_single_physics_steps_per_s"
KEY_BATCHED = "cavftc_batched_vehicle_steps_per_s"
KEY_BATCHED_UNCERTAIN = "cavftc_batched_uncertain_vehicle_steps_per_s"
KEY_LIMITS = "limited_over_linear_kernel"
LIMITS_TARGET = 0.9  # the plant's physical limits cost at most 10 % of the kernel's speed
LIMITS_ROUNDS = 3
KEY_NUMPY = "numpy_limit_vehicle_steps_per_s"
KEY_RATIO = "batched_over_numpy"
KEY_HIGHWAY = "highway_env_steps_per_s"
KEY_HIGHWAY_BRIDGE = "highway_bridge_physics_steps_per_s"
KEY_SUMO_RAW = "sumo_raw_steps_per_s"
KEY_SUMO_SET = "sumo_setspeed_steps_per_s"
KEY_REPRODUCE = "reproduce_seconds"
KEY_VECTOR = "cavftc_vector_env_agent_steps_per_s"
KEY_VECTOR_FRESH = "cavftc_vector_env_fresh_agent_steps_per_s"
VECTOR_BATCH = 1024
VECTOR_POOL = 1024
VECTOR_TARGET = 1.2e6  # issue 20
REPRODUCE_TARGET = 2.0
KEY_FTC_COST = "ftc_over_nominal_wall_time_near_capacity"
FTC_COST_TARGET = 3.0
FTC_COST_ROUNDS_FULL, FTC_COST_ROUNDS_QUICK = 2, 1
FTC_COST_HORIZON = 300.0  # [s]
KEY_SCALING = "sweep_speedup_2_over_1_workers"
KEY_PPO = "ppo_training_samples_per_s"
KEY_PPO_ENV_SHARE = "ppo_env_share_of_wall_time"
PPO_ENV_SHARE_TARGET = 0.10
PPO_PRESET = preset_path("train/default.yaml")
PPO_SECONDS_FULL, PPO_SECONDS_QUICK = 10.0, 1.0  # [s] of whole rollouts + updates timed, after one
SCALING_CELLS_FULL, SCALING_CELLS_QUICK = 24, 6
SCALING_HORIZON_FULL, SCALING_HORIZON_QUICK = 100.0, 20.0  # [s]
SCALING_TARGET = 1.8
INTERNAL_KEYS = (KEY_ENV, KEY_NULL_ENV, KEY_ENV_OVER_NULL, KEY_ROLLOUT, KEY_ROLLOUT_PREBUILT, KEY_KERNEL, KEY_BATCHED,
                 KEY_BATCHED_UNCERTAIN, KEY_NUMPY, KEY_RATIO, KEY_LIMITS, KEY_VECTOR, KEY_VECTOR_FRESH, KEY_REPRODUCE,
                 KEY_FTC_COST, KEY_SCALING, KEY_PPO, KEY_PPO_ENV_SHARE)
EXTERNAL_KEYS = (KEY_HIGHWAY, KEY_HIGHWAY_BRIDGE, KEY_SUMO_RAW, KEY_SUMO_SET)
# the sections of a run, in order ("build" makes the batch of scenarios the batched figures share)
SECTIONS = ("env", "rollout", "kernel", "build", "numpy", "batched", "limits", "uncertain", "vector", "ppo",
            "reproduce", "ftc-cost", "scaling")
EXTERNAL_SECTIONS = ("highway-env", "highway-bridge", "sumo")
# what a section needs measured or built before it
NEEDS = {"numpy": ("build",), "batched": ("build", "numpy"), "limits": ("build",), "uncertain": ("build",),
         "highway-bridge": ("highway-env",)}


# ---------------------------------------------------------------------- helpers
def _measure(step: Callable[[], int], seconds: float, warmup: float,
             on_start: Callable[[], None] | None = None) -> tuple[int, float, dict]:
    """Call ``step`` (it returns the units it did) for ``warmup`` s, then for ``seconds`` s.

    :returns: (units done, elapsed wall seconds, load) of the timed part, at least one call
        each; load holds this process's CPU seconds and the CPUs other processes kept busy.
    """
    t0 = time.perf_counter()
    step()
    while time.perf_counter() - t0 < warmup:
        step()
    if on_start is not None:
        on_start()
    units = 0
    c0, s0 = time.process_time(), _system_busy_seconds()
    t0 = time.perf_counter()
    while True:
        units += step()
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            break
    return units, elapsed, _load(time.process_time() - c0, s0, elapsed)


def _load(cpu: float, busy0: float | None, elapsed: float) -> dict:
    """The load of a timed part that ends now: ``cpu``, this process's CPU seconds in it, and the CPUs other
    processes kept busy meanwhile (``busy0``: `_system_busy_seconds` at its start; None where unknown)."""
    busy1 = _system_busy_seconds()
    others = None if busy0 is None or busy1 is None else max(0.0, (busy1 - busy0 - cpu) / elapsed)
    return {"cpu_seconds": cpu, "other_processes_cpus": others}


def _system_busy_seconds() -> float | None:
    """CPU seconds all processes have used since boot (Linux /proc/stat), or None."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        if fields[0] != "cpu":
            return None
        ticks = [int(x) for x in fields[1:8]]  # user nice system idle iowait irq softirq
        return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def _busy(load: dict, elapsed: float, threads: int = 1) -> str:
    """A warning for the note when other processes competed or this one got too little CPU."""
    warn = []
    others = load.get("other_processes_cpus")
    if others is not None and others > 0.2:
        warn.append(f"other processes kept {others:.1f} CPUs busy")
    share = load["cpu_seconds"] / max(elapsed, 1e-12)
    if share < 0.85 * threads:
        warn.append(f"this process got {share:.2f} of {threads} CPU(s)")
    return f"; MACHINE BUSY: {', '.join(warn)}" if warn else ""


def _row(system: str, value: float | None, unit: str, target: str = "—", note: str = "",
         status: str = "ok", load: dict | None = None, threads: int = 1, **details) -> dict:
    if load is not None:
        details.update(load)
        note += _busy(load, details["seconds"], threads)
    return {"system": system, "value": None if value is None else float(value), "unit": unit, "target": target,
            "target_met": None, "note": note, "status": status, "details": details}


def _failed(system: str, unit: str, status: str, message: str) -> dict:
    return _row(system, None, unit, status=status, note=message)


def _error_text(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".strip()
    if isinstance(exc, subprocess.CalledProcessError) and exc.stderr:
        text += " | " + " ".join(str(exc.stderr).split())[-300:]
    return text


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _fmt(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    if abs(value) >= 1e6:
        return f"{value / 1e6:.1f} M"
    if abs(value) >= 100:
        return f"{value:,.0f}"
    return f"{value:.3g}"


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _machine() -> dict:
    import numba

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu_count": os.cpu_count(), "cpus_usable": usable, "cpu_model": _cpu_model(),
            "python": platform.python_version(), "python_implementation": platform.python_implementation(),
            "numpy": np.__version__, "numba": numba.__version__, "numba_threads": numba.get_num_threads(),
            "blas": _blas(), "platform": platform.platform(), "machine": platform.machine(),
            "loadavg_start": _loadavg()}


def _blas() -> str | None:
    """numpy's BLAS (name and version), which runs the numpy-limit matmul."""
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{blas.get('name')} {blas.get('version')}".strip()
    except Exception:  # older numpy or an unusual build: not worth failing for
        return None


# ---------------------------------------------------------------------- 1. env
def _bench_env(seconds: float, warmup: float) -> dict:
    from cavenv.cavftc_v0 import parallel_env

    env = parallel_env(decision_dt=0.01)
    t0 = time.perf_counter()
    env.reset(seed=0)
    first_reset = time.perf_counter() - t0
    n_vehicles = env.config.max_vehicles
    seed, resets, reset_time = 0, 0, 0.0

    def step() -> int:
        nonlocal seed, resets, reset_time
        env.step({a: (0.0, 0.0) for a in env.agents})
        if not env.agents:
            seed += 1
            t = time.perf_counter()
            env.reset(seed=seed)
            reset_time += time.perf_counter() - t
            resets += 1
        return 1

    def start() -> None:
        nonlocal resets, reset_time
        resets, reset_time = 0, 0.0

    steps, elapsed, load = _measure(step, seconds, warmup, start)
    env.close()
    value = steps / elapsed
    without = steps / max(elapsed - reset_time, 1e-12)
    note = (f"N = {n_vehicles}, decision_dt = dt = 0.01 s, zero actions; {resets} resets with new seeds "
            f"included ({1e3 * reset_time / max(resets, 1):.0f} ms each, "
            f"{100 * reset_time / elapsed:.0f} % of the time; {_fmt(without)} steps/s without)")
    return _row("cavftc_v0 parallel_env", value, "env steps/s", f">= {ENV_TARGET:,.0f}", note,
                steps=steps, seconds=elapsed, resets=resets, reset_seconds=reset_time,
                steps_per_s_without_resets=without, first_reset_seconds=first_reset, n_vehicles=n_vehicles,
                obs_dim=int(env.observation_space(env.possible_agents[0]).shape[0]), load=load)


def _bench_null_env(seconds: float, warmup: float, n_agents: int, obs_dim: int) -> dict:
    """A PettingZoo parallel env that does nothing, with the agents and spaces of ``cavftc_v0``: the cost
    of the dict protocol alone (the reference the env view is measured against, in the same run)."""
    import gymnasium
    from pettingzoo import ParallelEnv

    class NullEnv(ParallelEnv):
        metadata = {"name": "null_v0"}

        def __init__(self) -> None:
            self.possible_agents = [f"cav_{i}" for i in range(n_agents)]
            self.obs = np.zeros(obs_dim, np.float32)
            self.k = 0

        def observation_space(self, agent):
            return gymnasium.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)

        def action_space(self, agent):
            return gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, seed=None, options=None):
            self.agents, self.k = list(self.possible_agents), 0
            return {a: self.obs for a in self.agents}, {a: {} for a in self.agents}

        def step(self, actions):
            self.k += 1
            over = self.k >= 1000
            out = ({a: self.obs for a in self.agents}, dict.fromkeys(self.agents, 0.0),
                   dict.fromkeys(self.agents, False), dict.fromkeys(self.agents, over), {a: {} for a in self.agents})
            if over:
                self.agents = []
            return out

    env = NullEnv()
    env.reset(seed=0)

    def step() -> int:
        env.step({a: (0.0, 0.0) for a in env.agents})
        if not env.agents:
            env.reset()
        return 1

    steps, elapsed, load = _measure(step, seconds, warmup)
    return _row(f"null PettingZoo parallel env ({n_agents} agents)", steps / elapsed, "env steps/s", "— (reference)",
                "does nothing: the agents and spaces of cavftc_v0, dicts of constant observations, zero rewards, "
                "empty infos, episodes of 1,000 steps; what the PettingZoo dict protocol alone costs",
                steps=steps, seconds=elapsed, load=load)


# ---------------------------------------------------------------------- 2. rollout and kernel
def _bench_rollout(seconds: float, warmup: float) -> tuple[dict, dict]:
    from cavenv.config import CAVConfig
    from cavenv.geometry import Intersection
    from cavenv.rollout import rollout
    from cavenv.schedule import build_scenario

    cfg = CAVConfig()
    seed = 0
    calls = 0

    def step() -> int:
        nonlocal seed, calls
        traj = rollout(seed=seed)
        seed += 1
        calls += 1
        return len(traj.t)

    def start() -> None:
        nonlocal calls
        calls = 0

    steps, elapsed, load = _measure(step, seconds, warmup, start)
    target = f">= SUMO raw stepping (~{SUMO_RAW_REFERENCE:,.0f})"
    note = (f"rollout(seed=s) repeated, {calls} episodes of {steps / max(calls, 1):,.0f} physics steps on "
            f"average (dt = {cfg.dt} s, {cfg.substeps} physics steps per controller call, everything "
            "recorded); each call draws and schedules its scenario")
    full = _row("cavftc rollout, batch of one", steps / elapsed, "physics steps/s", target, note,
                steps=steps, seconds=elapsed, episodes=calls, substeps=cfg.substeps, load=load)

    inter = Intersection(cfg.intersection)
    n_pre = 8
    scenarios = [build_scenario(cfg, inter, np.random.default_rng(s)) for s in range(n_pre)]
    k = 0

    def step_pre() -> int:
        nonlocal k
        traj = rollout(seed=k % n_pre, scenario=scenarios[k % n_pre])
        k += 1
        return len(traj.t)

    steps, elapsed, load = _measure(step_pre, seconds, warmup)
    note = f"as above with {n_pre} scenarios built beforehand (scheduling excluded)"
    pre = _row("cavftc rollout, pre-built scenario", steps / elapsed, "physics steps/s", target, note,
               steps=steps, seconds=elapsed, scenarios=n_pre, load=load)
    return full, pre


def _bench_kernel_single(seconds: float, warmup: float) -> dict:
    from cavenv.config import CAVConfig
    from cavenv.schedule import build_scenario
    from cavenv.simulator import DRIVING, BatchScenario, SimParams, SimState, advance

    cfg = CAVConfig()
    params = SimParams.from_config(cfg)
    sc = build_scenario(cfg, params.inter, np.random.default_rng(0))
    batch = BatchScenario.stack([sc])
    state0 = SimState.initial(params, batch)
    dr = np.zeros((1, cfg.max_vehicles, 2))
    n_sub = min(KERNEL_STEPS, cfg.n_steps)

    def step() -> int:
        advance(params, batch, state0, dr, n_sub)
        return n_sub

    steps, elapsed, load = _measure(step, seconds, warmup)
    _, _, rec = advance(params, batch, state0, dr, n_sub, record=True)
    driving = rec.status[:, 0] == DRIVING
    share = float(driving[:, sc.present].mean()) if sc.present.any() else 0.0
    busy = np.flatnonzero(driving.any(axis=1))
    last = int(busy[-1]) + 1 if busy.size else 0
    busy_rate = None
    if last > 0:  # the same over the steps with vehicles on the road only (a shorter look)

        def step_busy() -> int:
            advance(params, batch, state0, dr, last)
            return last

        n_busy, t_busy, _ = _measure(step_busy, seconds / 3, warmup / 3)
        busy_rate = n_busy / t_busy
    note = (f"one advance() call of {n_sub:,} steps, batch of one (seed 0, {sc.n_present} vehicles); vehicles "
            f"drive in only {100 * share:.0f} % of the vehicle-steps (the last leaves at step {last:,}), the "
            f"rest are cheap idle steps; {_fmt(busy_rate)} steps/s over steps 0-{last:,} alone")
    return _row("cavftc kernel, batch of one", steps / elapsed, "physics steps/s",
                f">= SUMO raw stepping (~{SUMO_RAW_REFERENCE:,.0f})", note, steps=steps, seconds=elapsed,
                n_sub=n_sub, driving_share=share, last_driving_step=last, steps_per_s_while_driving=busy_rate,
                load=load)


# ---------------------------------------------------------------------- 3. batched, 4. numpy limit
# Sec. VII switched on: a lossy, delayed 10 Hz channel, process and sensor noise, the Kalman
# filter and air drag
UNCERTAIN = {"channel": {"drop_model": "gilbert_elliott", "drop_rate": 0.1, "delay": 0.05, "delay_jitter": 0.05,
                         "beacon_period": 0.1},
             "noise": {"process_accel": 0.02, "position": 0.01, "speed": 0.01},
             "diagnosis": {"estimator": "kalman", "threshold": 0.2}, "vehicle": {"air_drag": True}}


def _build_batch(n: int):
    from cavenv.config import CAVConfig
    from cavenv.schedule import build_scenario
    from cavenv.simulator import BatchScenario, SimParams

    cfg = CAVConfig()
    params = SimParams.from_config(cfg)
    t0 = time.perf_counter()
    scenarios = [build_scenario(cfg, params.inter, np.random.default_rng(s)) for s in range(n)]
    return params, BatchScenario.stack(scenarios), time.perf_counter() - t0


def _bench_batched(params, batch, build_seconds: float, seconds: float, warmup: float,
                   system: str = "cavftc batched kernel", target: str | None = None) -> dict:
    from cavenv.simulator import DRIVING, SimState, advance

    B, N = batch.present.shape
    state0 = SimState.initial(params, batch)
    dr = np.zeros((B, N, 2))
    state = state0
    driving = 0

    def step() -> int:
        nonlocal state, driving
        driving += int(np.count_nonzero(state.status == DRIVING)) * BATCH_NSUB
        state, _, _ = advance(params, batch, state, dr, BATCH_NSUB)
        if state.k >= BATCH_STEPS:
            state = state0
        return B * N * BATCH_NSUB

    def start() -> None:
        nonlocal driving
        driving = 0

    vsteps, elapsed, load = _measure(step, seconds, warmup, start)
    share = driving / max(vsteps, 1)
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:
        layer = None
    note = (f"{B} scenarios x {N} vehicle slots, advance(n_sub={BATCH_NSUB}) over physics steps "
            f"0-{BATCH_STEPS} again and again; vehicle-steps count all slots ({100 * share:.0f} % driving); "
            f"{numba.get_num_threads()} numba threads ({layer}); building the scenarios took {build_seconds:.1f} s")
    if target is None:
        target = f">= {BATCHED_TARGET / 1e6:.0f} M and >= {100 * RATIO_TARGET:.0f} % of numpy"
    return _row(system, vsteps / elapsed, "vehicle-steps/s", target, note,
                vehicle_steps=vsteps, physics_steps=vsteps // (B * N), seconds=elapsed, batch=B, vehicles=N,
                n_sub=BATCH_NSUB, driving_share=share, build_seconds=build_seconds, threading_layer=layer,
                numba_threads=numba.get_num_threads(), load=load, threads=numba.get_num_threads())


def _bench_limits(params, batch, build_seconds: float, seconds: float, warmup: float) -> dict:
    """The batched kernel with the plant's limits (the default) over the same without
    (``vehicle.limits: false``, the linear plant of (2)-(5)), measured in alternation,
    LIMITS_ROUNDS times each, and the ratio of the medians (one run: the machine's drift cancels)."""
    linear = type(params).from_config(params.cfg.replace(vehicle={"limits": False}))
    rates: dict[str, list[float]] = {"limited": [], "linear": []}
    for _ in range(LIMITS_ROUNDS):
        for name, p in (("limited", params), ("linear", linear)):
            row = _bench_batched(p, batch, build_seconds, seconds / LIMITS_ROUNDS, warmup)
            rates[name].append(row["value"])
    lim, lin = (float(np.median(rates[k])) for k in ("limited", "linear"))
    note = (f"batched kernel ({batch.present.shape[0]} scenarios), median of {LIMITS_ROUNDS} alternating rounds: "
            f"{_fmt(lim)} vehicle-steps/s with the limits, {_fmt(lin)} without")
    return _row("kernel with physical limits / without", lim / lin, "ratio", f">= {LIMITS_TARGET:g}", note,
                limited=rates["limited"], linear=rates["linear"])


def _bench_vector(n_envs: int, pool: int | None, seconds: float, warmup: float) -> dict:
    """``cavftc_v0.batched_env`` at decision_dt = 0.1 s, N = 10, zero actions, auto-resets included."""
    from cavenv.vector_env import CAVFTCVectorEnv

    t0 = time.perf_counter()
    venv = CAVFTCVectorEnv(n_envs, seed=0, scenario_pool=pool)
    _, info = venv.reset()
    first_reset = time.perf_counter() - t0
    N = venv.n_agents
    zero = np.zeros((n_envs, N, 2), np.float32)
    agent_steps = resets = 0

    def step() -> int:
        nonlocal info, agent_steps, resets
        agent_steps += int(np.count_nonzero(info["alive"]))
        _, _, _, _, info = venv.step(zero)
        resets += int(np.count_nonzero(info["reset"]))
        return n_envs * N

    def start() -> None:
        nonlocal agent_steps, resets
        agent_steps = resets = 0

    import numba

    slot_steps, elapsed, load = _measure(step, seconds, warmup, start)
    how = (f"a pool of {pool} scenarios built once (the first reset, {first_reset:.1f} s), each reset takes one "
           "with a fresh noise key" if pool else "a new scenario built (FCFS reservation) at every reset")
    note = (f"{n_envs} scenarios x {N} slots, decision_dt = {venv.config.decision_dt:g} s "
            f"({venv.config.substeps} physics steps), zero actions, observations of all slots built, auto-reset: "
            f"{how}; {resets} resets; agent-steps count driving vehicles ({100 * agent_steps / max(slot_steps, 1):.0f} "
            f"% of the {slot_steps / elapsed / 1e6:.2f} M slot-steps/s); {numba.get_num_threads()} numba threads")
    target = f">= {VECTOR_TARGET / 1e6:g} M" if pool else "—"
    system = "cavftc_v0.batched_env" + (" (scenario pool)" if pool else " (fresh scenarios)")
    return _row(system, agent_steps / elapsed, "agent-steps/s", target, note, agent_steps=agent_steps,
                slot_steps=slot_steps, seconds=elapsed, batch=n_envs, vehicles=N, resets=resets, pool=pool,
                load=load, threads=numba.get_num_threads())


def _bench_ppo(seconds: float) -> tuple[dict, dict]:
    """PPO training throughput with the train preset ``configs/train/default.yaml`` (its batch of
    scenarios, rollout length and updates; torch and numba on one thread each, as ``cavftc train``):
    samples learnt per second over whole rollouts + updates (at least ``seconds`` s, after one of
    warm-up), and the share of that wall time spent stepping the environment (the vector env and
    the SB3 adapter)."""
    system, unit = "PPO training (SB3, configs/train/default.yaml)", "samples/s"
    share_system = "PPO training: environment share of wall time"
    try:
        from cavftc.training.ppo_trainer import build_model, single_threaded
        from cavftc.training.train_config import TrainConfig
    except ImportError as exc:
        return (_failed(system, unit, "skipped", f"needs the 'rl' extra: {exc}"),
                _failed(share_system, "share", "skipped", f"needs the 'rl' extra: {exc}"))
    cfg = TrainConfig.from_yaml(PPO_PRESET)
    single_threaded()
    model, vec = build_model(cfg)
    per_rollout = vec.num_envs * cfg.ppo.n_steps
    env0 = 0.0

    def step() -> int:
        model.learn(per_rollout, reset_num_timesteps=False, progress_bar=False)
        return per_rollout

    def start() -> None:
        nonlocal env0
        env0 = vec.env_seconds

    samples, elapsed, load = _measure(step, seconds, 0.0, start)
    share = (vec.env_seconds - env0) / elapsed
    note = (f"{samples // per_rollout} rollouts of {cfg.num_envs} scenarios x {vec.N} slots x {cfg.ppo.n_steps} "
            f"steps + {cfg.ppo.n_epochs} epochs of minibatches of {cfg.ppo.batch_size}, hidden "
            f"{list(cfg.ppo.hidden)}, one thread; {100 * vec.padded_share:.0f} % padding samples; environment "
            f"{100 * share:.0f} % of the wall time")
    row = _row(system, samples / elapsed, unit, "—", note, samples=samples, seconds=elapsed, env_share=share,
               load=load)
    share_row = _row(share_system, share, "share", f"<= {PPO_ENV_SHARE_TARGET:g}",
                     "time in CAVFTCVectorEnv.step + SlotVecEnv over the wall time of rollouts and updates",
                     seconds=elapsed, load=load)
    return row, share_row


def _bench_numpy(Phi: np.ndarray, n_vehicles: int, seconds: float, warmup: float) -> dict:
    B, N = NUMPY_BATCH, n_vehicles
    Ad = np.kron(np.eye(N), Phi)  # (4N, 4N): the vehicles' ZOH matrix, block-diagonal
    AdT = np.ascontiguousarray(Ad.T)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(B, 4 * N))
    u = rng.normal(scale=0.01, size=(B, 4 * N))
    Y = np.empty_like(X)
    dx, dy, dist = np.empty((B, N, N)), np.empty((B, N, N)), np.empty((B, N, N))

    def step() -> int:
        nonlocal X, Y
        np.matmul(X, AdT, out=Y)
        Y += u
        X, Y = Y, X
        px, py = X[:, 0::4], X[:, 1::4]
        np.subtract(px[:, :, None], px[:, None, :], out=dx)
        np.subtract(py[:, :, None], py[:, None, :], out=dy)
        np.multiply(dx, dx, out=dist)
        np.multiply(dy, dy, out=dy)
        np.add(dist, dy, out=dist)
        np.sqrt(dist, out=dist)
        return B * N

    vsteps, elapsed, load = _measure(step, seconds, warmup)
    ok = bool(np.isfinite(X).all() and np.isfinite(dist).all())
    note = (f"{B} x ({4 * N},) float64 states: X @ Ad.T + u with a fixed {4 * N}x{4 * N} matrix, then all pairwise "
            f"distances of the {N} positions (broadcast diff, sqrt), preallocated buffers; no logic, "
            f"no collision test{'' if ok else '; WARNING: non-finite values'}")
    return _row("plain numpy limit", vsteps / elapsed, "vehicle-steps/s", "— (reference)", note,
                vehicle_steps=vsteps, physics_steps=vsteps // (B * N), seconds=elapsed, batch=B, vehicles=N,
                finite=ok, load=load)


# ---------------------------------------------------------------------- 5. highway-env
def _bench_highway(seconds: float, warmup: float) -> dict:
    system, unit = f"highway-env {HIGHWAY_ENV_ID}", "env steps/s"
    try:
        import gymnasium
        import highway_env  # noqa: F401  (registers the env ids)
    except ImportError as exc:
        return _failed(system, unit, "not installed", f"not installed ({exc})")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gymnasium.make(HIGHWAY_ENV_ID)
            try:
                conf = env.unwrapped.config
                agents = int(conf.get("controlled_vehicles", 1))
                sub = int(conf["simulation_frequency"] // conf["policy_frequency"])
                env.reset(seed=0)
                env.action_space.seed(0)
                resets = 0
                vehicles = 0

                def step() -> int:
                    nonlocal resets, vehicles
                    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                    vehicles += len(env.unwrapped.road.vehicles)
                    # the multi-agent wrapper returns one terminated flag per agent
                    if bool(np.all(np.asarray(terminated))) or bool(np.any(np.asarray(truncated))):
                        env.reset()
                        resets += 1
                    return 1

                def start() -> None:
                    nonlocal resets, vehicles
                    resets, vehicles = 0, 0

                steps, elapsed, load = _measure(step, seconds, warmup, start)
            finally:
                env.close()
    except Exception as exc:  # an external system: report, never crash the bench
        return _failed(system, unit, "error", _error_text(exc))
    value = steps / elapsed
    note = (f"{agents} controlled agents (the env id's config), random actions, {resets} resets included (episode "
            f"ends when every agent is terminated, or at the {conf['duration']} s limit); "
            f"{sub} physics sub-steps per env step ({conf['simulation_frequency']} Hz / "
            f"{conf['policy_frequency']} Hz) = {_fmt(value * sub)} physics steps/s; "
            f"{vehicles / max(steps, 1):.1f} vehicles on the road on average")
    return _row(system, value, unit, "— (reference)", note, steps=steps, seconds=elapsed, resets=resets,
                controlled_agents=agents, substeps=sub, physics_steps_per_s=value * sub,
                mean_vehicles=vehicles / max(steps, 1), version=_version("highway-env"), load=load)


def _bench_highway_bridge(seconds: float, warmup: float, reference: dict) -> dict:
    """Episodes of the paper's example on highway-env's vehicles (nominal), compared with ``reference``
    (highway-env's own env, :func:`_bench_highway`) in vehicle-steps/s."""
    system, unit = "cavftc highway-env bridge, paper's example (nominal)", "physics steps/s"
    try:
        from cavenv.highway_bridge import run_highway
        from cavftc.eval.reproduce import REPRODUCE_CONFIG, REPRODUCE_SEED
    except ImportError as exc:
        return _failed(system, unit, "not installed", f"not installed ({exc})")
    vehicle_steps = 0

    def episode() -> int:
        nonlocal vehicle_steps
        traj = run_highway(REPRODUCE_CONFIG, None, REPRODUCE_SEED).trajectory
        vehicle_steps += int(traj.active.sum())
        return len(traj.t)

    def start() -> None:
        nonlocal vehicle_steps
        vehicle_steps = 0

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            steps, elapsed, load = _measure(episode, seconds, warmup, start)
    except Exception as exc:  # an external system: report, never crash the bench
        return _failed(system, unit, "error", _error_text(exc))
    value, vps = steps / elapsed, vehicle_steps / elapsed
    ref = reference.get("value")
    details = reference["details"]
    ref_vps = None if ref is None else details["physics_steps_per_s"] * details["mean_vehicles"]
    versus = ("highway-env's env not measured" if ref_vps is None else
              f"{vps / ref_vps:.2f}x highway-env's own env's {_fmt(ref_vps)} vehicle-steps/s in this run")
    note = (f"{_fmt(vps)} vehicle-steps/s ({vehicle_steps / max(steps, 1):.1f} vehicles on the road on average), "
            f"{versus}; our loop, faults, limits, footprint check and diagnosis around highway-env's Road.step, "
            "whole episodes (set-up included)")
    return _row(system, value, unit, "— (reference)", note, physics_steps=steps, seconds=elapsed,
                vehicle_steps_per_s=vps, over_highway_env=None if ref_vps is None else vps / ref_vps, load=load)


# ---------------------------------------------------------------------- 6. SUMO
def _sumo_tool(name: str) -> tuple[str | None, str | None]:
    """Path of a SUMO binary and the SUMO_HOME it belongs to."""
    homes = []
    try:
        import sumo

        homes.append(sumo.SUMO_HOME)
    except (ImportError, AttributeError):
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(os.environ["SUMO_HOME"])
    for home in homes:
        for exe in (name, name + ".exe"):
            path = os.path.join(home, "bin", exe)
            if os.path.isfile(path) and os.access(path, os.X_OK):
                return path, home
    path = shutil.which(name)
    return path, (homes[0] if homes else None)


def _write_sumo_files(folder: str, sumo_home: str | None) -> tuple[str, str]:
    netgenerate, home = _sumo_tool("netgenerate")
    if netgenerate is None:
        raise FileNotFoundError("netgenerate not found (eclipse-sumo package or SUMO_HOME/bin)")
    net = os.path.join(folder, "ring.net.xml")
    rou = os.path.join(folder, "ring.rou.xml")
    env = dict(os.environ)
    if home or sumo_home:
        env["SUMO_HOME"] = home or sumo_home
    subprocess.run([netgenerate, "--grid", "--grid.x-number", "2", "--grid.y-number", "2", "--grid.length", "200",
                    "--default.lanenumber", "2", "--no-turnarounds", "-o", net],
                   check=True, capture_output=True, text=True, env=env, timeout=120)
    edges = " ".join(SUMO_RING * SUMO_LAPS)
    lines = ['<routes>', '  <vType id="car" length="5" minGap="2.5" maxSpeed="13.9"/>',
             f'  <route id="ring" edges="{edges}"/>']
    for i in range(SUMO_VEHICLES):
        lines.append(f'  <vehicle id="v{i}" type="car" route="ring" depart="0" departLane="{i % 2}" '
                     f'departPos="{10 + 18 * (i // 2)}" departSpeed="0"/>')
    lines.append('</routes>')
    with open(rou, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return net, rou


def _bench_sumo(seconds: float, warmup: float) -> tuple[dict, dict]:
    unit = "steps/s"
    raw_name = f"SUMO (libsumo), {SUMO_VEHICLES} vehicles, raw simulationStep"
    set_name = f"SUMO (libsumo), {SUMO_VEHICLES} vehicles + setSpeed each step"
    try:
        import libsumo
    except ImportError as exc:
        msg = f"not installed ({exc})"
        return _failed(raw_name, unit, "not installed", msg), _failed(set_name, unit, "not installed", msg)
    try:
        with tempfile.TemporaryDirectory(prefix="cavftc-bench-sumo-") as folder:
            _, home = _sumo_tool("sumo")
            net, rou = _write_sumo_files(folder, home)
            libsumo.start(["sumo", "-n", net, "-r", rou, "--step-length", str(SUMO_STEP_LENGTH),
                           "--no-step-log", "true", "--no-warnings", "true", "--xml-validation", "never",
                           "--time-to-teleport", "-1"])
            try:
                for _ in range(100):  # insert the vehicles
                    libsumo.simulationStep()
                ids = list(libsumo.vehicle.getIDList())
                if len(ids) != SUMO_VEHICLES:
                    raise RuntimeError(f"{len(ids)} of {SUMO_VEHICLES} vehicles inserted")

                def raw() -> int:
                    libsumo.simulationStep()
                    return 1

                steps, elapsed, load = _measure(raw, seconds, warmup)
                n_raw = libsumo.vehicle.getIDCount()
                speeds = [8.0 + 0.5 * i for i in range(len(ids))]
                set_speed = libsumo.vehicle.setSpeed

                def with_speed() -> int:
                    for vid, v in zip(ids, speeds, strict=True):
                        set_speed(vid, v)
                    libsumo.simulationStep()
                    return 1

                steps2, elapsed2, load2 = _measure(with_speed, seconds, warmup)
                n_set = libsumo.vehicle.getIDCount()
                sim_time = libsumo.simulation.getTime()
            finally:
                libsumo.close()
    except Exception as exc:  # an external system: report, never crash the bench
        msg = _error_text(exc)
        return _failed(raw_name, unit, "error", msg), _failed(set_name, unit, "error", msg)
    version = _version("libsumo") or _version("eclipse-sumo")
    net_note = (f"step length {SUMO_STEP_LENGTH} s, ring of 4 x 200 m two-lane roads (netgenerate 2x2 grid, "
                f"4 priority junctions), {{n}} of {SUMO_VEHICLES} vehicles on the road at the end")
    raw_row = _row(raw_name, steps / elapsed, unit, "— (reference)", net_note.format(n=n_raw), steps=steps,
                   seconds=elapsed, vehicles_at_end=n_raw, version=version, load=load)
    set_row = _row(set_name, steps2 / elapsed2, unit, "— (reference)",
                   "libsumo.vehicle.setSpeed for every vehicle before each step; " + net_note.format(n=n_set),
                   steps=steps2, seconds=elapsed2, vehicles_at_end=n_set, sim_time_at_end=sim_time,
                   version=version, load=load2)
    return raw_row, set_row


# ---------------------------------------------------------------------- targets, table, output
def _bench_reproduce(repeats: int) -> dict:
    """Seconds for the reproduce computation: nominal and FTC rollouts of the paper's example."""
    from cavenv import make_config, rollout
    from cavftc.controllers.collaborative_ftc import CollaborativeFTC

    from .reproduce import REPRODUCE_CONFIG, REPRODUCE_SEED

    cfg = make_config(REPRODUCE_CONFIG)

    def once() -> float:
        t0 = time.perf_counter()
        rollout(cfg, None, REPRODUCE_SEED, stop_when_done=False)
        rollout(cfg, CollaborativeFTC(), REPRODUCE_SEED, stop_when_done=False)
        return time.perf_counter() - t0

    once()  # compiles and warms caches
    runs = [once() for _ in range(repeats)]
    every = ", ".join(f"{r:.2f}" for r in runs)
    note = (f"configs/reproduce.yaml, seed {REPRODUCE_SEED}: nominal + collaborative FTC, {cfg.n_steps:,} physics "
            f"steps each, without imports and plotting; best of {repeats} (all: {every} s)")
    return _row("reproduce computation (nominal + FTC)", min(runs), "s", f"<= {REPRODUCE_TARGET:g}", note,
                seconds=sum(runs), runs=runs)


def _bench_ftc_cost(horizon: float, rounds: int) -> dict:
    """Wall time of an episode with the collaborative FTC over the same episode with the nominal controller,
    near capacity (module docstring, item 8): the two alternating for ``rounds`` rounds, after a warm-up episode."""
    from cavenv import make_config, rollout
    from cavftc.controllers.collaborative_ftc import CollaborativeFTC
    from cavftc.controllers.nominal import NominalController

    cfg = make_config(preset_path("paper.yaml")).replace(
        horizon=horizon, demand={"mode": "poisson", "rate": 0.3, "n_max": 256},
        faults=[{"vehicle": 20, "onset": 19.36, "kind": "bias", "magnitude": -1.0}])

    def seconds(controller) -> float:
        t0 = time.perf_counter()
        rollout(cfg, controller, 0)
        return time.perf_counter() - t0

    rollout(cfg.replace(horizon=min(horizon, 25.0)), CollaborativeFTC(), 0)  # compiles, reaches the fault
    c0, s0 = time.process_time(), _system_busy_seconds()
    t0 = time.perf_counter()
    pairs = [(seconds(NominalController()), seconds(CollaborativeFTC())) for _ in range(rounds)]
    elapsed = time.perf_counter() - t0
    load = _load(time.process_time() - c0, s0, elapsed)
    ratios = [ftc / nominal for nominal, ftc in pairs]
    every = "; ".join(f"{ftc:.1f} s / {nominal:.1f} s" for nominal, ftc in pairs)
    note = (f"configs/paper.yaml, {horizon:g} s, Poisson 0.3 veh/s per approach (up to 256 vehicles), bias -1 m/s^2 "
            f"on vehicle 20 at 19.36 s, seed 0; whole episodes (rollout), FTC / nominal controller alternating, "
            f"median of {rounds} round(s) ({every})")
    return _row("collaborative FTC / nominal wall time, near capacity", float(np.median(ratios)), "ratio",
                f"<= {FTC_COST_TARGET:g}", note, seconds=elapsed, pairs=pairs,
                load=load)


def _children_cpu_seconds() -> float:
    """CPU seconds of this process's reaped children (the pool's workers once it has shut down)."""
    t = os.times()
    return t.children_user + t.children_system


def _bench_scaling(n_cells: int, horizon: float) -> dict:
    """Steady-state and end-to-end speed-up of a sweep of ``n_cells`` identical-cost cells, 2 local
    workers against 1 (module docstring, item 9)."""
    from cavenv import make_config

    from .reproduce import REPRODUCE_CONFIG, REPRODUCE_SEED
    from .sweep_engine import Cell, run_cells, simulate_cell

    if n_cells < 4:
        raise ValueError(f"n_cells: {n_cells}; expected at least 4 (2 per worker beyond the first)")
    cfg = make_config(REPRODUCE_CONFIG).replace(horizon=horizon)
    cells = [Cell(cfg, "ftc", s, scenario_seed=REPRODUCE_SEED) for s in range(n_cells)]
    simulate_cell(cells[0])  # compiles / loads the numba cache in this process: the 1-worker run starts warm
    runs: dict[int, dict] = {}
    with tempfile.TemporaryDirectory(prefix="cavftc-bench-scaling-") as folder:
        for workers in (1, 2):
            out = Path(folder) / f"workers_{workers}"
            c0, k0, s0 = time.process_time(), _children_cpu_seconds(), _system_busy_seconds()
            t0 = time.perf_counter()
            run_cells(cells, out, workers=workers, desc=f"scaling, {workers} worker(s)")
            elapsed = time.perf_counter() - t0
            load = _load(time.process_time() - c0 + _children_cpu_seconds() - k0, s0, elapsed)
            done = sorted(p.stat().st_mtime_ns for p in (out / "cells").glob("*.json"))
            window = (done[-1] - done[workers - 1]) / 1e9
            runs[workers] = {"seconds": elapsed, "cells_per_s": n_cells / elapsed,
                             "steady_cells_per_s": (n_cells - workers) / window if window > 0 else math.nan,
                             "first_result_s": (done[workers - 1] - done[0]) / 1e9,
                             "load": load}
    one, two = runs[1], runs[2]
    steady = two["steady_cells_per_s"] / one["steady_cells_per_s"]
    end_to_end = one["seconds"] / two["seconds"]
    note = (f"{n_cells} cells (collaborative FTC, configs/reproduce.yaml over {horizon:g} s, seed {REPRODUCE_SEED}, "
            f"identical episodes under distinct keys): 1 worker {one['seconds']:.1f} s "
            f"({one['steady_cells_per_s']:.2f} cells/s), 2 workers {two['seconds']:.1f} s "
            f"({two['steady_cells_per_s']:.2f} cells/s once both delivered); end to end, worker start-up included: "
            f"{end_to_end:.2f}x")
    return _row("sweep engine, 2 local workers over 1 (steady state)", steady, "x", f">= {SCALING_TARGET:g}", note,
                load=two["load"], threads=2, seconds=two["seconds"], cells=n_cells, horizon_s=horizon,
                end_to_end_speedup=end_to_end, one_worker=one, two_workers=two)


def _judge(results: dict) -> None:
    """Fill ``target_met`` (and say so in the target column) where a target applies."""

    def value(key: str) -> float | None:
        row = results.get(key)
        return None if row is None else row["value"]

    sumo = value(KEY_SUMO_RAW)
    reference = sumo if sumo is not None else SUMO_RAW_REFERENCE
    ratio = value(KEY_RATIO)
    checks = {KEY_ENV: lambda v: v >= ENV_TARGET,
              KEY_ENV_OVER_NULL: lambda v: v >= ENV_OVER_NULL_TARGET,
              KEY_ROLLOUT: lambda v: v >= reference,
              KEY_ROLLOUT_PREBUILT: lambda v: v >= reference,
              KEY_KERNEL: lambda v: v >= reference,
              KEY_BATCHED: lambda v: v >= BATCHED_TARGET and (ratio is None or ratio >= RATIO_TARGET),
              KEY_RATIO: lambda v: v >= RATIO_TARGET,
              KEY_LIMITS: lambda v: v >= LIMITS_TARGET,
              KEY_REPRODUCE: lambda v: v <= REPRODUCE_TARGET,
              KEY_FTC_COST: lambda v: v <= FTC_COST_TARGET,
              KEY_SCALING: lambda v: v >= SCALING_TARGET,
              KEY_PPO_ENV_SHARE: lambda v: v <= PPO_ENV_SHARE_TARGET,
              KEY_VECTOR: lambda v: v >= VECTOR_TARGET}
    for key, check in checks.items():
        row = results.get(key)
        if row is None or row["value"] is None:
            continue
        if key in (KEY_ROLLOUT, KEY_ROLLOUT_PREBUILT, KEY_KERNEL) and sumo is not None:
            row["target"] = f">= SUMO raw stepping ({_fmt(sumo)} measured here)"
        row["target_met"] = bool(check(row["value"]))
        row["target"] += " (met)" if row["target_met"] else " (NOT met)"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def format_table(results: dict) -> str:
    """The Markdown table: system | figure | unit | target | note."""
    lines = ["| system | figure | unit | target | note |", "|---|---:|---|---|---|"]
    for row in results.values():
        figure = _fmt(row["value"]) if row["status"] == "ok" else row["status"]
        lines.append("| " + " | ".join(_cell(c) for c in (row["system"], figure, row["unit"], row["target"],
                                                           row["note"])) + " |")
    return "\n".join(lines)


def _json_safe(obj):
    """Replace non-finite floats (not valid JSON) with None, recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def bench_sections(only: Sequence[str] | None = None, external: bool = True) -> list[str]:
    """The sections a run measures, in order: all (of :data:`SECTIONS`, and :data:`EXTERNAL_SECTIONS` when
    ``external``), or ``only`` those with what they need (:data:`NEEDS`).

    :raises ValueError: an unknown section, or an external one with ``external`` false."""
    if only is None:
        return list(SECTIONS) + (list(EXTERNAL_SECTIONS) if external else [])
    names = SECTIONS + EXTERNAL_SECTIONS
    unknown = [name for name in only if name not in names or name == "build"]
    if unknown or not only:
        raise ValueError(f"only: {list(only)!r}; expected one or more of {[n for n in names if n != 'build']}")
    if not external and set(only) & set(EXTERNAL_SECTIONS):
        raise ValueError(f"only: {sorted(set(only) & set(EXTERNAL_SECTIONS))} are external sections, measured "
                         "only with external=True (no --skip-external)")
    chosen = set(only)
    for name in only:
        chosen.update(NEEDS.get(name, ()))
    return [name for name in names if name in chosen]


def run_bench(out: Path, quick: bool = False, external: bool = True, only: Sequence[str] | None = None) -> dict:
    """Measure everything once (or the sections ``only``), print the Markdown table and write ``out`` (JSON).

    :param out: the JSON file to write (parent folders are created; written atomically).
    :param quick: ~0.5 s per figure and 128 batched scenarios instead of ~3 s and 1024.
    :param external: also measure highway-env and SUMO (libsumo).
    :param only: measure just these sections (:func:`bench_sections`); the JSON then holds their rows only,
        and ``sections`` says which ran.
    :returns: the data written to ``out``.
    :raises ValueError: for an unknown section (before anything is measured).
    """
    out = Path(out)
    sections = bench_sections(only, external)
    seconds = SECONDS_QUICK if quick else SECONDS_FULL
    warmup = WARMUP_QUICK if quick else WARMUP_FULL
    n_batch = BATCH_QUICK if quick else BATCH_FULL
    started = time.perf_counter()
    machine = _machine()
    results: dict[str, dict] = {}
    built = None
    bar = tqdm(sections, desc="cavftc bench", unit="section", file=sys.stderr, leave=False)
    for name in bar:
        bar.set_postfix_str(name if name != "build" else f"building {n_batch} scenarios")
        if name == "env":
            results[KEY_ENV] = _bench_env(seconds, warmup)
            details = results[KEY_ENV]["details"]
            results[KEY_NULL_ENV] = _bench_null_env(seconds, warmup, details["n_vehicles"], details["obs_dim"])
            results[KEY_ENV_OVER_NULL] = _row(
                "cavftc_v0 parallel_env / null env", results[KEY_ENV]["value"] / results[KEY_NULL_ENV]["value"],
                "ratio", f">= {ENV_OVER_NULL_TARGET:g}", "the two figures above, measured in the same run")
        elif name == "rollout":
            results[KEY_ROLLOUT], results[KEY_ROLLOUT_PREBUILT] = _bench_rollout(seconds, warmup)
        elif name == "kernel":
            results[KEY_KERNEL] = _bench_kernel_single(seconds, warmup)
        elif name == "build":
            built = _build_batch(n_batch)
        elif name == "numpy":
            params, batch, _ = built
            results[KEY_NUMPY] = _bench_numpy(params.model.Phi, batch.present.shape[1], seconds, warmup)
        elif name == "batched":
            params, batch, build_seconds = built
            results[KEY_BATCHED] = _bench_batched(params, batch, build_seconds, seconds, warmup)
            ratio = results[KEY_BATCHED]["value"] / results[KEY_NUMPY]["value"]
            note = (f"batched kernel ({n_batch} scenarios, full logic) over the plain numpy limit "
                    f"({NUMPY_BATCH} scenarios)")
            if any("MACHINE BUSY" in results[k]["note"] for k in (KEY_BATCHED, KEY_NUMPY)):
                note += "; UNRELIABLE: the machine was busy during one of the two figures"
            results[KEY_RATIO] = _row("batched / numpy limit", ratio, "ratio", f">= {RATIO_TARGET:g}", note)
        elif name == "limits":
            params, batch, build_seconds = built
            results[KEY_LIMITS] = _bench_limits(params, batch, build_seconds, seconds, warmup)
        elif name == "uncertain":
            from cavenv.simulator import SimParams

            params, batch, build_seconds = built
            results[KEY_BATCHED_UNCERTAIN] = _bench_batched(
                SimParams.from_config(params.cfg.replace(**UNCERTAIN)), batch, build_seconds, seconds, warmup,
                "cavftc batched kernel, Sec. VII on (lossy delayed 10 Hz V2V, noise, Kalman, drag)", "—")
            built = None
        elif name == "vector":
            results[KEY_VECTOR] = _bench_vector(n_batch, VECTOR_POOL, seconds, warmup)
            results[KEY_VECTOR_FRESH] = _bench_vector(n_batch, None, seconds, warmup)
        elif name == "ppo":
            results[KEY_PPO], results[KEY_PPO_ENV_SHARE] = _bench_ppo(PPO_SECONDS_QUICK if quick else PPO_SECONDS_FULL)
        elif name == "reproduce":
            results[KEY_REPRODUCE] = _bench_reproduce(1 if quick else 3)
        elif name == "ftc-cost":
            results[KEY_FTC_COST] = _bench_ftc_cost(FTC_COST_HORIZON,
                                                    FTC_COST_ROUNDS_QUICK if quick else FTC_COST_ROUNDS_FULL)
        elif name == "scaling":
            results[KEY_SCALING] = _bench_scaling(SCALING_CELLS_QUICK if quick else SCALING_CELLS_FULL,
                                                  SCALING_HORIZON_QUICK if quick else SCALING_HORIZON_FULL)
        elif name == "highway-env":
            results[KEY_HIGHWAY] = _bench_highway(seconds, warmup)
        elif name == "highway-bridge":
            results[KEY_HIGHWAY_BRIDGE] = _bench_highway_bridge(seconds, warmup, results[KEY_HIGHWAY])
        elif name == "sumo":
            results[KEY_SUMO_RAW], results[KEY_SUMO_SET] = _bench_sumo(seconds, warmup)
    bar.close()
    if not external and only is None:
        for key, system, unit in ((KEY_HIGHWAY, f"highway-env {HIGHWAY_ENV_ID}", "env steps/s"),
                                  (KEY_HIGHWAY_BRIDGE, "cavftc highway-env bridge, paper's example (nominal)",
                                   "physics steps/s"),
                                  (KEY_SUMO_RAW, "SUMO (libsumo), raw simulationStep", "steps/s"),
                                  (KEY_SUMO_SET, "SUMO (libsumo) + setSpeed each step", "steps/s")):
            results[key] = _failed(system, unit, "skipped", "skipped (--skip-external)")
    _judge(results)
    machine["loadavg_end"] = _loadavg()
    data = _json_safe({
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "quick": quick, "external": external, "sections": [name for name in sections if name != "build"],
        "seconds_per_figure": seconds, "warmup_seconds": warmup,
        "total_seconds": time.perf_counter() - started,
        "machine": machine,
        "figures": {key: row["value"] for key, row in results.items()},
        "results": results,
    })
    print(format_table(results))
    busy = [row["system"] for row in results.values() if "MACHINE BUSY" in row["note"]]
    if busy:
        print(f"\nWARNING: the machine was busy with other work during {len(busy)} of the figures "
              f"({'; '.join(busy)}); those figures understate the speed.")
    print(f"\n{machine['cpu_count']} CPUs ({machine['cpu_model']}), Python {machine['python']}, numpy "
          f"{machine['numpy']}, numba {machine['numba']}, {machine['platform']}; "
          f"{seconds:g} s per figure; written to {out}")
    write_json(out, data, allow_nan=False)
    return data
