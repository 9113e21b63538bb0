# the schedulers preset's all-way stop past the preset's heaviest point (0.14 veh/s per approach, where
# SUMO's allway_stop junction still served 32.4 of 33.6 veh/min offered), on the preset's root seed:
# the demand at which both all-way stops are saturated, so that their capacities can be compared
description: "all-way stop at 0.18 and 0.22 veh/s per approach, ours and SUMO's allway_stop"
base: ../../../configs/reproduce.yaml
overrides:
  dt: 0.1
  horizon: 1440.0
  warmup: 240.0
  demand: {mode: poisson, rate: 0.05, n_max: 1650}
controllers: [nominal]
baseline: nominal
seeds: 10
root_seed: 20261223
plants: [kernel, sumo]
metrics: [throughput_veh_per_min, delay_s_per_veh, insertion_wait_s_per_veh, queue_veh, stops_per_veh]
scenarios:
  - name: all_way_stop
    fault: none
    overrides: {scheduler: {kind: all_way_stop}}
    vary: {parameter: demand.rate, values: [0.18, 0.22]}
