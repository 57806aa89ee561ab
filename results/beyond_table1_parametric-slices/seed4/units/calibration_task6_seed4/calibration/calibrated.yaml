# Calibrated source simulator (swimgait calibrate, hash cb91f4f7034e9ff3).
# Name this file as a study's source: `source: {hydro: /work/runs/par-seed4/units/calibration_task6_seed4/calibration/calibrated.yaml}`.
# Best training objective 4.36739; held-out objective 30.6317 -> 11.3136.
hydro:
  thrust_gain: 0.2704802741301733
  thrust_lag: 0.22538920907100884
  drag_coef_surge: 1.2922140357860121
  drag_coef_sway: 0.656544970710124
  drag_coef_heave: 1.115451069075812
  linear_damping_surge: 3.0885416617700496
  rot_drag_pitch: 0.79969225484227
  rot_drag_yaw: 0.8481031539504903
  added_mass_heave: 42.999380190108894
  added_inertia_roll: 0.5273449196792551
  added_inertia_yaw: 0.5054572930019603
  buoyancy_height: 0.0025824302670445012
  servo_gain: 23.44380918403772
