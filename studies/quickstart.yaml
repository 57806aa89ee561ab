# A small transfer study: 4 minutes on a 2-core Intel Xeon. One seed: its ranking is one draw of a noisy learner
# (results/README.md). Every policy search ends on its iteration budget (the 1800 s clock is a guard that
# never binds), so the results do not depend on the machine's speed.
#
#   swimgait run studies/quickstart.yaml
#
# The U-turn (task 1), one seed, three of the paper's setups: tabula rasa (REAL-RAND/RAND), simulated
# random experience in place of real (SIM-RAND/RAND), and the simulator's own policy as the starting
# iterate (REAL-RAND/SIM-FROM-SIM). The target is the default "real" profile (sim.robots: a different
# thrust law, slower servos, mounting errors, heavy flippers, gusts, sensor biases, miscalibrated values).
# Table I, learning curves and trajectories land in results/quickstart/report/.
# Precedence: built-in defaults < this file < command-line flags (--set key.path=value, --workers, ...).
name: quickstart
description: Quick look at Table I - tabula rasa against two ways of using the simulator, on the U-turn.
tasks: [u_turn]
setups:
  - REAL-RAND/RAND
  - SIM-RAND/RAND
  - REAL-RAND/SIM-FROM-SIM
seeds: 1
robot:
  episode_length: 20     # control periods at 1 Hz: a U-turn fits in 20 s
  command_period: 1.0
learning:
  bootstrap_episodes: 5
  target_iterations: 8
  sim_iterations: 6
  policy: {n_basis: 10}
  optimiser: {max_iterations: 20, max_seconds: 1800}
target:
  profile: real
executor:
  workers: 2
output: results/quickstart
