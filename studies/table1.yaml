# The paper's protocol (Meger et al., ICRA 2015, Sec. IV-D and V-B, Table I).
#
#   swimgait run studies/table1.yaml
#
# Tasks 1, 3, 4, 6; the six transfer setups; commands at 1 Hz on the two back flippers; 5 random bootstrap
# episodes; 10 learning iterations on the target and in each shared simulated run; five seeds (the paper
# ran one; a paired difference to tabula rasa needs several: transfer.report). Seeds 4-8: the learner
# below was chosen on the U-turn's seeds 0-3 and 16-19 (docs/seven-tasks.md), so no setup is judged on a
# seed it was tuned on.
#
# The learner is the one that learns the seven tasks tabula rasa (studies/seven_tasks.yaml, the same
# settings and budget): the paper does not give its optimiser budget, and a Table I whose tabula rasa row
# has not learned compares noise. Each search is ended by its iteration budget (20 L-BFGS iterations per
# start, two more starts only while the predicted loss is at least half the horizon), not by the clock,
# so the results do not depend on the machine's load.
# Precedence: built-in defaults < this file < command-line flags (--set key.path=value, --workers, ...).
name: table1
description: Table I of Meger et al. 2015 - six ways of transferring simulator knowledge to the target.
tasks: [1, 3, 4, 6]
setups: paper            # REAL-RAND/RAND, SIM-RAND/RAND, REAL-RAND/SIM-FROM-SIM, REAL-RAND/SIM-FROM-REAL,
                         # SIM-ALL/SIM-FROM-SIM, MIXED-ALL/SIM-FROM-REAL
seeds: [4, 5, 6, 7, 8]
robot:
  active_flippers: [back_left, back_right]
  episode_length: 20     # control periods (20 s at 1 Hz)
  command_period: 1.0    # seconds
learning:
  bootstrap_episodes: 5  # J
  bootstrap_hold: 4      # random bootstrap commands held for 4 periods
  target_iterations: 10  # N on the target
  sim_iterations: 10     # N of each shared simulated run
  sim_policy: best
  policy: {kind: rbf, n_basis: 10, centres: experience, ignored_states: [back_left_phase, back_right_phase]}
  optimiser: {max_iterations: 20, restarts: 2, restart_level: 0.5, max_seconds: 1800}
  gp: {max_exact_points: 150, n_inducing: 100}   # FITC past 150 points
  process_noise: true
  held_out_process_noise: true
  exact_phases: true
  held_commands: {frequency: 3.5, phase: 0.0}  # both flippers flap at full rate, in phase: the
                                              # learner commands amplitude and offset (docs/seven-tasks.md)
  hold_rate_weight: 10   # 1/(rad/s)^2, angle tasks' refined loss only (records keep the task's loss)
  refine_below: 0.5
target:
  profile: real          # sim.robots.TARGET_PROFILES
executor:
  kind: process
  workers: 2
output: results/table1
