# The upper bound of what calibration buys: studies/beyond_table1.yaml on the `parametric` target
# (docs/beyond-table1.md). That target differs from the source only in thirteen HydroParams values and has
# no structural difference (sim/robots.py), and calibrations/parametric.yaml fits all thirteen, so the
# calibrated simulator can be the target exactly; on the default `real` target it cannot.
#
#   swimgait run studies/beyond_table1_parametric.yaml     # from the repository root
#
# Everything else is studies/beyond_table1.yaml's: tasks 1, 3, 4, 6; the paper's six setups and the eight
# calibrated and prior-mean ones; 5 random episodes; 10 learning iterations. Three seeds (12 (task, seed)
# pairs per setup: enough for the intervals and P(beats tabula rasa)) rather than five: a seed of all 14
# setups is about 3.5-4 hours on 2 cores (not measured as such; docs/beyond-table1.md, "What it costs").
# Killed, it resumes with `swimgait run --resume DIR`; slices of seeds merge with `swimgait merge`.
name: beyond_table1_parametric
description: The calibrated-simulator and prior-mean setups on the parametric target, where calibration can be exact.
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
seeds: [4, 5, 6]       # as studies/table1.yaml: not the seeds the learner was tuned on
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
  profile: parametric    # sim.robots.TARGET_PROFILES: HydroParams changes only
calibration:
  config: calibrations/parametric.yaml   # all thirteen HydroParams parametric changes, 600 CMA-ES trials
  held_out: 1                     # of the 5 REAL-RAND episodes; the other 4 are fitted
executor:
  kind: process
  workers: 2
output: results/beyond_table1_parametric
