# the experiment of docs/learned.md (not a preset): PPO from the clone of observation version 1 (clone_v1_4rounds.yaml);
# seed fixed before the run.  cavftc train --config docs/train/v1/ppo_from_clone_v1.yaml --out out/ppo_from_clone_v1
seed: 20261225
speedup: 5.0
deadzone: 0.3
ttc_weight: 1.0
ttc_horizon: 3.0
ttc_distance: 3.0
total_timesteps: 20000000
num_envs: 64
scenario_pool: 512
checkpoint_minutes: 3.0
eval_every: 4000000
eval_episodes: 24
eval_seed: 1000000
env:
  horizon: 40.0
  max_delta_r: 1000.0
  observation_version: 1
  reward:
    collision_penalty: 300.0
ppo:
  learning_rate: 1.0e-5
  n_steps: 128
  batch_size: 16384
  n_epochs: 4
  gamma: 0.999
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  log_std_init: -2.0
  hidden: [64, 64]
  init_policy: out/clone_v1/policy.npz   # the policy of clone_v1_4rounds.yaml (cavftc train --out out/clone_v1)
fault_mix:
  weights: [0.2, 0.3, 0.15, 0.15, 0.2]
  onset_min: 1.0
  onset_max: 15.0
