<!--
  Aqua-like hexapod swimmer (robot only; the water is in scene.xml).

  Frame: x forward, y left, z up; origin at the centre of gravity of the hull.
  Dimensions and masses: REFERENCE.md section 1 (McGill aqua_description, Georgiades 2005).
  Hydrodynamic quantities that calibration fits (drag box, added mass and inertia, buoyancy, damping,
  thrust, servo gains) are written into this model at build time by sim/swimmer.py from HydroParams;
  the values below are the placeholders they replace, so the file also loads on its own.
-->
<mujoco model="aqua">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="aqua">
      <geom contype="0" conaffinity="0"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" material="shell"/>
      </default>
      <default class="collision">
        <geom group="3" contype="1" conaffinity="1"/>
      </default>
      <!-- One class per joint kind. Positive flipper angle turns the flipper tip down (axis -y). -->
      <default class="flipper_hinge">
        <joint type="hinge" axis="0 -1 0" range="-3.1416 3.1416" armature="0.002" damping="0.005"/>
      </default>
      <default class="flipper_servo">
        <position kp="20" kv="0.02" forcerange="-10 10" ctrlrange="-3.1416 3.1416"/>
      </default>
      <!-- Thrust along a body axis at a hip, first-order lag (time constant dynprm, seconds). -->
      <default class="thrust">
        <general dyntype="filterexact" dynprm="0.1" gainprm="1" ctrlrange="-50 50" ctrllimited="true"/>
      </default>
      <!-- Body-frame linear damping against the water: force = d * (ctrl - v), ctrl = current. -->
      <default class="damping">
        <general gainprm="0" biastype="affine" biasprm="0 0 0" ctrlrange="-5 5" ctrllimited="true"/>
      </default>
      <default class="flipper_plate">
        <geom type="box" size="0.08 0.025 0.0015" pos="-0.088 0 0" material="flipper"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="shell" rgba="0.95 0.75 0.1 1"/>
    <material name="flipper" rgba="0.15 0.15 0.15 1"/>
    <material name="mark" rgba="0.8 0.1 0.1 1"/>
  </asset>

  <worldbody>
    <body name="aqua" pos="0 0 -2" childclass="aqua">
      <freejoint name="root"/>
      <!-- Hull: its inertial is rewritten from HydroParams (the MuJoCo inertia-box fluid model reads
           the hull's drag box from it; remaining rigid + added inertia goes to the root armature). -->
      <inertial pos="0 0 0" mass="15.0" diaginertia="0.08 0.58 0.62"/>
      <geom name="hull" class="collision" type="box" size="0.32 0.105 0.06" rgba="0.95 0.75 0.1 1"/>
      <geom name="hull_visual" class="visual" type="box" size="0.32 0.105 0.06"/>
      <geom name="nose_mark" class="visual" type="box" size="0.01 0.05 0.061" pos="0.31 0 0" material="mark"/>
      <site name="imu" pos="0 0 0"/>
      <!-- Centre of buoyancy. Its gravcomp (> 1) lifts the whole robot from this point; it also carries
           the ballast mass the hull's drag box cannot hold (its tiny inertia keeps its own drag negligible).
           Hip masses are folded into the hull (hips are sites: thrust acts there). -->
      <body name="buoyancy" pos="0 0 0.002" gravcomp="1">
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-9 1e-9 1e-9"/>
      </body>

      <site name="front_left_hip" pos="0.254 0.162 0"/>
      <body name="front_left_flipper" pos="0.254 0.162 0">
        <joint name="front_left" class="flipper_hinge"/>
        <geom name="front_left_plate" class="flipper_plate" mass="0.065"/>
      </body>
      <site name="front_right_hip" pos="0.254 -0.162 0"/>
      <body name="front_right_flipper" pos="0.254 -0.162 0">
        <joint name="front_right" class="flipper_hinge"/>
        <geom name="front_right_plate" class="flipper_plate" mass="0.065"/>
      </body>
      <site name="middle_left_hip" pos="0 0.212 0"/>
      <body name="middle_left_flipper" pos="0 0.212 0">
        <joint name="middle_left" class="flipper_hinge"/>
        <geom name="middle_left_plate" class="flipper_plate" mass="0.065"/>
      </body>
      <site name="middle_right_hip" pos="0 -0.212 0"/>
      <body name="middle_right_flipper" pos="0 -0.212 0">
        <joint name="middle_right" class="flipper_hinge"/>
        <geom name="middle_right_plate" class="flipper_plate" mass="0.065"/>
      </body>
      <site name="back_left_hip" pos="-0.254 0.162 0"/>
      <body name="back_left_flipper" pos="-0.254 0.162 0">
        <joint name="back_left" class="flipper_hinge"/>
        <geom name="back_left_plate" class="flipper_plate" mass="0.065"/>
      </body>
      <site name="back_right_hip" pos="-0.254 -0.162 0"/>
      <body name="back_right_flipper" pos="-0.254 -0.162 0">
        <joint name="back_right" class="flipper_hinge"/>
        <geom name="back_right_plate" class="flipper_plate" mass="0.065"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Servos, named to match their joints. -->
    <position name="front_left" joint="front_left" class="flipper_servo"/>
    <position name="front_right" joint="front_right" class="flipper_servo"/>
    <position name="middle_left" joint="middle_left" class="flipper_servo"/>
    <position name="middle_right" joint="middle_right" class="flipper_servo"/>
    <position name="back_left" joint="back_left" class="flipper_servo"/>
    <position name="back_right" joint="back_right" class="flipper_servo"/>
    <!-- Average thrust of each oscillating flipper, body x and z components at its hip. -->
    <general name="front_left_thrust_x" site="front_left_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="front_left_thrust_z" site="front_left_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <general name="front_right_thrust_x" site="front_right_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="front_right_thrust_z" site="front_right_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <general name="middle_left_thrust_x" site="middle_left_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="middle_left_thrust_z" site="middle_left_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <general name="middle_right_thrust_x" site="middle_right_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="middle_right_thrust_z" site="middle_right_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <general name="back_left_thrust_x" site="back_left_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="back_left_thrust_z" site="back_left_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <general name="back_right_thrust_x" site="back_right_hip" gear="1 0 0 0 0 0" class="thrust"/>
    <general name="back_right_thrust_z" site="back_right_hip" gear="0 0 1 0 0 0" class="thrust"/>
    <!-- Body-frame linear damping (surge, sway, heave) at the centre of gravity. -->
    <general name="damping_x" site="imu" gear="1 0 0 0 0 0" class="damping"/>
    <general name="damping_y" site="imu" gear="0 1 0 0 0 0" class="damping"/>
    <general name="damping_z" site="imu" gear="0 0 1 0 0 0" class="damping"/>
  </actuator>

  <sensor>
    <framequat name="orientation" objtype="site" objname="imu"/>
    <gyro name="angular_rate" site="imu"/>
    <framepos name="position" objtype="site" objname="imu"/>
    <!-- Body-frame linear velocity over ground (a Doppler velocity log); in the learner's state only with
         SwimmerConfig(velocity_in_state=True). -->
    <velocimeter name="velocity" site="imu"/>
    <jointpos name="front_left_encoder" joint="front_left"/>
    <jointpos name="front_right_encoder" joint="front_right"/>
    <jointpos name="middle_left_encoder" joint="middle_left"/>
    <jointpos name="middle_right_encoder" joint="middle_right"/>
    <jointpos name="back_left_encoder" joint="back_left"/>
    <jointpos name="back_right_encoder" joint="back_right"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 -2 1 0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
