# `cavftc eval --config configs/eval/compare.yaml --out out/compare --workers 2`: the learned policies
# against the nominal controller, the collaborative FTC and the CBF-QP filter, on the plant they were trained on
# (configs/train/*.yaml's env: the paper's defaults, 40 s, room to brake to a standstill), on seeds drawn from
# a root seed no training used.  learned: controllers/policies/cloned_default.npz (configs/train/cloning.yaml,
# behaviour cloning of the CBF-QP; its episodes come from SeedSequence((20261222, round, episode)));
# learned_shielded: the same under the CBF-QP filter; learned_ppo: controllers/policies/ppo_default.npz
# (configs/train/default.yaml: a clone of the CBF-QP on cavftc_v1's observation, episodes from
# SeedSequence((20261222, round, episode)), then PPO from it, SeedSequence((20261225, row, episode)) streams;
# evaluations on rollout seeds 1,000,000 ...).  (a) small faults, where the linear theta-law (17) applies, and
# (b) large faults: an accident (`stop`), a large bias, a near-total loss of effectiveness; then (c) large faults
# on other vehicles and onsets, under Poisson demand and over a lossy, delayed channel.
# learned_ppo_*: its ablations, each without one part (configs/train/ablation_*.yaml).
description: "learned policy vs nominal / FTC / CBF-QP, held-out seeds, 40 s"
overrides:
  horizon: 40.0
  max_delta_r: 1000.0
controllers: [nominal, ftc, cbf_qp, learned, learned_shielded, learned_ppo, oracle_brake, learned_ppo_no_cloning,
              learned_ppo_equal_blame, learned_ppo_no_route_features]  # oracle_brake: the unavoidable collisions
baseline: nominal
seeds: 32
root_seed: 20261217
metrics: [delta_violation_s, min_distance_m, mean_speed_ratio, J, energy_per_vehicle_kJ, governor_s, limit_s]
scenarios:
  - name: small_bias
    fault: {vehicle: 2, onset: 5.0, kind: bias, magnitude: -0.6}
    vary: {parameter: fault.magnitude, values: [-0.3, -0.6, -1.0]}
  - name: large_bias
    fault: {vehicle: 2, onset: 5.0, kind: bias, magnitude: -4.0}
  - name: loss_of_effectiveness
    fault: {vehicle: 2, onset: 5.0, kind: loss_of_effectiveness, magnitude: 0.9}
  - name: stop
    fault: {vehicle: 2, onset: 5.0, kind: stop}
  # the learned-policy issue's extension: large faults on other vehicles and onsets, Poisson demand, a lossy channel
  - name: stop_v6_12s
    fault: {vehicle: 6, onset: 12.0, kind: stop}
  - name: bias-5_v7_9s
    fault: {vehicle: 7, onset: 9.0, kind: bias, magnitude: -5.0}
  - name: bias-3_v4_14s
    fault: {vehicle: 4, onset: 14.0, kind: bias, magnitude: -3.0}
  - name: loss1.0_v5_8s
    fault: {vehicle: 5, onset: 8.0, kind: loss_of_effectiveness, magnitude: 1.0}
  - name: loss0.8_v3_11s
    fault: {vehicle: 3, onset: 11.0, kind: loss_of_effectiveness, magnitude: 0.8}
  - name: stop_poisson
    fault: {vehicle: 3, onset: 25.0, kind: stop}
    overrides: {demand: {mode: poisson, rate: 0.2, n_max: 16}}
  - name: stop_lossy
    fault: {vehicle: 2, onset: 5.0, kind: stop}
    overrides: {channel: {drop_model: gilbert_elliott, drop_rate: 0.2, delay: 0.05}}
