# Calibrated source simulator (swimgait calibrate, hash be76af8746c41f43).
# Name this file as a study's source: `source: {hydro: /work/runs/par-seed4/units/calibration_task1_seed4/calibration/calibrated.yaml}`.
# Best training objective 4.53834; held-out objective 96.9608 -> 4.77061.
hydro:
  thrust_gain: 0.2764347355853124
  thrust_lag: 0.151594451633825
  drag_coef_surge: 0.757856016654462
  drag_coef_sway: 0.9679117790576355
  drag_coef_heave: 1.5409474846575293
  linear_damping_surge: 2.936303060154505
  rot_drag_pitch: 0.47785381000472715
  rot_drag_yaw: 0.6425341997145921
  added_mass_heave: 28.49774206685362
  added_inertia_roll: 0.5261764248098255
  added_inertia_yaw: 0.663896380069003
  buoyancy_height: 0.00258826714595489
  servo_gain: 30.793121785589797
