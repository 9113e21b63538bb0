# `cavftc eval` full preset (not run in tests): 35 scenarios x 7 controllers x 200 seeds = 49,000
# episodes, roughly 6.5-8 h on 2 cores: meant for a Ray cluster (--backend ray --address ...), and
# resumable (rerun the same command after an interruption).  The reproduction plant over the
# paper's 100 s, every controller, 200 common seeds, and families over fault magnitude, onset,
# demand rate, packet drop rate and delay, besides single scenarios of every fault kind.  Delay and
# capacity of the schedulers need steady state (a warm-up and ten signal cycles, not 100 s): the
# `schedulers` preset.
description: "full eval: reproduction plant, 100 s, 200 seeds"
base: ../reproduce.yaml
overrides:
  max_delta_r: 1000.0   # room to brake to a standstill (the CBF-QP needs it; README)
controllers: [nominal, local, fixed_theta, ftc_paper, ftc, oracle_ftc, cbf_qp]
baseline: nominal
seeds: 200
root_seed: 20261216
metrics: [delta_violation_s, min_distance_m, mean_speed_ratio, J, energy_per_vehicle_kJ, governor_s, limit_s,
          false_alarms, detection_delay_s, throughput_veh_per_min, delay_s_per_veh, stops_per_veh, ttc_min_s]
scenarios:
  - name: fault_free
    fault: none
  - name: bias
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    vary: {parameter: fault.magnitude, values: [-0.3, -0.6, -0.9, -1.5, -2.0, -3.0, -4.0]}
  - name: positive_bias
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: 0.5}
  - name: ramp
    fault: {vehicle: 8, onset: 5.0, kind: ramp, magnitude: -1.5, duration: 5.0}
  - name: loss_of_effectiveness
    fault: {vehicle: 8, onset: 5.0, kind: loss_of_effectiveness, magnitude: 0.8}
  - name: stop
    fault: {vehicle: 8, onset: 5.0, kind: stop}
  - name: onset
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    vary: {parameter: fault.onset, values: [2.0, 5.0, 10.0, 15.0]}
  - name: poisson_fault_free
    fault: none
    overrides: {demand: {mode: poisson, n_max: 40, rate: 0.1}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15, 0.2]}
  - name: poisson_bias
    fault: {vehicle: 3, onset: 30.0, kind: bias, magnitude: -0.9}
    overrides: {demand: {mode: poisson, n_max: 40, rate: 0.1}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15, 0.2]}
  - name: drops
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    overrides:
      channel: {drop_model: bernoulli, drop_rate: 0.1, beacon_period: 0.1}
      noise: {process_accel: 0.02, position: 0.01, speed: 0.01}
      diagnosis: {threshold: 0.2}
    vary: {parameter: channel.drop_rate, values: [0.0, 0.1, 0.2, 0.3, 0.5]}
  - name: delay
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    overrides:
      channel: {drop_model: bernoulli, drop_rate: 0.05, beacon_period: 0.1}
      noise: {process_accel: 0.02, position: 0.01, speed: 0.01}
      diagnosis: {threshold: 0.2}
    vary: {parameter: channel.delay, values: [0.0, 0.05, 0.1, 0.2, 0.3]}
  - name: kalman
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    overrides:
      channel: {drop_model: bernoulli, drop_rate: 0.1, beacon_period: 0.1}
      noise: {process_accel: 0.02, position: 0.01, speed: 0.01}
      diagnosis: {estimator: kalman, threshold: 0.2}
