# The paper's protocol (Meger et al., ICRA 2015, Sec. IV-D and V-B, Table I).
#
#   swimgait run studies/table1.yaml
#
# Tasks 1, 3, 4, 6; the six transfer setups; commands at 1 Hz on the two back flippers; 5 random bootstrap
# episodes; learning iterations on the target and in the simulator; five seeds (the paper ran one; a
# paired difference to tabula rasa needs several: transfer.report).
# Precedence: built-in defaults < this file < command-line flags (--set key.path=value, --workers, ...).
name: table1
description: Table I of Meger et al. 2015 - six ways of transferring simulator knowledge to the target.
tasks: [1, 3, 4, 6]
setups: paper            # REAL-RAND/RAND, SIM-RAND/RAND, REAL-RAND/SIM-FROM-SIM, REAL-RAND/SIM-FROM-REAL,
                         # SIM-ALL/SIM-FROM-SIM, MIXED-ALL/SIM-FROM-REAL
seeds: 5
robot:
  active_flippers: [back_left, back_right]
  episode_length: 20     # control periods (20 s at 1 Hz)
  command_period: 1.0    # seconds
learning:
  bootstrap_episodes: 5  # J
  target_iterations: 10  # N on the target
  sim_iterations: 10     # N of each shared simulated run
  sim_policy: best
  policy: {kind: rbf, n_basis: 10}
  optimiser: {max_iterations: 100, restarts: 0, max_seconds: 3600}
target:
  profile: real          # sim.robots.TARGET_PROFILES
executor:
  kind: process
  workers: 2
output: results/table1
