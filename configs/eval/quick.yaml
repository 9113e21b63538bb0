# `cavftc eval` quick preset (scripts/run.sh): the reproduction plant (configs/reproduce.yaml: 10 CAVs,
# slow loop k_p = 0.25 1/s^2, k_d = 1 1/s) over 50 s, fault-free, a bias family from the paper's small
# fault to a large one, and an accident (`stop`); no FTC, local accommodation, the collaborative FTC
# and the CBF-QP safety filter on 8 common seeds, beside the oracle_brake bound of the collisions physics makes
# unavoidable (200 episodes).  Throughput and delay per scheduler need steady state (a warm-up and
# twenty minutes of traffic, configs/eval/schedulers.yaml), which a quick run cannot give.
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
