name: quickstart
description: Quick look at Table I - tabula rasa against two ways of using the simulator,
  on the U-turn.
tasks:
- 1
setups:
- REAL-RAND/RAND
- SIM-RAND/RAND
- REAL-RAND/SIM-FROM-SIM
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
  target_iterations: 8
  sim_iterations: 6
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
  workers: 2
  address: null
  threads_per_worker: 1
output: results/quickstart
