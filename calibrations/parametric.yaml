# Every HydroParams entry the `parametric` target profile changes (sim/robots.py), thirteen in all, so that
# the calibrated simulator can be that target exactly: the upper bound of what calibration buys
# (docs/beyond-table1.md). Ranges are each entry's own plausible range (HydroParams.spec()). Against
# calibrations/six.yaml it adds the thrust lag, the three drag coefficients, the surge damping and the two
# rotational drags, which random-command logs inform less (docs/calibration.md).
description: thirteen-parameter calibration of the source simulator (everything `parametric` changes)
parameters:
  thrust_gain: [0.1, 2.0]             # N/(rad*Hz)
  thrust_lag: [0.02, 0.5]             # s
  drag_coef_surge: [0.3, 2.0]         # 1
  drag_coef_sway: [0.3, 2.0]          # 1
  drag_coef_heave: [0.3, 2.0]         # 1
  linear_damping_surge: [0.0, 10.0]   # N*s/m
  rot_drag_pitch: [0.1, 3.0]          # N*m*s^2
  rot_drag_yaw: [0.05, 1.5]           # N*m*s^2
  added_mass_heave: [12.0, 60.0]      # kg
  added_inertia_roll: [0.007, 0.8]    # kg*m^2
  added_inertia_yaw: [0.06, 1.1]      # kg*m^2
  buoyancy_height: [0.0, 0.03]        # m
  servo_gain: [5.0, 100.0]            # N*m/rad
objective:
  weights: {rates: 1.0, angles: 1.0, depth: 1.0, encoders: 1.0}
  shooting_horizon: null
search:
  sampler: cmaes
  seed: 0
  trials: 600                         # twice six.yaml's for twice the dimensions
  batch_size: 4
  startup_trials: 24
  patience: 200
held_out: 2
