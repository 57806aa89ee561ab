# A two-iteration smoke study (the test suite runs it): every setup, one task, one seed, tiny budgets.
#
#   swimgait run studies/smoke.yaml
name: smoke
description: Smallest study that exercises every unit kind.
tasks: [1]
setups: paper
seeds: 1
robot:
  episode_length: 4
learning:
  bootstrap_episodes: 2
  target_iterations: 2
  sim_iterations: 2
  policy: {n_basis: 3}
  optimiser: {max_iterations: 3, max_seconds: 600}
executor:
  workers: 2
output: results/smoke
