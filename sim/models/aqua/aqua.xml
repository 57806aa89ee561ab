<!--
  Aqua-like hexapod swimmer (robot only; the still water it swims in is in scene.xml).

  Frame: x forward, y left, z up; the hull body's origin is the centre of its box (the centre of
  buoyancy); its centre of gravity sits below it by the ballast (HydroParams.buoyancy_height).
  Dimensions and masses: docs/reference.md section 1 (McGill aqua_description, Georgiades 2005).

  The water's forces are the plugin swimgait.hydrodynamics (hydrodynamics.c beside this file; equations
  in README.md): buoyancy with a free surface, added-mass Coriolis terms, body damping, the plates'
  blade-element forces and the flippers' thrust. Its parameters are the numeric swimgait_hydro, written
  at build time by sim/swimmer.py from HydroParams, as are the masses, armatures and servo gains; the
  values below are the source simulator's defaults with all six flippers active, so the file also loads
  on its own (after sim.hydro_plugin.load() has registered the plugin).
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
      <!-- armature: the motor's rotor (0.002) plus the water the plate carries (0.0031 kg m^2). -->
      <default class="flipper_hinge">
        <joint type="hinge" axis="0 -1 0" armature="0.0051"/>
      </default>
      <!-- Servo with feedforward: torque = ctrl - kp * angle - kv * speed, ctrl = kp * target +
           kv * target speed + inertia * target acceleration (sim.plc), clamped to the torque limit. -->
      <default class="flipper_servo">
        <general gainprm="1" biastype="affine" biasprm="0 -50 -0.75" forcerange="-10 10" ctrllimited="false"/>
      </default>
      <default class="flipper_plate">
        <geom type="box" size="0.08 0.025 0.0015" pos="-0.088 0 0" material="flipper"/>
      </default>
    </default>
  </default>

  <extension>
    <plugin plugin="swimgait.hydrodynamics">
      <instance name="water"/>
    </plugin>
  </extension>

  <custom>
    <!-- The plugin's parameters, in the order of sim.hydro_plugin.PARAMS (generated; a test checks it). -->
    <numeric name="swimgait_hydro" size="52"
             data="2 52 999.97 9.81 0.32 0.105 0.06 0.01640049201 6.98 14.5 32.41 0.4 1.19 0.55 1 1 1 1 0.3 0.5 0.3 11.3396598 41.47075584 86.01341952 0.027 0.705 0.343 0 0 0 0 0 0 0 0 0 0 1.12 0.63765 0.33 1 0.25 2 1 0.1 0.168 1 1 1 1 1 1"/>
  </custom>

  <asset>
    <material name="shell" rgba="0.95 0.75 0.1 1"/>
    <material name="flipper" rgba="0.15 0.15 0.15 1"/>
    <material name="mark" rgba="0.8 0.1 0.1 1"/>
  </asset>

  <worldbody>
    <body name="aqua" pos="0 0 -2" childclass="aqua">
      <freejoint name="root"/>
      <!-- Hull: shell and hips, 16.4 kg, a uniform box's inertia; the centre of gravity is placed
           from HydroParams (ballast). Added mass and inertia are the root joint's armature. -->
      <inertial pos="0 0 -0.00153567" mass="16.4" diaginertia="0.080 0.579 0.620"/>
      <plugin instance="water"/>
      <geom name="hull" class="collision" type="box" size="0.32 0.105 0.06" rgba="0.95 0.75 0.1 1"/>
      <geom name="hull_visual" class="visual" type="box" size="0.32 0.105 0.06"/>
      <geom name="nose_mark" class="visual" type="box" size="0.01 0.05 0.061" pos="0.31 0 0" material="mark"/>
      <site name="imu" pos="0 0 0"/>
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
    <!-- Servos, named to match their joints (general actuators of class flipper_servo). -->
    <general name="front_left" joint="front_left" class="flipper_servo"/>
    <general name="front_right" joint="front_right" class="flipper_servo"/>
    <general name="middle_left" joint="middle_left" class="flipper_servo"/>
    <general name="middle_right" joint="middle_right" class="flipper_servo"/>
    <general name="back_left" joint="back_left" class="flipper_servo"/>
    <general name="back_right" joint="back_right" class="flipper_servo"/>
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
