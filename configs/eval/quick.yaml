# `cavftc eval` quick preset (scripts/run.sh): the reproduction plant (configs/reproduce.yaml: 10 CAVs,
# slow loop k_p = 0.25 1/s^2, k_d = 1 1/s) over 50 s, fault-free, a bias family from the paper's small
# fault to a large one, and an accident (`stop`); no FTC, local accommodation, the collaborative FTC
# and the CBF-QP safety filter on 8 common seeds, beside the oracle_brake bound of the collisions physics makes
# unavoidable (200 episodes); and the throughput-delay curve of the
# FCFS reservation against a fixed-time light and an all-way stop over Poisson demand rates (fault-free,
# 120 s, the nominal controller alone: 72 episodes).
description: "quick eval: reproduction plant, 50 s, 8 seeds"
base: ../reproduce.yaml
overrides:
  horizon: 50.0
  max_delta_r: 1000.0   # room to brake to a standstill (the CBF-QP needs it; README)
controllers: [nominal, local, ftc, cbf_qp, oracle_brake]  # oracle_brake: the unavoidable collisions
baseline: nominal
seeds: 8
root_seed: 20261215
metrics: [delta_violation_s, min_distance_m, mean_speed_ratio, J, energy_per_vehicle_kJ, throughput_veh_per_min,
          delay_s_per_veh]
scenarios:
  - name: fault_free
    fault: none
  - name: bias
    fault: {vehicle: 8, onset: 5.0, kind: bias, magnitude: -0.9}
    vary: {parameter: fault.magnitude, values: [-0.9, -2.0, -4.0]}
  - name: stop
    fault: {vehicle: 8, onset: 5.0, kind: stop}
  - name: fcfs
    fault: none
    controllers: [nominal]
    overrides: {horizon: 120.0, demand: {mode: poisson, rate: 0.1, n_max: 60}, scheduler: {kind: fcfs}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15]}
  - name: fixed_time
    fault: none
    controllers: [nominal]
    overrides: {horizon: 120.0, demand: {mode: poisson, rate: 0.1, n_max: 60}, scheduler: {kind: fixed_time}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15]}
  - name: all_way_stop
    fault: none
    controllers: [nominal]
    overrides: {horizon: 120.0, demand: {mode: poisson, rate: 0.1, n_max: 60}, scheduler: {kind: all_way_stop}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15]}
curves:
  - name: throughput_delay
    x: throughput_veh_per_min
    y: delay_s_per_veh
    families: [fcfs, fixed_time, all_way_stop]
    controllers: [nominal]
