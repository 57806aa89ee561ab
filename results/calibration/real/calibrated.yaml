# Calibrated source simulator (swimgait calibrate, hash e090d0c9c7876bc9).
# Name this file as a study's source: `source: {hydro: /work/wt-cal/runs/calibration-real-cmaes/calibrated.yaml}`.
# Best training objective 1504.95; held-out objective 1799.92 -> 1686.46.
hydro:
  thrust_gain: 0.37850004868411946
  added_inertia_roll: 0.6317083929996307
  added_inertia_yaw: 0.4164247688831961
  added_mass_heave: 27.147703763836862
  buoyancy_height: 0.0012751924038230354
  servo_gain: 12.837297765605086
