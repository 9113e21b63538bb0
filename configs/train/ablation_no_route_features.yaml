# Ablation of default.yaml without route features (docs/learned.md): the same clone-then-PPO run on the
# observation of cavftc_v0.
# cavftc train --config configs/train/ablation_no_route_features.yaml --out out/ablation_no_route_features
# (controller learned_ppo_no_route_features ships its result)
seed: 20261225          # root seed of the PPO stage, fixed before its run
speedup: 5.0            # d_+ [m]: the policy may move its set-point up to 5 m ahead of r*
deadzone: 0.3           # d_0: outputs in [-0.3, 0] keep r*; below, it brakes by a fraction of r*_p - p
ttc_weight: 1.0         # closing-in penalty [1/s] of the learner's reward (cavftc.training.sb3_vec_env), dense before a crash
ttc_horizon: 3.0        # [s] time to collision below which it starts
ttc_distance: 3.0       # [m] centre distance counted as contact for it
total_timesteps: 20000000  # PPO samples (slots x steps, padding included)
num_envs: 64            # scenarios stepped together: 640 sample streams
scenario_pool: 512      # scenarios built once, reused with fresh noise keys
checkpoint_minutes: 3.0
eval_every: 4000000
eval_episodes: 24
eval_seed: 1000000      # held-out rollout seeds 1000000 ... (training draws from SeedSequence streams)
env:
  horizon: 40.0
  max_delta_r: 1000.0   # room for braking to a standstill: Delta r_p down to -(r*_p - p)
  observation_version: 0  # the ablated part: cavftc_v0, no stopped flags, no route features
  reward:
    collision_penalty: 300.0  # above the cost in (12) of waiting 30 s behind a wreck (about 130)
cloning:                # the first stage (ppo.init_policy: cloning), into <out>/cloning
  seed: 20261222        # root seed of its demonstrations and fit, fixed before any tuning
  route_features: false # the student reads the env's observation alone (not the controller-side features)
  teacher_episodes: 400
  dagger_rounds: 4
  dagger_episodes: 300
  epochs: 30
  batch_size: 4096
  learning_rate: 1.0e-3
  hidden: [64, 64]
  brake_weight: 5.0
  min_brake: 0.01
  fault_scale: 5.0
  workers: 2
  loop_gains: [[1.0, 2.0], [0.25, 1.0]]   # [k_p, k_d]: the paper's loop and the reproduction's slow one, half each
ppo:
  learning_rate: 1.0e-5 # small steps: the clone is already collision-free on most episodes
  n_steps: 128
  batch_size: 16384
  n_epochs: 4
  gamma: 0.999          # per decision step (0.1 s): a 100 s horizon (with 0.99 every run collapsed into stopping)
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  log_std_init: -2.0    # exploration around the clone's actions
  hidden: [64, 64]
  init_policy: cloning  # start the actor from the first stage's clone
fault_mix:
  weights: [0.2, 0.3, 0.15, 0.15, 0.2]   # none, small, large_bias, loss, stop
  onset_min: 1.0
  onset_max: 15.0
