# `cavftc eval` scheduler preset: throughput and control delay against the Poisson demand, in steady
# state, for the conflict-aware FCFS reservation (the paper's non-signalized intersection), a fixed-time
# light (Webster's cycle) and an all-way stop, on our plant and in Eclipse SUMO on the same arrivals
# (plant `sumo`: the light runs our signal plan, the all-way stop is SUMO's `allway_stop` junction, and
# FCFS, which SUMO has no counterpart of, faces SUMO's priority junction).  Episodes of 1,440 s: a
# warm-up of 240 s (two cycles of the light at its longest, 120 s) and 1,200 s (ten cycles) analysed;
# demand up to and past each scheduler's capacity.  dt = decision_dt = 0.1 s (the plant's step is
# exact; SUMO runs the same step) keeps a recording of ~1,700 vehicle slots at 3 GB.  Fault-free, no
# set-point controller (the fault rows are in compare and safety).
# 17 demand points x 10 seeds x 2 plants = 340 episodes, ~25 min on 2 workers (not run in tests).
description: "schedulers in steady state: throughput and control delay against demand, ours and SUMO's"
base: ../reproduce.yaml
overrides:
  dt: 0.1
  horizon: 1440.0
  warmup: 240.0
  demand: {mode: poisson, rate: 0.05, n_max: 1000}
controllers: [nominal]
baseline: nominal
seeds: 10
root_seed: 20261223
plants: [kernel, sumo]
metrics: [throughput_veh_per_min, delay_s_per_veh, insertion_wait_s_per_veh, queue_veh, stops_per_veh]
scenarios:
  - name: fcfs
    fault: none
    overrides: {scheduler: {kind: fcfs}, demand: {n_max: 1650}}
    vary: {parameter: demand.rate, values: [0.05, 0.1, 0.15, 0.2, 0.25]}
  - name: fixed_time
    fault: none
    overrides: {scheduler: {kind: fixed_time}}
    vary: {parameter: demand.rate, values: [0.02, 0.04, 0.06, 0.08, 0.1, 0.14]}
  - name: all_way_stop
    fault: none
    overrides: {scheduler: {kind: all_way_stop}}
    vary: {parameter: demand.rate, values: [0.02, 0.04, 0.06, 0.08, 0.1, 0.14]}
curves:
  - name: throughput_delay
    x: throughput_veh_per_min
    y: delay_s_per_veh
    families: [fcfs, fixed_time, all_way_stop, fcfs@sumo, fixed_time@sumo, all_way_stop@sumo]
    webster: fixed_time
