# The learned set-point law h(X_j) of (18) by behaviour cloning of the CBF-QP with DAgger
# (training/behaviour_cloning.py; README, "Learned baseline").
# cavftc train --config configs/train/cloning.yaml --out out/clone
method: cloning
seed: 20261222          # root seed of the demonstration episodes and the fit, fixed before any tuning
speedup: 5.0            # d_+ [m] of the action map
deadzone: 0.3           # d_0 of the action map
env:
  horizon: 40.0
  max_delta_r: 1000.0   # room for braking to a standstill: Delta r_p down to -(r*_p - p)
cloning:
  teacher_episodes: 400
  dagger_rounds: 2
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
