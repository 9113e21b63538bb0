"""The validated, immutable configuration of a training run (YAML presets in ``configs/train/``):
PPO or behaviour cloning of the CBF-QP (``method``).

Groups: ``env`` (overrides of :class:`cavenv.config.CAVConfig`, validated by it), ``ppo``
(stable-baselines3 PPO hyper-parameters), ``cloning`` (:mod:`cavftc.training.behaviour_cloning`),
``fault_mix`` (:class:`cavftc.training.fault_mix.FaultMix`) and the run itself (seed, length, batch of
scenarios, evaluation, checkpoints).  Unknown keys and values out of range raise ``ValueError``
naming the field.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cavenv.config import CAVConfig, _build, _f, _Validated, _yaml_loader

from .fault_mix import FaultMix


@dataclass(frozen=True)
class PPOConfig(_Validated):
    """Hyper-parameters of stable-baselines3's PPO (its names and meaning)."""

    learning_rate: float = _f(3e-4, 0.0, 1.0, "", "Adam step size", lo_open=True)
    n_steps: int = _f(32, 1, 100_000, "", "env steps per sub-environment (slot) and rollout")
    batch_size: int = _f(4096, 2, 10_000_000, "", "minibatch size")
    n_epochs: int = _f(5, 1, 100, "", "passes over a rollout")
    gamma: float = _f(0.99, 0.0, 1.0, "", "discount per env step (decision_dt)")
    gae_lambda: float = _f(0.95, 0.0, 1.0, "", "GAE lambda")
    clip_range: float = _f(0.2, 0.0, 1.0, "", "PPO clip range", lo_open=True)
    ent_coef: float = _f(0.0, 0.0, 1.0, "", "entropy bonus")
    vf_coef: float = _f(0.5, 0.0, 10.0, "", "value-loss weight")
    max_grad_norm: float = _f(0.5, 0.0, 100.0, "", "gradient clipping", lo_open=True)
    log_std_init: float = _f(-1.0, -10.0, 2.0, "", "initial log std of the Gaussian policy")
    hidden: tuple = _f((64, 64), doc="hidden layer widths of the policy and value MLPs (tanh)")
    normalize_advantage: bool = _f(False, doc="normalise advantages per minibatch (off: padding samples keep "
                                   "advantage 0, cavftc.training.sb3_vec_env)")
    init_policy: str = _f("", doc="a learned policy file (.npz, e.g. a clone of observation version 1) whose "
                          "weights start the actor and whose input scales the learner reads; 'cloning': first clone "
                          "the CBF-QP by the config's cloning group into <out>/cloning and start from that "
                          "(empty: a fresh network; cavftc.training.ppo_trainer.initial_policy)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.hidden or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096
                                      for h in self.hidden):
            raise ValueError(f"ppo.hidden: expected a list of layer widths in 1 .. 4096, got {self.hidden!r}")


