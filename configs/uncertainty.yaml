# `cavftc uncertainty`: the reproduction scenario (configs/reproduce.yaml, seed 688) with the
# uncertainty of Sec. VII: white acceleration noise, sensor noise and 10 Hz V2V beacons.  The
# sweep changes the channel (drop rate, delay) and the estimator on top of this.  With noise
# the detection threshold is raised to 0.2 m/s^2 (the fault is -0.9 m/s^2).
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
noise:
  process_accel: 0.02
  position: 0.01
  speed: 0.01
channel:
  beacon_period: 0.1
diagnosis:
  threshold: 0.2
faults:
  - vehicle: 8
    onset: 5.0
    kind: bias
    magnitude: -0.9
