# Beyond the paper's Table I: calibrated-simulator and prior-mean transfer, against tabula rasa
# (docs/beyond-table1.md).
#
#   swimgait run studies/beyond_table1.yaml     # from the repository root: it reads calibrations/six.yaml
#
# The paper's protocol (studies/table1.yaml: tasks 1, 3, 4, 6; 5 random bootstrap episodes; 10 learning
# iterations on the target and in each simulator; the default `real` target) over 5 seeds, with the
# paper's six setups and eight more:
#   - the paper's simulator sources drawn from the calibrated simulator instead (SIM-CAL-*): for each
#     (task, seed) the source simulator's six HydroParams of calibrations/six.yaml are fitted to that
#     seed's REAL-RAND episodes (4 fitted, 1 held out), then the calibrated simulator runs its own random
#     episodes and learning runs, whose experience and policies transfer as the paper's do;
#   - a dynamics GP whose prior mean is a GP fitted to a simulator's experience (GP-SIM-PRIOR: the source
#     simulator's, GP-SIM-CAL-PRIOR: the calibrated one's), alone and with a calibrated initial policy.
#
# Cost, measured on a 2-core AMD EPYC (docs/beyond-table1.md, "What it costs"): 4 tasks x 5 seeds x 14
# setups = 280 target runs, plus per (task, seed) 4 simulated runs, 1 calibration and 2 prior fits. The
# paper's six setups are studies/table1.yaml's units (about 65 min a seed). The eight new ones, run as a
# slice of one seed beside Table I's units of that seed (--reuse), took 119 min for seed 7; without
# Table I's units a slice also runs the source's 4 simulated learning runs: about 2.2 hours by seed 7's
# unit times (not yet measured as such). A prior-mean target run takes 380-490 s on one core, a plain
# one 210-410 s, a calibration (300 CMA-ES trials on four 20 s episodes) about 160 s. The whole file is
# some 16 hours on 2 cores; on a cluster: --executor ray --workers N.
# Killed, it resumes with `swimgait run --resume DIR`.
name: beyond_table1
description: Calibrated-simulator and prior-mean transfer beside the paper's six setups.
tasks: [1, 3, 4, 6]
setups:
  - 1                                                  # REAL-RAND/RAND: tabula rasa
  - 2                                                  # SIM-RAND/RAND
  - 3                                                  # REAL-RAND/SIM-FROM-SIM
  - 4                                                  # REAL-RAND/SIM-FROM-REAL
  - 5                                                  # SIM-ALL/SIM-FROM-SIM
  - 6                                                  # MIXED-ALL/SIM-FROM-REAL
  - SIM-CAL-RAND/RAND                                  # rows 2-6 with the calibrated simulator
  - REAL-RAND/SIM-CAL-FROM-SIM
  - REAL-RAND/SIM-CAL-FROM-REAL
  - SIM-CAL-ALL/SIM-CAL-FROM-SIM
  - MIXED-CAL-ALL/SIM-CAL-FROM-REAL
  - REAL-RAND/RAND/GP-SIM-PRIOR                        # tabula rasa data, a simulator prior mean
  - REAL-RAND/RAND/GP-SIM-CAL-PRIOR                    # ... the calibrated simulator's
  - REAL-RAND/SIM-CAL-FROM-REAL/GP-SIM-CAL-PRIOR       # calibrated prior mean and initial policy
seeds: [4, 5, 6, 7, 8]   # as studies/table1.yaml: not the seeds the learner was tuned on
robot:
  active_flippers: [back_left, back_right]
  episode_length: 20     # control periods (20 s at 1 Hz)
  command_period: 1.0    # seconds
learning:
  bootstrap_episodes: 5  # J
  target_iterations: 10  # N on the target
  sim_iterations: 10     # N of each shared simulated run (source and calibrated)
  sim_policy: best
  bootstrap_hold: 4      # the learner of studies/table1.yaml (and seven_tasks.yaml), the same budget
  policy: {kind: rbf, n_basis: 10, centres: experience, ignored_states: [back_left_phase, back_right_phase]}
  optimiser: {max_iterations: 20, restarts: 2, restart_level: 0.5, max_seconds: 1800}
  gp: {max_exact_points: 150, n_inducing: 100}
  process_noise: true
  held_out_process_noise: true
  exact_phases: true
  held_commands: {frequency: 3.5, phase: 0.0}  # both flippers flap at full rate, in phase: the
                                              # learner commands amplitude and offset (docs/seven-tasks.md)
  hold_rate_weight: 10
  refine_below: 0.5
target:
  profile: real          # sim.robots.TARGET_PROFILES
calibration:
  config: calibrations/six.yaml   # six HydroParams, 300 CMA-ES trials (relative to the working directory)
  held_out: 1                     # of the 5 REAL-RAND episodes; the other 4 are fitted
executor:
  kind: process
  workers: 2
output: results/beyond_table1