@dataclass(frozen=True)
class CloningConfig(_Validated):
    """Behaviour cloning of the CBF-QP with DAgger (:mod:`cavftc.training.behaviour_cloning`)."""

    teacher_episodes: int = _f(400, 1, 10**6, "", "episodes of round 0, driven by the teacher")
    dagger_rounds: int = _f(2, 0, 100, "", "rounds driven by the previous round's student, labelled by the teacher")
    dagger_episodes: int = _f(300, 1, 10**6, "", "episodes of each DAgger round")
    epochs: int = _f(30, 1, 1000, "", "passes over the demonstrations per fit")
    batch_size: int = _f(4096, 1, 10**7, "", "minibatch size")
    learning_rate: float = _f(1e-3, 0.0, 1.0, "", "Adam step size", lo_open=True)
    hidden: tuple = _f((64, 64), doc="hidden layer widths of the MLP (tanh)")
    brake_weight: float = _f(5.0, 0.0, 1e6, "", "weight of braking labels (a < -deadzone) in the squared error",
                             lo_open=True)
    min_brake: float = _f(0.01, 0.0, 1.0, "", "braking fractions below this are labelled as the nominal set-point")
    fault_scale: float = _f(5.0, 0.01, 100.0, "m/s^2", "scale of the fault estimates in the student's input")
    workers: int = _f(2, 1, 256, "", "processes collecting demonstrations")
    loop_gains: tuple = _f((), doc="[k_p, k_d] pairs [1/s^2, 1/s]; each demonstration episode drives the loop "
                           "of (2) with one of them, drawn uniformly (empty: the env's gains)")
    poisson_share: float = _f(0.0, 0.0, 1.0, "", "share of demonstration episodes with Poisson arrivals instead of "
                              "the env's demand (rate uniform in poisson_rate, at most poisson_n_max vehicles)")
    poisson_rate: tuple = _f((0.1, 0.3), doc="[low, high] arrival rate [veh/s] of those episodes")
    poisson_n_max: int = _f(16, 1, 4096, "", "vehicle slots of those episodes")
    route_features: bool = _f(True, doc="observation version 0: the student also reads the 14 controller-side route "
                              "features (cavftc.controllers.route_features); false: the env's observation alone "
                              "(version 1 never reads them: it has route features of its own)")
    seed: int | None = _f(None, 0, 2**31 - 1, "", "root seed of the demonstrations and the fit when cloning is the "
                          "first stage of a PPO run (ppo.init_policy 'cloning'; null: the run's seed)")

    def __post_init__(self) -> None:
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)):
            raise ValueError(f"cloning.seed: expected null or an integer, got {self.seed!r}")
        super().__post_init__()
        if not self.hidden or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096
                                      for h in self.hidden):
            raise ValueError(f"cloning.hidden: expected a list of layer widths in 1 .. 4096, got {self.hidden!r}")
        pairs = self.loop_gains
        if isinstance(pairs, (str, Mapping)) or not isinstance(pairs, (list, tuple)):
            raise ValueError(f"cloning.loop_gains: expected a list of [k_p, k_d] pairs, got {pairs!r}")
        checked = []
        for k, pair in enumerate(pairs):
            if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                    or not all(isinstance(g, (int, float)) and not isinstance(g, bool) for g in pair)):
                raise ValueError(f"cloning.loop_gains[{k}]: expected a pair [k_p, k_d] of numbers, got {pair!r}")
            try:
                CAVConfig(vehicle={"kp": float(pair[0]), "kd": float(pair[1])})
            except ValueError as exc:
                raise ValueError(f"cloning.loop_gains[{k}]: {exc}") from None
            checked.append((float(pair[0]), float(pair[1])))
        object.__setattr__(self, "loop_gains", tuple(checked))
        rate = self.poisson_rate
        if (not isinstance(rate, (list, tuple)) or len(rate) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in rate)
                or not 0.0 < rate[0] <= rate[1] <= 10.0):
            raise ValueError(f"cloning.poisson_rate: expected [low, high] with 0 < low <= high <= 10 veh/s, "
                             f"got {rate!r}")
        object.__setattr__(self, "poisson_rate", (float(rate[0]), float(rate[1])))


