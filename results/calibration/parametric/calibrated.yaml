# Calibrated source simulator (swimgait calibrate, hash 7e472b8cb643b8d4).
# Name this file as a study's source: `source: {hydro: /work/wt-cal/runs/calibration-parametric-cmaes/calibrated.yaml}`.
# Best training objective 3.19887; held-out objective 20.0736 -> 2.28563.
hydro:
  thrust_gain: 0.2500115502106559
  added_inertia_roll: 0.5286651777278669
  added_inertia_yaw: 0.8258206691226455
  added_mass_heave: 41.39113536511381
  buoyancy_height: 0.0025780668110663993
  servo_gain: 40.35267520336022
