"""PPO (stable-baselines3) learning the set-point law h(X_j) of (18) over the batched simulator.

``train(config, out)`` runs :class:`stable_baselines3.PPO` with one MLP shared by every vehicle
(:class:`cavftc.training.sb3_vec_env.SlotVecEnv` over :class:`cavenv.vector_env.CAVFTCVectorEnv`,
faults drawn per episode from :class:`cavftc.training.fault_mix.FaultMix`), the actor started from
``ppo.init_policy`` when given (with ``cloning``, the run first clones the CBF-QP by its ``cloning`` group,
:func:`cloning_stage`, and starts from that clone), and writes to ``out``:

* ``cloning/``: that first stage (:func:`cavftc.training.behaviour_cloning.train_cloning`: its rounds'
  demonstrations, which a rerun after an interruption reuses, ``policy.npz``, its own learning curve);

* ``checkpoint/``: the model (``model.zip``: weights and optimiser) and ``state.npz`` (the
  vector env, the slots' episode counters, the last observations, torch's and numpy's global
  random states (SB3 draws its minibatches from the latter) and the step count), written
  every ``checkpoint_minutes`` at the start of a rollout, atomically (a new directory renamed
  over the old one).  ``train(..., resume=True)`` continues from it
  and ends with the same parameters as an uninterrupted run with the same seed (tested);
* ``policy_last.npz`` and ``policy_best.npz``: the deterministic policy as a
  :class:`cavftc.controllers.learned.LearnedPolicy` (numpy, no pickle); best = fewest collisions, then
  highest mean J-reward, over ``eval_episodes`` held-out rollouts (seeds ``eval_seed`` ...) drawn
  with the same fault mix from seeds the training never uses;
* ``evaluations.csv`` (samples, wall time, collisions, mean reward, mean J), ``reference.json``
  (the nominal controller, the collaborative FTC and the CBF-QP on the same held-out episodes),
  ``learning_curve.png``
  (:mod:`cavftc.training.learning_curve`), ``progress.json``
  (samples, wall time, the time share spent in the environment, the padding share) and SB3's
  log (``sb3_log_from_<samples>/progress.csv``, TensorBoard files too when the ``tensorboard``
  package is installed).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from cavenv.atomic_io import write_json
from cavenv.observations import obs_dim
from cavenv.vector_env import CAVFTCVectorEnv
from cavftc.controllers.learned import ActionMap, LearnedPolicy

from .learning_curve import evaluate, plot_learning_curve, read_evaluations, write_evaluations, write_references
from .sb3_vec_env import SlotVecEnv
from .train_config import TrainConfig

_SLOT_ARRAYS = ("_alive", "_ahead", "_speed", "_ret", "_len")
CLONING = "cloning"  # ppo.init_policy of a run that clones the CBF-QP first, and the sub-folder it clones into


@dataclass(frozen=True)
class TrainResult:
    """What a run did: ``samples`` trained on, ``seconds`` of wall time, ``env_share`` of it in
    the environment, ``padded_share`` of padding samples, and the output paths."""

    samples: int
    seconds: float
    env_share: float
    padded_share: float
    best: Path
    last: Path


def _actor_layers(model) -> list:
    import torch

    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    return layers + [model.policy.action_net]


def export_policy(model, cfg: TrainConfig, samples: int, out: str | Path | None = None) -> LearnedPolicy:
    """The deterministic actor of an SB3 PPO ``model`` as a numpy :class:`LearnedPolicy` (``out``: the run's
    folder, where ``ppo.init_policy: cloning`` finds its start)."""
    weights = [(m.weight.detach().cpu().numpy().copy(), m.bias.detach().cpu().numpy().copy())
               for m in _actor_layers(model)]
    vec: SlotVecEnv = model.get_env()
    v = cfg.cav_config.observation_version
    meta = {"trainer": "stable-baselines3 PPO", "seed": cfg.seed, "samples": int(samples),
            "action_map": asdict(vec.action_map), "observation_version": v,
            "train_config": cfg.to_dict(), "obs_dim": int(vec.observation_space.shape[0])}
    init = initial_policy(cfg, out)
    if init is not None:
        meta["ahead_scale"] = init.ahead_scale
    return LearnedPolicy(weights, vec.scale.astype(np.float64), meta)


def cloning_stage(cfg: TrainConfig) -> TrainConfig:
    """The behaviour-cloning run that ``ppo.init_policy: cloning`` puts before PPO: the same config with
    ``method: cloning`` and the seed ``cloning.seed`` (the run's seed when null)."""
    seed = cfg.seed if cfg.cloning.seed is None else cfg.cloning.seed
    return replace(cfg, method="cloning", seed=seed)


def cloned_start(out: str | Path) -> Path:
    """Where a run into ``out`` with ``ppo.init_policy: cloning`` keeps its clone (``out/cloning``, the
    folder of :func:`cavftc.training.behaviour_cloning.train_cloning`) and the policy PPO starts from."""
    return Path(out) / CLONING / "policy.npz"


def initial_policy(cfg: TrainConfig, out: str | Path | None = None) -> LearnedPolicy | None:
    """The policy ``ppo.init_policy`` that PPO starts from (None without one; for ``cloning`` the clone of
    the run into ``out``, :func:`cloned_start`), checked against the run:
    it must read what the env gives its agents (observation of the env's version and the presence
    flag, no controller-side route features), with the run's hidden widths and action map.  Its
    weights start the actor (:func:`build_model`), its scales divide the learner's observations
    (:class:`SlotVecEnv`), and its ``ahead_scale`` is kept by the exported policy."""
    path = cfg.ppo.init_policy
    if not path:
        return None
    if path == CLONING:
        if out is None:
            raise ValueError("ppo.init_policy: 'cloning' starts from the clone in the run's folder; none was given")
        path = cloned_start(out)
    try:
        pol = LearnedPolicy.load(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"ppo.init_policy: {exc}") from None
    cav = cfg.cav_config
    widths = [W.shape[0] for W, _ in pol.weights[:-1]]
    problems = []
    if pol.route_features:
        problems.append("it reads the controller-side route features, which the env does not give its agents "
                        "(clone with env.observation_version 1)")
    if pol.observation_version != cav.observation_version:
        problems.append(f"observation version {pol.observation_version}, the env's is {cav.observation_version}")
    if len(pol.scale) != obs_dim(cav) + 1:
        problems.append(f"{len(pol.scale)} inputs, the env gives {obs_dim(cav) + 1}")
    if widths != list(cfg.ppo.hidden):
        problems.append(f"hidden widths {widths}, ppo.hidden is {list(cfg.ppo.hidden)}")
    if pol.action_map != ActionMap(cfg.speedup, cfg.deadzone, cfg.brake_decel):
        problems.append(f"action map {asdict(pol.action_map)}, the run's is speedup {cfg.speedup}, deadzone "
                        f"{cfg.deadzone}, brake_decel {cfg.brake_decel}")
    if problems:
        raise ValueError(f"ppo.init_policy: {path}: " + "; ".join(problems))
    return pol


def _make(cfg: TrainConfig, out: str | Path | None) -> SlotVecEnv:
    venv = CAVFTCVectorEnv(cfg.num_envs, cfg.cav_config, seed=cfg.seed,
                           scenario_pool=cfg.scenario_pool or None, normalize_actions=False,
                           scenario_hook=cfg.fault_mix)
    action_map = ActionMap(cfg.speedup, cfg.deadzone, cfg.brake_decel)
    init = initial_policy(cfg, out)
    return SlotVecEnv(venv, action_map, cfg.ttc_weight, cfg.ttc_horizon, cfg.ttc_distance, cfg.horizon_terminal,
                      scale=None if init is None else init.scale)


def build_model(cfg: TrainConfig, out: str | Path | None = None):
    """A fresh SB3 PPO of ``cfg`` (seeded) over a fresh :class:`SlotVecEnv`: ``(model, vec)`` (``out``: the
    run's folder, as :func:`export_policy`)."""
    import torch
    from stable_baselines3 import PPO

    torch.manual_seed(cfg.seed)
    vec = _make(cfg, out)
    vec.seed(cfg.seed)
    p = cfg.ppo
    model = PPO("MlpPolicy", vec, learning_rate=p.learning_rate, n_steps=p.n_steps, batch_size=p.batch_size,
                n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
                ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm,
                normalize_advantage=p.normalize_advantage, seed=cfg.seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": list(p.hidden), "vf": list(p.hidden)},
                               "activation_fn": torch.nn.Tanh, "log_std_init": p.log_std_init})
    init = initial_policy(cfg, out)
    if init is not None:  # the actor starts as that policy (the value net and log std as PPO's own)
        with torch.no_grad():
            for m, (W, b) in zip(_actor_layers(model), init.weights, strict=True):
                m.weight.copy_(torch.as_tensor(W, dtype=m.weight.dtype))
                m.bias.copy_(torch.as_tensor(b, dtype=m.bias.dtype))
    return model, vec


