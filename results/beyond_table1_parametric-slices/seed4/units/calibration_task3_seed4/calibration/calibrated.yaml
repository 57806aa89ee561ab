# Calibrated source simulator (swimgait calibrate, hash 583b605ba2cc11d4).
# Name this file as a study's source: `source: {hydro: /work/runs/par-seed4/units/calibration_task3_seed4/calibration/calibrated.yaml}`.
# Best training objective 7.69586; held-out objective 36.0876 -> 6.62234.
hydro:
  thrust_gain: 0.24116146345710351
  thrust_lag: 0.05081315072505284
  drag_coef_surge: 0.9351652583863099
  drag_coef_sway: 1.0072106991071883
  drag_coef_heave: 0.73394601017888
  linear_damping_surge: 2.1606591281511736
  rot_drag_pitch: 1.164299936605267
  rot_drag_yaw: 0.47966630317511255
  added_mass_heave: 40.16874403967553
  added_inertia_roll: 0.2804075424447834
  added_inertia_yaw: 0.6360823359481693
  buoyancy_height: 0.002185594697011756
  servo_gain: 59.2772661679348
