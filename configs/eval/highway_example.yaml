# `cavftc eval --config configs/eval/highway_example.yaml --out out/highway_example`: the paper's example
# (configs/reproduce.yaml, its scenario seed 688: 10 CAVs, a -0.9 m/s^2 bias on vehicle 8 at 5 s) with each
# controller on our plant and on highway-env's vehicles (rows `example@highway`).  max_delta_r 1000 m as in
# configs/eval/compare.yaml, so that the CBF-QP and the learned policy have their full range.
description: "the paper's example on our plant and on highway-env's vehicles"
base: ../reproduce.yaml
overrides:
  max_delta_r: 1000.0
plants: [kernel, highway]
controllers: [nominal, ftc, ftc_paper, cbf_qp, learned]
baseline: nominal
seeds: [688]
metrics: [collisions, min_distance_m, delta_violation_s, mean_speed_ratio, J, energy_per_vehicle_kJ, false_alarms,
          detection_delay_s, collisions_highway_env, max_lateral_m]
scenarios:
  - name: example