def single_threaded() -> None:
    """One thread each for torch and numba: on 2 cores their thread pools spinning against each
    other (or against another process) made a rollout + update 40 times slower (12.7 s against
    0.32 s measured)."""
    import numba
    import torch

    torch.set_num_threads(1)
    numba.set_num_threads(1)


def _save_checkpoint(model, vec: SlotVecEnv, folder: Path) -> None:
    """Everything an exact resume needs, into ``folder`` (written beside it and renamed)."""
    import torch

    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    arrays = {f"venv.{name}": value for name, value in vec.venv.get_state().items()}
    arrays.update({f"slot.{name}": getattr(vec, name) for name in _SLOT_ARRAYS})
    arrays["slot.counts"] = np.array([vec.samples, vec.padded])
    arrays["model.last_obs"] = model._last_obs
    arrays["model.last_episode_starts"] = model._last_episode_starts
    arrays["model.counts"] = np.array([model.num_timesteps, model._n_updates])
    arrays["torch.rng"] = torch.get_rng_state().numpy()
    _, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 (SB3 shuffles with numpy's global RNG)
    arrays["numpy.rng_keys"], arrays["numpy.rng_rest"] = keys, np.array([pos, has_gauss, gauss])
    with open(tmp / "state.npz", "wb") as fh:
        np.savez(fh, **arrays)
    old = folder.with_name(folder.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)


def _load_checkpoint(folder: Path, cfg: TrainConfig, out: Path):
    import torch
    from stable_baselines3 import PPO

    vec = _make(cfg, out)
    model = PPO.load(folder / "model.zip", env=vec, device="cpu")
    with np.load(folder / "state.npz", allow_pickle=False) as z:
        vec.venv.set_state({name.removeprefix("venv."): z[name] for name in z.files if name.startswith("venv.")})
        for name in _SLOT_ARRAYS:
            setattr(vec, name, z[f"slot.{name}"].copy())
        vec.samples, vec.padded = (int(c) for c in z["slot.counts"])
        model._last_obs = z["model.last_obs"].copy()
        model._last_episode_starts = z["model.last_episode_starts"].copy()
        model.num_timesteps, model._n_updates = (int(c) for c in z["model.counts"])
        torch.set_rng_state(torch.from_numpy(z["torch.rng"].copy()))
        pos, has_gauss, gauss = z["numpy.rng_rest"]
        np.random.set_state(("MT19937", z["numpy.rng_keys"].copy(), int(pos), int(has_gauss),  # noqa: NPY002
                             float(gauss)))
    return model, vec


def train(cfg: TrainConfig, out: str | Path, resume: bool = False, progress: bool = True,
          stop_after: int | None = None) -> TrainResult:
    """Train (or, with ``resume``, continue) a run into ``out`` (module docstring).

    :param stop_after: stop at the first rollout boundary at or after this many samples, with
        a checkpoint, as if the run had been killed there (for tests and time-sliced runs).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    single_threaded()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint"
    cfg_file = out / "train_config.json"
    if resume:
        if not (ckpt / "model.zip").exists():
            raise ValueError(f"--resume: {ckpt} holds no checkpoint; run without --resume first")
        saved = json.loads(cfg_file.read_text())
        if saved != cfg.to_dict():
            raise ValueError(f"--resume: the config differs from the one {out} was trained with ({cfg_file})")
        model, vec = _load_checkpoint(ckpt, cfg, out)
        evals = read_evaluations(out)
    else:
        if (ckpt / "model.zip").exists():
            raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        write_json(cfg_file, cfg.to_dict())
        if cfg.ppo.init_policy == CLONING:  # the first stage; a rerun reuses its rounds' demonstrations
            from .behaviour_cloning import train_cloning

            train_cloning(cloning_stage(cfg), out / CLONING, progress=progress)
            # its references are this run's: the held-out episodes depend on neither the seed nor the method
            shutil.copyfile(out / CLONING / "reference.json", out / "reference.json")
        else:
            write_references(out, cfg)  # nominal, FTC and CBF-QP on the held-out episodes, for the figure
        model, vec = build_model(cfg, out)
        evals = []
    best = {"key": None}
    for row in evals:
        key = (-row["collisions"], row["mean_J_reward"])
        if best["key"] is None or key > best["key"]:
            best["key"] = key

    class Loop(BaseCallback):
        """Progress bar, checkpoints and evaluations at rollout boundaries."""

        def __init__(self):
            super().__init__()
            self.t_ckpt = time.perf_counter()
            self.first = True
            self.bar = None
            self.next_eval = (model.num_timesteps // cfg.eval_every + 1) * cfg.eval_every

        def _on_training_start(self) -> None:
            if progress:
                from tqdm import tqdm

                self.bar = tqdm(total=cfg.total_timesteps, initial=model.num_timesteps, unit="sample",
                                unit_scale=True, desc="PPO")

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            if self.bar is not None:
                self.bar.n = model.num_timesteps
                self.bar.set_postfix(padding=f"{vec.padded_share:.0%}",
                                     env=f"{(env0 + vec.env_seconds) / max(wall(), 1e-9):.0%}")
                self.bar.refresh()
            if not self.first and time.perf_counter() - self.t_ckpt >= 60.0 * cfg.checkpoint_minutes:
                _save_checkpoint(model, vec, ckpt)
                write_progress()
                self.t_ckpt = time.perf_counter()
            self.first = False
            if model.num_timesteps >= self.next_eval:
                self.next_eval += cfg.eval_every
                _evaluate_and_keep(model.num_timesteps)

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.n = model.num_timesteps
                self.bar.close()

    t0 = time.perf_counter()
    before = _read_progress(out) if resume else {}
    wall0, env0 = before.get("seconds", 0.0), before.get("env_seconds", 0.0)

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    def write_progress() -> dict:
        prog = {"samples": int(model.num_timesteps), "seconds": wall(), "env_seconds": env0 + vec.env_seconds,
                "padded_share": vec.padded_share}
        prog["env_share"] = prog["env_seconds"] / max(prog["seconds"], 1e-9)
        write_json(out / "progress.json", prog)
        return prog

    def _evaluate_and_keep(samples: int) -> None:
        policy = export_policy(model, cfg, samples, out)
        row = {"samples": samples, "seconds": round(wall(), 1), **evaluate(policy, cfg)}
        evals.append(row)
        write_evaluations(out, evals)
        plot_learning_curve(out)
        key = (-row["collisions"], row["mean_J_reward"])
        if best["key"] is None or key > best["key"]:
            best["key"] = key
            policy.save(out / "policy_best.npz")

    from stable_baselines3.common.logger import configure

    # SB3's own log (the learning curve: ep_rew_mean, losses) as CSV, and TensorBoard if installed;
    # a resumed session writes a log of its own (SB3's CSV writer starts its file afresh)
    formats = ["csv"] + (["tensorboard"] if _has_tensorboard() else [])
    model.set_logger(configure(str(out / f"sb3_log_from_{model.num_timesteps}"), formats))
    end = cfg.total_timesteps if stop_after is None else min(cfg.total_timesteps, int(stop_after))
    if end > model.num_timesteps:
        model.learn(end - model.num_timesteps, callback=Loop(), reset_num_timesteps=not resume, progress_bar=False)
    _save_checkpoint(model, vec, ckpt)
    if model.num_timesteps < cfg.total_timesteps:  # stopped early: resume later
        prog = write_progress()
        return TrainResult(int(model.num_timesteps), prog["seconds"], prog["env_share"], vec.padded_share,
                           out / "policy_best.npz", out / "policy_last.npz")
    _evaluate_and_keep(model.num_timesteps)
    last = export_policy(model, cfg, model.num_timesteps, out).save(out / "policy_last.npz")
    prog = write_progress()
    return TrainResult(int(model.num_timesteps), prog["seconds"], prog["env_share"], vec.padded_share,
                       out / "policy_best.npz", last)


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def _read_progress(out: Path) -> dict:
    f = out / "progress.json"
    return json.loads(f.read_text()) if f.exists() else {}