@dataclass(frozen=True)
class TrainConfig(_Validated):
    """One training run (module docstring): PPO, or behaviour cloning of the CBF-QP (``method``)."""

    method: str = _f("ppo", doc="ppo: stable-baselines3 PPO (cavftc.training.ppo_trainer); cloning: behaviour cloning "
                     "of the CBF-QP with DAgger (cavftc.training.behaviour_cloning)", choices=("ppo", "cloning"))
    seed: int = _f(0, 0, 2**31 - 1, "", "root seed of the scenarios, the faults and the network")
    speedup: float = _f(5.0, 0.0, 1000.0, "m", "d_+ of the action map: the most the policy may move a set-point "
                        "ahead of r* (cavftc.controllers.learned; it brakes by a fraction of r*_p - p)")
    ttc_weight: float = _f(0.0, 0.0, 1e6, "1/s", "weight of the closing-in penalty of the learner's reward "
                           "(cavftc.training.sb3_vec_env; 0: the env's reward alone)")
    ttc_horizon: float = _f(3.0, 0.01, 60.0, "s", "time to collision below which the closing-in penalty starts")
    ttc_distance: float = _f(3.0, 0.1, 50.0, "m", "centre distance that counts as a collision for that penalty")
    brake_decel: float | None = _f(None, 0.01, 100.0, "m/s^2", "deceleration of a full brake of the action map "
                                   "(null: the set-point onto the car)")
    horizon_terminal: bool = _f(False, doc="report the end at the horizon as a termination (no value "
                                "bootstrap): the horizon is part of the task (cavftc.training.sb3_vec_env)")
    deadzone: float = _f(0.5, 0.0, 0.999, "", "d_0 of the action map: outputs in [-d_0, 0] keep the nominal set-point")
    total_timesteps: int = _f(2_000_000, 1, 10**10, "", "samples to train on (slots x steps, padding included)")
    num_envs: int = _f(64, 1, 65536, "", "scenarios stepped together (sub-environments: num_envs x n_max)")
    scenario_pool: int = _f(512, 0, 10**6, "", "scenarios built once and reused with fresh keys (0: a new "
                            "scenario every episode)")
    checkpoint_minutes: float = _f(3.0, 0.0, 1e4, "min", "time between checkpoints (0: every rollout)")
    eval_every: int = _f(200_000, 1, 10**10, "", "samples between evaluations on the held-out seeds")
    eval_episodes: int = _f(24, 1, 10_000, "", "held-out episodes per evaluation")
    eval_seed: int = _f(1_000_000, 0, 2**31 - 1, "", "first held-out seed (rollout seeds eval_seed, +1, ...)")
    env: Mapping = field(default_factory=dict, metadata={"doc": "overrides of the env's CAVConfig"})
    ppo: PPOConfig = field(default_factory=PPOConfig)
    cloning: CloningConfig = field(default_factory=CloningConfig)
    fault_mix: FaultMix = field(default_factory=FaultMix)

    def __post_init__(self) -> None:
        b = self.brake_decel
        if b is not None and (isinstance(b, bool) or not isinstance(b, (int, float))):
            raise ValueError(f"brake_decel: expected null or a number [m/s^2], got {b!r}")
        super().__post_init__()  # the scalar fields: types and ranges
        if not isinstance(self.env, Mapping):
            raise ValueError(f"env: expected a mapping of CAVConfig overrides, got {type(self.env).__name__}")
        if not isinstance(self.ppo, PPOConfig):
            raise ValueError(f"ppo: expected a PPOConfig or a mapping, got {self.ppo!r}")
        if not isinstance(self.cloning, CloningConfig):
            raise ValueError(f"cloning: expected a CloningConfig or a mapping, got {self.cloning!r}")
        if not isinstance(self.fault_mix, FaultMix):
            raise ValueError(f"fault_mix: expected a FaultMix or a mapping, got {self.fault_mix!r}")
        try:
            object.__setattr__(self, "_cav", CAVConfig.from_dict(dict(self.env)))
        except ValueError as exc:
            raise ValueError(f"env.{exc}") from None

    @property
    def cav_config(self) -> CAVConfig:
        """The env's validated :class:`CAVConfig` (defaults plus ``env``)."""
        return self._cav

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        if not isinstance(data, Mapping):
            raise ValueError(f"train config: expected a mapping, got {type(data).__name__}")
        data = dict(data)
        if "ppo" in data:
            data["ppo"] = _build(PPOConfig, data["ppo"], "ppo.")
        if "cloning" in data:
            data["cloning"] = _build(CloningConfig, data["cloning"], "cloning.")
        if "fault_mix" in data:
            mix = data["fault_mix"]
            if not isinstance(mix, Mapping) or set(mix) - {"weights", "onset_min", "onset_max"}:
                raise ValueError("fault_mix: expected a mapping with keys among ['onset_max', 'onset_min', "
                                 f"'weights'], got {mix!r}")
            mix = dict(mix)
            if "weights" in mix:
                mix["weights"] = tuple(mix["weights"])
            try:
                data["fault_mix"] = FaultMix(**mix)
            except TypeError as exc:
                raise ValueError(f"fault_mix: {exc}") from None
        return _build(cls, data, "")

    @classmethod
    def from_yaml(cls, path: str | Path) -> TrainConfig:
        import yaml

        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the training config: {exc}") from exc
        data = yaml.load(text, Loader=_yaml_loader()) or {}
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["env"] = dict(self.env)
        return json.loads(json.dumps(d))
