# Calibrated source simulator (swimgait calibrate, hash 3a8388eec6fadd7d).
# Name this file as a study's source: `source: {hydro: /work/runs/par-seed4/units/calibration_task4_seed4/calibration/calibrated.yaml}`.
# Best training objective 1.64464; held-out objective 178.255 -> 4.16328.
hydro:
  thrust_gain: 0.2663811892846554
  thrust_lag: 0.1896592024423321
  drag_coef_surge: 1.0220904578853434
  drag_coef_sway: 0.885703052019466
  drag_coef_heave: 1.934058846266237
  linear_damping_surge: 2.17476763745393
  rot_drag_pitch: 0.6707653840538058
  rot_drag_yaw: 0.5585467461094623
  added_mass_heave: 43.46468428034564
  added_inertia_roll: 0.5271253627719169
  added_inertia_yaw: 0.6814946154101074
  buoyancy_height: 0.002545070045185353
  servo_gain: 26.78667991929083
