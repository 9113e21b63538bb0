# `cavftc eval --config configs/eval/highway.yaml --out out/highway --workers 2`: the same scenarios, seeds
# and controllers on our plant and on highway-env's kinematic-bicycle vehicles (cavenv/highway_bridge.py,
# extra `highway`), side by side: rows `<scenario>` are ours, rows `<scenario>@highway` highway-env's.  The
# plant, horizon and seeds are those of configs/eval/compare.yaml (the paper's defaults, 40 s, room to brake
# to a standstill; root seed 20261217, which no tuning used), so the kernel rows are compare's cells.  Small
# faults (a bias of -0.6 m/s^2) and large ones (a bias of -4, a 90 % loss of effectiveness, a stop), and no
# fault, where every collision is the model mismatch's.  The bridge models the ideal channel without noise
# (the defaults here).  oracle_brake gives the collisions no controller avoided on each plant.
description: "our plant vs highway-env's vehicles, held-out seeds, 40 s"
overrides:
  horizon: 40.0
  max_delta_r: 1000.0
plants: [kernel, highway]
controllers: [nominal, ftc, cbf_qp, learned, oracle_brake]
baseline: nominal
seeds: 32
root_seed: 20261217
metrics: [min_distance_m, mean_speed_ratio, J, energy_per_vehicle_kJ, false_alarms, detection_delay_s,
          collisions_highway_env, max_lateral_m]
scenarios:
  - name: fault_free
    fault: none
  - name: small_bias
    fault: {vehicle: 2, onset: 5.0, kind: bias, magnitude: -0.6}
  - name: large_bias
    fault: {vehicle: 2, onset: 5.0, kind: bias, magnitude: -4.0}
  - name: loss_of_effectiveness
    fault: {vehicle: 2, onset: 5.0, kind: loss_of_effectiveness, magnitude: 0.9}
  - name: stop
    fault: {vehicle: 2, onset: 5.0, kind: stop}
