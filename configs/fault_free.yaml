# The paper's example without a fault: the nominal schedule alone.
demand:
  mode: batch
  n_min: 10
  n_max: 10
