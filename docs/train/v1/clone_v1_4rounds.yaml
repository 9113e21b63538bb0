# the experiment of docs/learned.md (not a preset): configs/train/cloning.yaml with the student reading the
# observation of cavftc_v1 (env.observation_version 1) and 4 DAgger rounds instead of 2
# cavftc train --config docs/train/v1/clone_v1_4rounds.yaml --out out/clone_v1
method: cloning
seed: 20261222          # root seed of the demonstration episodes and the fit, fixed before any tuning
speedup: 5.0            # d_+ [m] of the action map
deadzone: 0.3           # d_0 of the action map
env:
  horizon: 40.0
  max_delta_r: 1000.0
  observation_version: 1
cloning:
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
fault_mix:
  weights: [0.2, 0.3, 0.15, 0.15, 0.2]   # none, small, large_bias, loss, stop
  onset_min: 1.0
  onset_max: 15.0
