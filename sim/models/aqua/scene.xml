<!-- The Aqua swimmer in still fresh water: fluid, light, a distant floor. -->
<mujoco model="aqua scene">
  <include file="aqua.xml"/>

  <!-- The water (its density, current, buoyancy, drag and added mass) is the robot's hydrodynamics
       plugin (aqua.xml), so MuJoCo's own fluid model is off: density 0, viscosity 0.
       1 ms physics step: the servo loop of the real robot runs at 1 kHz. -->
  <option timestep="0.001" integrator="implicitfast" density="0" viscosity="0" gravity="0 0 -9.81"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <rgba haze="0.1 0.3 0.5 1"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.2 0.5 0.7" rgb2="0.0 0.1 0.2" width="256" height="256"/>
    <texture name="sand" type="2d" builtin="checker" rgb1="0.6 0.55 0.4" rgb2="0.5 0.45 0.35" width="300" height="300"/>
    <material name="sand" texture="sand" texrepeat="20 20"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -12" material="sand" contype="1" conaffinity="1"/>
    <camera name="chase" mode="trackcom" pos="-1.3 -1.3 -1.55" xyaxes="1 -1 0 0.2 0.2 1"/>
    <camera name="top" mode="trackcom" pos="0 0 1.0" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
</mujoco>
