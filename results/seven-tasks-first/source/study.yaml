name: seven-tasks
description: Tabula rasa learning of the paper's seven tasks; pass rates of each task's
  criterion.
tasks:
- 1
- 2
- 3
- 4
- 5
- 6
- 7
setups:
- REAL-RAND/RAND
seeds:
- 0
- 1
- 2
- 3
robot:
  active_flippers:
  - back_left
  - back_right
  episode_length: task
  command_period: 1.0
learning:
  bootstrap_episodes: 5
  target_iterations: 10
  sim_iterations: 10
  sim_policy: best
  policy:
    kind: rbf
    n_basis: 10
    target_scale: 1.0
  optimiser:
    max_iterations: 20
    restarts: 0
    max_seconds: 1800.0
  gp: {}
  init_var_floor: 0.0001
  command_phases: true
  process_noise: encoders
  disturbance_std: {}
source:
  hydro: {}
  kwargs: {}
target:
  profile: identical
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
output: /work/seven-tasks-run4/source
