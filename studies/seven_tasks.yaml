# All seven tasks learned tabula rasa with the two back flippers, as the paper claims (issue 18):
# 5 random episodes, then 10 learning iterations, each task with its own episode length (20 s; 30 s for
# task 7), 12 seeds per task: seeds 4-15, because the learner settings below were chosen on seeds 0-3
# (docs/seven-tasks.md), so the pass rates are judged on seeds they were not chosen on. The target here is
# the source simulator itself (profile "identical"); `bench/seven_tasks.py` also runs it on the default
# "real" target and writes the pass rates. The swimmer's settings beyond pilcoV0.9's defaults: both
# back flippers held at full flapping, in phase, so the learner commands each one's amplitude and offset
# (held_commands); the GP's noise as process noise on every entry plus the over-confidence measured on
# held-out episodes (the model's calibration); two extra optimiser starts per iteration (seeds stuck on a
# plateau) whose RBF centres lie on visited states; random bootstrap commands held for 4 periods (so the
# robot shows the model what a sustained command does); the flippers' oscillator phases predicted exactly,
# and a policy that does not see those phases (two clocks that carry nothing it can act on; the GP still
# sees them); and, once a run's last episode has halved the random episodes' loss, searches whose
# angle-task loss also asks for body rates near zero (the hold of a found manoeuvre; the records and the
# run criterion keep the task's own loss). Two speed settings: restarts only while a search is still far
# from the target, and the FITC sparse GP (100 pseudo-inputs) past 150 points.
#
#   python bench/seven_tasks.py            # both robots, resumable, CSV + figure under results/seven-tasks/
name: seven-tasks
description: Tabula rasa learning of the paper's seven tasks; pass rates of each task's criterion.
tasks: [1, 2, 3, 4, 5, 6, 7]
setups: [REAL-RAND/RAND]
seeds: [4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
robot:
  episode_length: task
learning:
  bootstrap_episodes: 5
  bootstrap_hold: 4
  target_iterations: 10
  policy: {n_basis: 10, centres: experience, ignored_states: [back_left_phase, back_right_phase]}
  optimiser: {max_iterations: 20, restarts: 2, restart_level: 0.5, max_seconds: 1800}  # restarts only
                           # while the best predicted loss is >= half the horizon
  gp: {max_exact_points: 150, n_inducing: 100}   # FITC past 150 points: 2.1x faster runs, measured on
                                                 # the tuning seeds (docs/seven-tasks.md)
  process_noise: true
  held_out_process_noise: true
  exact_phases: true
  held_commands: {frequency: 3.5, phase: 0.0}  # both flippers flap at full rate, in phase: the
                                              # learner commands amplitude and offset (docs/seven-tasks.md)
  hold_rate_weight: 10     # 1/(rad/s)^2 on each body rate towards 0, in angle tasks' refined loss only
  refine_below: 0.5        # ... searched once the last episode's loss is at most 0.5 x the random mean
target:
  profile: identical
executor:
  workers: 2
output: results/seven-tasks/source
