description: six-parameter calibration of the source simulator from random-command
  logs
parameters:
  thrust_gain:
    low: 0.1
    high: 2.0
    log: false
  added_inertia_roll:
    low: 0.007
    high: 0.8
    log: false
  added_inertia_yaw:
    low: 0.06
    high: 1.1
    log: false
  added_mass_heave:
    low: 12.0
    high: 60.0
    log: false
  buoyancy_height:
    low: 0.0
    high: 0.03
    log: false
  servo_gain:
    low: 5.0
    high: 100.0
    log: false
source:
  hydro: {}
robot:
  active_flippers: null
  control_period: null
objective:
  weights:
    rates: 1.0
    angles: 1.0
    depth: 1.0
    encoders: 1.0
  noise:
    rates: 0.01
    angles: 0.01
    depth: 0.01
    encoders: 0.002
  shooting_horizon: null
search:
  sampler: cmaes
  seed: 0
  trials: 300
  batch_size: 4
  startup_trials: 24
  patience: 120
  popsize: null
  start: middle
held_out: 2
report:
  near_optimum: 0.1
  identifiability_step: 0.1
  identifiability_rise: 0.05
  correlation_limit: 0.95
  misspecification_ratio: 3.0
execution:
  executor: process
  workers: 1
  address: null
