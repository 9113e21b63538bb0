r"""Behaviour cloning of the CBF-QP into the learned set-point law h(X_j) of (18), with DAgger.

The teacher is :class:`cavftc.controllers.cbf_qp.CBFSafetyFilter` over the nominal controller, on the
plant with physical limits; the student is the MLP of :mod:`cavftc.controllers.learned`, whose
observation is the vehicle's own (:mod:`cavenv.observations`) followed by the route features of
:mod:`cavftc.controllers.route_features` (``meta["route_features"] = true``), or, with the training env's
``observation_version: 1``, the observation of ``cavftc_v1`` alone (its own route features; what the
env gives its agents, so a PPO run in that env can start from the clone), or, with ``cloning.route_features:
false``, the observation of ``cavftc_v0`` alone (:func:`student_input`).

**Labels.**  The teacher's set-point increment :math:`\Delta r_p` [m] is mapped into the action
space of the :class:`~cavftc.controllers.learned.ActionMap` (d_0 = ``deadzone``, d_+ = ``speedup``, the
lead :math:`\ell` and the hold margin m of that module), as the inverse of the map:

.. math::

    \beta = \min\Big(\frac{-\Delta r_p}{\max(r^*_p - p - \ell + m,\ \epsilon)},\ 1\Big),\qquad
    a = \begin{cases} -\big(d_0 + \beta (1 - d_0)\big) & \Delta r_p < 0,\ \beta \ge \beta_{min} \\
                      \min(\Delta r_p / d_+,\ 1) & \Delta r_p > \epsilon \\
                      -d_0 / 2 & \text{otherwise (the nominal set-point)} \end{cases}

with :math:`\beta_{min}` = ``min_brake``: the QP's numerically zero corrections (about 1e-6 m on
half of all samples) are labelled as the middle of the dead zone, so that the regression's error
around them stays inside it instead of braking the car at random.

**DAgger** (Ross, Gordon and Bagnell, AISTATS 2011).  Round 0: the teacher drives, through the
action map (its labels reproduce its decisions exactly up to the clip at d_+); rounds 1 .. R:
the student of the previous round drives and the teacher labels the states the student visits.
The student is fitted on the union of all rounds by a weighted squared error, weight
``brake_weight`` on braking labels (:math:`a < -d_0`, a third of the samples) and 1 elsewhere,
with Adam; its output is clipped to [-1, 1] as at evaluation.

Episodes are drawn as PPO's are (:class:`cavftc.training.fault_mix.FaultMix` on the env's scenarios):
episode e of round k from the rollout seed ``SeedSequence((seed, k, e))``; with
``cloning.loop_gains`` each episode also draws its loop's (k_p, k_d) uniformly from that list
(from ``default_rng([episode seed, 1])``; the traffic is the same whatever the gains), so
that one policy serves the paper's loop and the reproduction's slow one; with
``cloning.poisson_share`` that share of the episodes (drawn from ``default_rng([episode seed, 2])``)
has Poisson arrivals at a rate uniform in ``poisson_rate`` instead of the env's demand.  The student reads
r*_p - p relative to its loop's steady lead (k_d/k_p) M (``meta["ahead_scale"] = "lead"``,
:func:`cavenv.observations.steady_lead`): the recorded column is rescaled to the training env's
lead, which the stored scale divides.  The same config (seed
and ``workers`` included: worker w collects episodes w, w + workers, ... and the demonstrations are
joined in worker order) on the same machine gives the same policy file (1 torch thread).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cavenv.atomic_io import atomic_write
from cavenv.config import CAVConfig
from cavenv.controller import ControllerInput
from cavenv.geometry import C_LTOT, Intersection
from cavenv.observations import F_HAT, F_HAT_NEIGHBOUR, OWN_DIM, neighbour_dim, obs_dim, steady_lead
from cavenv.observations import observation_scale as env_observation_scale
from cavenv.rollout import rollout
from cavenv.schedule import build_scenario
from cavenv.simulator import SimParams
from cavftc.controllers.cbf_qp import CBFSafetyFilter
from cavftc.controllers.learned import AHEAD, SPEED, ActionMap, LearnedPolicy, hold_margin
from cavftc.controllers.route_features import FEATURE_SCALE, N_FEATURES

from .learning_curve import evaluate, plot_learning_curve, write_evaluations, write_references
from .train_config import TrainConfig

__all__ = ["Demonstrations", "label_actions", "policy_scale", "student_input", "train_cloning"]

EPS = 1e-6  # [m]


def label_actions(dr_p: np.ndarray, ahead: np.ndarray, speed: np.ndarray, action_map: ActionMap, kp: float,
                  kd: float, hold: float, min_brake: float) -> np.ndarray:
    """The action a in [-1, 1] whose map gives the teacher's Delta r_p [m] (module docstring, "Labels"),
    for ``ahead`` = r*_p - p [m] and ``speed`` p_dot [m/s]."""
    lead = 0.0 if action_map.brake_decel is None else np.maximum((kd * speed - action_map.brake_decel) / kp, 0.0)
    room = np.maximum(ahead - lead + hold, EPS)
    d0 = action_map.deadzone
    beta = np.clip(-dr_p / room, 0.0, 1.0)
    brake = (dr_p < 0.0) & (beta >= min_brake)
    hurry = dr_p > EPS
    speedup = max(action_map.speedup, EPS)
    return np.where(brake, -(d0 + beta * (1.0 - d0)), np.where(hurry, np.minimum(dr_p / speedup, 1.0), -0.5 * d0))


def student_input(cav: CAVConfig, route_features: bool = True) -> tuple[int, dict]:
    """(input width, meta) of the student for the training env ``cav``: observation version 0 (the default)
    reads the env's observation, the presence flag and (``route_features``, ``cloning.route_features``) the
    14 route features of :mod:`cavftc.controllers.route_features`; version 1 (``env: {observation_version:
    1}``) reads the observation of ``cavftc_v1`` and the presence flag only, all of which the env gives its
    agents (as version 0 without the route features)."""
    v = cav.observation_version
    extra = v == 0 and route_features
    return obs_dim(cav) + 1 + (N_FEATURES if extra else 0), {"route_features": extra, "observation_version": v}


def policy_scale(cav: CAVConfig, fault_scale: float, route_features: bool = True) -> np.ndarray:
    """The student's fixed input scales: those of the env's normalised observation
    (:func:`cavenv.observations.observation_scale`) with the fault estimates divided by ``fault_scale``
    [m/s^2] (O(1) for a stopped car, which the diagnosis threshold would make -500), 1 for the presence
    flag, then (observation version 0 with ``route_features``)
    :data:`cavftc.controllers.route_features.FEATURE_SCALE`."""
    v, K = cav.observation_version, cav.n_neighbors
    s = env_observation_scale(cav, float(Intersection(cav.intersection).table[:, C_LTOT].max()))
    nd = neighbour_dim(v)
    s[F_HAT] = fault_scale
    s[OWN_DIM + F_HAT_NEIGHBOUR:OWN_DIM + nd * K:nd] = fault_scale
    s = np.append(s, 1.0)
    return np.concatenate([s, FEATURE_SCALE]) if v == 0 and route_features else s


class Demonstrations:
    """A controller that drives with the teacher (through the action map) or with a student and records,
    for every driving vehicle at every decision, the student's observation and the teacher's label.
    ``viewer`` (set by ``reset``) is the student's observation builder: a :class:`LearnedPolicy`
    without weights whose ``observations`` are what the student reads."""

    name = "demonstrations"

    def __init__(self, cfg: TrainConfig, student: LearnedPolicy | None = None):
        self.train_cfg = cfg
        self._train_lead = steady_lead(cfg.cav_config)
        self.teacher = CBFSafetyFilter()
        self.action_map = ActionMap(speedup=cfg.speedup, deadzone=cfg.deadzone, brake_decel=cfg.brake_decel)
        self.student = student
        self.obs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def reset(self, config: CAVConfig, seed: int | None = None) -> None:
        self.cfg = config
        self.teacher.reset(config, seed)
        d, student = student_input(config, self.train_cfg.cloning.route_features)
        meta = {"action_map": {"speedup": self.action_map.speedup, "deadzone": self.action_map.deadzone,
                               "brake_decel": self.action_map.brake_decel}, **student}
        self.viewer = LearnedPolicy([(np.zeros((1, d)), np.zeros(1))], np.ones(d), meta)
        self.viewer.reset(config, seed)
        self._hold = hold_margin(config)
        if self.student is not None:
            self.student.reset(config, seed)

    def act(self, obs: ControllerInput) -> np.ndarray:
        o = self.viewer.observations(obs)
        dr = self.teacher.act(obs)
        on = obs.active
        if not on.any():
            return np.zeros_like(dr)
        v = self.cfg.vehicle
        a = label_actions(dr[on, 0], o[on, AHEAD], o[on, SPEED], self.action_map, v.kp, v.kd, self._hold,
                          self.train_cfg.cloning.min_brake)
        rec = o[on]
        rec[:, AHEAD] *= self._train_lead / steady_lead(self.cfg)  # the student reads it relative to its loop's lead
        self.obs.append(rec.astype(np.float32))
        self.labels.append(a.astype(np.float32))
        if self.student is not None:
            return self.student.act(obs)
        out = np.zeros_like(dr)
        out[on, 0] = self.action_map(a, o[on, AHEAD], o[on, SPEED], v.kp, v.kd, self._hold)
        return out


def episode_seed(root: int, round_: int, episode: int) -> int:
    return int(np.random.SeedSequence((root, round_, episode)).generate_state(1, np.uint32)[0])


def collect_episodes(cfg_dict: dict, student_path: str | None, seeds: list[int]) -> tuple[np.ndarray, np.ndarray, int]:
    """The demonstrations (observations, labels, episodes with a crash) of the episodes ``seeds``
    under the training config ``cfg_dict`` (a worker's job: its arguments pickle), driven by the
    teacher or, given ``student_path``, by that student."""
    cfg = TrainConfig.from_dict(cfg_dict)
    cav = cfg.cav_config
    student = None if student_path is None else LearnedPolicy.load(student_path)
    rec = Demonstrations(cfg, student)
    params = SimParams.from_config(cav)
    crashed = 0
    c = cfg.cloning
    gains = c.loop_gains
    for s in seeds:
        rng = np.random.default_rng(s)
        cav_e = cav
        if c.poisson_share > 0.0:
            draw = np.random.default_rng([s, 2])
            if draw.random() < c.poisson_share:
                cav_e = cav.replace(demand={"mode": "poisson", "rate": float(draw.uniform(*c.poisson_rate)),
                                            "n_max": c.poisson_n_max})
        sc = cfg.fault_mix(build_scenario(cav_e, params.inter, rng), rng)  # the traffic does not depend on the gains
        if gains:
            kp, kd = gains[int(np.random.default_rng([s, 1]).integers(len(gains)))]
            cav_e = cav_e.replace(vehicle={"kp": kp, "kd": kd})
        tr = rollout(cav_e, rec, scenario=sc)
        crashed += int((tr.status[-1] == 3).any())
    if not rec.obs:
        return np.zeros((0, student_input(cav, c.route_features)[0]), np.float32), np.zeros(0, np.float32), crashed
    return np.concatenate(rec.obs), np.concatenate(rec.labels), crashed


def collect(cfg: TrainConfig, round_: int, student_path: Path | None) -> tuple[np.ndarray, np.ndarray, int]:
    """The demonstrations of round ``round_`` (module docstring), over ``cloning.workers`` processes."""
    import multiprocessing as mp

    c = cfg.cloning
    n = c.teacher_episodes if round_ == 0 else c.dagger_episodes
    seeds = [episode_seed(cfg.seed, round_, e) for e in range(n)]
    chunks = [seeds[k::c.workers] for k in range(c.workers)]
    jobs = [(cfg.to_dict(), None if student_path is None else str(student_path), ch) for ch in chunks if ch]
    if len(jobs) == 1:
        parts = [collect_episodes(*jobs[0])]
    else:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            parts = pool.starmap(collect_episodes, jobs)
    # joined in worker order (chunk k holds episodes k, k + w, ...): the fit's minibatches depend on it
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            sum(p[2] for p in parts))


def fit(O: np.ndarray, A: np.ndarray, cfg: TrainConfig, scale: np.ndarray, meta: dict) -> LearnedPolicy:
    """The student fitted on observations ``O`` and labels ``A`` (module docstring)."""
    import torch
    from torch import nn

    c = cfg.cloning
    torch.manual_seed(cfg.seed)
    X = torch.tensor(O / scale, dtype=torch.float32)
    Y = torch.tensor(A, dtype=torch.float32)[:, None]
    w = torch.where(Y < -cfg.deadzone, c.brake_weight, 1.0)
    layers, d = [], X.shape[1]
    for h in c.hidden:
        layers += [nn.Linear(d, h), nn.Tanh()]
        d = h
    net = nn.Sequential(*layers, nn.Linear(d, 1))
    opt = torch.optim.Adam(net.parameters(), lr=c.learning_rate)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = len(X)
    for _ in range(c.epochs):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, c.batch_size):
            j = perm[i:i + c.batch_size]
            loss = (w[j] * (torch.clamp(net(X[j]), -1.0, 1.0) - Y[j]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    weights = [(m.weight.detach().double().numpy(), m.bias.detach().double().numpy()) for m in net
               if isinstance(m, nn.Linear)]
    return LearnedPolicy(weights, scale, meta)


@dataclass(frozen=True)
class CloningResult:
    """What a run did: ``samples`` fitted on, ``seconds`` of wall time, the crashed episodes per
    round (the teacher's in round 0, the students' after), and the policy file."""

    samples: int
    seconds: float
    crashed: tuple[int, ...]
    policy: Path


def train_cloning(cfg: TrainConfig, out: str | Path, progress: bool = True) -> CloningResult:
    """Rounds 0 .. ``cloning.dagger_rounds`` (module docstring); each round's demonstrations are written
    to ``out/round_k.npz`` and reused by a rerun of the same config (``out/config.json``); the policy
    of the last round is ``out/policy.npz``.  After each round the policy is evaluated on the held-out
    episodes of :mod:`cavftc.training.learning_curve` (``eval_episodes`` from ``eval_seed``; the references
    nominal, FTC and CBF-QP once, ``reference.json``): ``evaluations.csv`` and ``learning_curve.png``
    (evaluation time is not counted in the result's ``seconds``)."""
    import json

    import torch

    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(cfg.to_dict(), sort_keys=True, indent=1)
    saved = out / "config.json"
    if saved.exists() and saved.read_text() != text:
        raise ValueError(f"{out}: holds a run of another config ({saved}); use another --out")
    atomic_write(saved, lambda fh: fh.write(text.encode()))
    t0 = time.perf_counter()
    cav = cfg.cav_config
    scale = policy_scale(cav, cfg.cloning.fault_scale, cfg.cloning.route_features)
    meta = {"action_map": {"speedup": cfg.speedup, "deadzone": cfg.deadzone, "brake_decel": cfg.brake_decel},
            **student_input(cav, cfg.cloning.route_features)[1], "ahead_scale": "lead",
            "trainer": "behaviour cloning of cbf_qp with DAgger",
            "train_config": cfg.to_dict()}
    data_O, data_A, crashed, evals = [], [], [], []
    eval_s = 0.0  # [s] spent on held-out evaluations: not training time
    if not (out / "reference.json").exists():
        e0 = time.perf_counter()
        write_references(out, cfg)  # nominal, FTC and CBF-QP on the held-out episodes of the learning curve
        eval_s += time.perf_counter() - e0
    policy_path = out / "policy.npz"
    student: Path | None = None
    for k in range(cfg.cloning.dagger_rounds + 1):
        part = out / f"round_{k}.npz"
        if part.exists():
            with np.load(part) as z:
                O, A, c = z["obs"], z["labels"], int(z["crashed"])
        else:
            O, A, c = collect(cfg, k, student)
            atomic_write(part, lambda fh, O=O, A=A, c=c: np.savez(fh, obs=O, labels=A, crashed=c))
        data_O.append(O)
        data_A.append(A)
        crashed.append(c)
        samples = int(sum(len(a) for a in data_A))
        policy = fit(np.concatenate(data_O), np.concatenate(data_A), cfg, scale,
                     {**meta, "rounds": k, "samples": samples, "crashed_episodes": crashed})
        policy.save(policy_path)
        student = policy_path
        seconds = time.perf_counter() - t0 - eval_s
        e0 = time.perf_counter()
        evals.append({"samples": samples, "seconds": round(seconds, 1), **evaluate(policy, cfg)})
        write_evaluations(out, evals)
        plot_learning_curve(out, label="cloned policy, after each round", xlabel="labelled decisions [millions]")
        eval_s += time.perf_counter() - e0
        if progress:
            print(f"round {k}: {len(A):,} samples, {c} episodes with a collision, {seconds / 60:.1f} min; "
                  f"held-out: {evals[-1]['collisions']} collisions in {cfg.eval_episodes} episodes", flush=True)
    return CloningResult(samples, time.perf_counter() - t0 - eval_s, tuple(crashed), policy_path)
