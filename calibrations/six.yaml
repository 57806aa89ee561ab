# Six HydroParams entries that attitude, depth and encoder logs inform most (bench/calibration.py and
# docs/calibration.md): ranges are each entry's own plausible range (HydroParams.spec()).
description: six-parameter calibration of the source simulator from random-command logs
parameters:
  thrust_gain: [0.1, 2.0]           # N/(rad*Hz)
  added_inertia_roll: [0.007, 0.8]  # kg*m^2
  added_inertia_yaw: [0.06, 1.1]    # kg*m^2
  added_mass_heave: [12.0, 60.0]    # kg
  buoyancy_height: [0.0, 0.03]      # m
  servo_gain: [5.0, 100.0]          # N*m/rad
objective:
  weights: {rates: 1.0, angles: 1.0, depth: 1.0, encoders: 1.0}
  shooting_horizon: null
search:
  sampler: cmaes                    # TPE (the default) was less precise here: docs/calibration.md
  seed: 0
  trials: 300
  batch_size: 4
  startup_trials: 24
  patience: 120
held_out: 2
