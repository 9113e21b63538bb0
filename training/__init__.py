"""Training of learned controllers: PPO (stable-baselines3) over the vectorised view.

:mod:`training.sb3_vec_env` (the SB3 ``VecEnv`` adapter), :mod:`training.fault_mix` (the fault
curriculum), :mod:`training.train_config` (the validated config, YAML in ``configs/train/``) and
:mod:`training.ppo_trainer` (``cavftc train``: checkpoints, exact resume, held-out evaluation,
export to :class:`controllers.learned.LearnedPolicy`).  Needs the ``rl`` extra.
"""
