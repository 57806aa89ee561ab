description: thirteen-parameter calibration of the source simulator (everything `parametric`
  changes)
parameters:
  thrust_gain:
    low: 0.1
    high: 2.0
    log: false
  thrust_lag:
    low: 0.02
    high: 0.5
    log: false
  drag_coef_surge:
    low: 0.3
    high: 2.0
    log: false
  drag_coef_sway:
    low: 0.3
    high: 2.0
    log: false
  drag_coef_heave:
    low: 0.3
    high: 2.0
    log: false
  linear_damping_surge:
    low: 0.0
    high: 10.0
    log: false
  rot_drag_pitch:
    low: 0.1
    high: 3.0
    log: false
  rot_drag_yaw:
    low: 0.05
    high: 1.5
    log: false
  added_mass_heave:
    low: 12.0
    high: 60.0
    log: false
  added_inertia_roll:
    low: 0.007
    high: 0.8
    log: false
  added_inertia_yaw:
    low: 0.06
    high: 1.1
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
  active_flippers:
  - back_left
  - back_right
  control_period: 1.0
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
  seed: 2568091243
  trials: 600
  batch_size: 4
  startup_trials: 24
  patience: 200
  popsize: null
  start: source
held_out: 1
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
