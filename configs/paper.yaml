# The paper's example (Sec. VI): 10 identical CAVs on the approaches at t = 0,
# [T1, T2] = [0, 100] s, dt = 0.01 s, delta = 1.8 m, M = 30 mph, one small actuator fault.
dt: 0.01
decision_dt: 0.1
horizon: 100.0
delta: 1.8
speed_limit: 13.4112
demand:
  mode: batch
  n_min: 10
  n_max: 10
faults:
  - vehicle: 1
    onset: 5.0
    kind: bias
    magnitude: -0.5
