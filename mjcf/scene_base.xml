<mujoco model="tactful_bin">
  <!-- Scene skeleton: options, the hand welded to a mocap target, light and camera.
       tactful_jax.sim.scene adds the bin (from its BinSpec) and the chosen objects, and the
       explicit contact pairs. Physics options here are overwritten from SceneConfig. -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="4" ls_iterations="6" solver="Newton" integrator="implicitfast"
          cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="10M"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <include file="rh56_hand.xml"/>
  <worldbody>
    <light name="top" pos="0.7 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="1.55 -0.75 0.9" xyaxes="0.5 0.866 0 -0.45 0.26 0.85"/>
    <body name="hand_mocap" mocap="true" pos="0.7 0 0.45" quat="0 1 0 0">
      <site name="hand_target" size="0.006" rgba="0 1 0 0.5" group="4"/>
    </body>
  </worldbody>
  <equality>
    <weld name="hand_weld" body1="palm" body2="hand_mocap" relpose="0 0 0 1 0 0 0" solref="0.01 1"/>
  </equality>
</mujoco>
