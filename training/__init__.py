"""Training of learned controllers: PPO (stable-baselines3) over the vectorised view.

:mod:`cavftc.training.sb3_vec_env` (the SB3 ``VecEnv`` adapter), :mod:`cavftc.training.fault_mix` (the fault
curriculum), :mod:`cavftc.training.train_config` (the validated config, YAML in ``configs/train/``) and
:mod:`cavftc.training.ppo_trainer` (``cavftc train``: checkpoints, exact resume, held-out evaluation,
export to :class:`cavftc.controllers.learned.LearnedPolicy`).  Needs the ``rl`` extra.
"""
