name: seven-tasks
description: Tabula rasa learning of the paper's seven tasks; pass rates of each task's
  criterion.
tasks:
- 7
setups:
- REAL-RAND/RAND
seeds:
- 4
- 5
- 6
- 7
- 8
- 9
- 10
- 11
- 12
- 13
- 14
- 15
robot:
  active_flippers:
  - back_left
  - back_right
  episode_length: task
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
  kinematic_mean: true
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
  profile: real
  hydro: {}
  overrides: {}
  import: null
  kwargs: {}
  remote: null
  single_robot: null
  pace: 0.0
executor:
  kind: process
  workers: 1
  address: null
  threads_per_worker: 1
output: /work/runs/held/task7-kin/real
task_learning: {}
