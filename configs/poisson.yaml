# Throughput study: Poisson arrivals on every approach (Sec. VII.A: the number of CAVs is random).
dt: 0.01
decision_dt: 0.1
horizon: 300.0
demand:
  mode: poisson
  rate: 0.08
  n_max: 120
