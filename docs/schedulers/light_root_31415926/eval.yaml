# second root seed, never looked at: the fixed-time light's two heaviest points of the schedulers preset
description: "fixed-time light on root 31415926: the two heaviest demand points, ours and SUMO's"
base: ../../../configs/reproduce.yaml
overrides:
  dt: 0.1
  horizon: 1440.0
  warmup: 240.0
  demand: {mode: poisson, rate: 0.05, n_max: 1000}
controllers: [nominal]
baseline: nominal
seeds: 10
root_seed: 31415926
plants: [kernel, sumo]
metrics: [throughput_veh_per_min, delay_s_per_veh, insertion_wait_s_per_veh, queue_veh, stops_per_veh]
scenarios:
  - name: fixed_time
    fault: none
    overrides: {scheduler: {kind: fixed_time}}
    vary: {parameter: demand.rate, values: [0.1, 0.14]}
