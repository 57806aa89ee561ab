name: beyond_table1_parametric
description: The calibrated-simulator and prior-mean setups on the parametric target,
  where calibration can be exact.
tasks:
- 1
- 3
- 4
- 6
setups:
- REAL-RAND/RAND
- SIM-RAND/RAND
- REAL-RAND/SIM-FROM-SIM
- REAL-RAND/SIM-FROM-REAL
- SIM-ALL/SIM-FROM-SIM
- MIXED-ALL/SIM-FROM-REAL
- SIM-CAL-RAND/RAND
- REAL-RAND/SIM-CAL-FROM-SIM
- REAL-RAND/SIM-CAL-FROM-REAL
- SIM-CAL-ALL/SIM-CAL-FROM-SIM
- MIXED-CAL-ALL/SIM-CAL-FROM-REAL
- REAL-RAND/RAND/GP-SIM-PRIOR
- REAL-RAND/RAND/GP-SIM-CAL-PRIOR
- REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR
seeds:
- 4
robot:
  active_flippers:
  - back_left
  - back_right
  episode_length: 20
  command_period: 1.0
learning:
  bootstrap_episodes: 5
  bootstrap_hold: 4
  bootstrap_commands: uniform
  target_iterations: 10
  sim_iterations: 10
  sim_policy: best
  policy:
    kind: rbf
    n_basis: 10
    target_scale: 1.0
    bias_scale: 0.0
    centres: experience
    ignored_states:
    - back_left_phase
    - back_right_phase
  optimiser:
    max_iterations: 20
    max_evaluations: null
    restarts: 2
    restart_level: 0.5
    refined_restarts: true
    screen_starts: 0
    max_seconds: 1800.0
  gp:
    max_exact_points: 150
    n_inducing: 100
  init_var_floor: 0.0001
  command_phases: true
  exact_phases: true
  angle_rate_mean: []
  process_noise: true
  held_commands:
    frequency: 3.5
    phase: 0.0
  held_out_process_noise: true
  recalibrate: false
  exploration: 0.0
  explore_above: null
  loss_width: null
  hold_rate_weight: 10.0
  refine_below: 0.5
  disturbance_std: {}
source:
  hydro: {}
  kwargs: {}
target:
  profile: parametric
  hydro: {}
  overrides: {}
  import: null
  kwargs: {}
  remote: null
  single_robot: null
  pace: 0.0
executor:
  kind: process
  workers: 2
  address: null
  threads_per_worker: 1
output: /work/runs/parh-seed4
calibration:
  description: thirteen-parameter calibration of the source simulator (everything
    `parametric` changes)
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
task_learning: {}
