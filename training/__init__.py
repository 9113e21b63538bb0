"""Training of learned controllers (PPO with stable-baselines3 over the batched core).

Empty for now: the PPO agent is a later issue. The ``rl`` extra (torch, stable-baselines3)
is declared for it in pyproject.toml.
"""
