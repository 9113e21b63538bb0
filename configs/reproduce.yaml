# The paper's example (Sec. VI) for `cavftc reproduce` (seed 688): 10 CAVs, [0, 100] s,
# dt = 0.01 s, delta = 1.8 m, M = 30 mph, one small actuator fault.  A slow vehicle loop
# (k_p = 0.25 1/s^2, k_d = 1.0 1/s: critically damped, 2 s time constant) lets the fault push
# the faulty CAV ~3.6 m behind its reservation, so that without FTC a healthy CAV runs into it.
dt: 0.01
decision_dt: 0.1
horizon: 100.0
delta: 1.8
speed_limit: 13.4112
vehicle:
  kp: 0.25
  kd: 1.0
demand:
  mode: batch
  n_min: 10
  n_max: 10
faults:
  - vehicle: 8
    onset: 5.0
    kind: bias
    magnitude: -0.9
