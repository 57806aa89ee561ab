name: table1
description: Table I of Meger et al. 2015 - six ways of transferring simulator knowledge
  to the target.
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
seeds:
- 0
robot:
  active_flippers:
  - back_left
  - back_right
  episode_length: 20
  command_period: 1.0
learning:
  bootstrap_episodes: 5
  target_iterations: 10
  sim_iterations: 8
  sim_policy: best
  policy:
    kind: rbf
    n_basis: 10
    target_scale: 1.0
  optimiser:
    max_iterations: 30
    restarts: 0
    max_seconds: 30.0
  gp:
    n_inducing: 200
    inducing_iter: 50
  init_var_floor: 0.0001
  command_phases: true
  process_noise: encoders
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
  single_robot: null
  pace: 0.0
executor:
  kind: process
  workers: 2
  address: null
  threads_per_worker: 1
output: results/table1-reduced
