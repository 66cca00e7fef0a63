<mujoco model="bin">
  <compiler angle="radian"/>

  <worldbody>
    <geom name="bin_floor" size="0.26 0.21 0.01" pos="0.7 0 0" type="plane" contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>
    <geom name="bin_wall_px" size="0.005 0.21 0.075" pos="0.955 0 0.075" type="box" contype="0" conaffinity="0" rgba="0.55 0.55 0.6 0.35"/>
    <geom name="bin_plane_px" size="0.075 0.075 0.01" pos="0.96 0 0.075" quat="0.707107 0 -0.707107 0" type="plane" contype="0" conaffinity="0" group="3" rgba="0 0 0 0"/>
    <geom name="bin_wall_nx" size="0.005 0.21 0.075" pos="0.445 0 0.075" type="box" contype="0" conaffinity="0" rgba="0.55 0.55 0.6 0.35"/>
    <geom name="bin_plane_nx" size="0.075 0.075 0.01" pos="0.44 0 0.075" quat="0.707107 0 0.707107 0" type="plane" contype="0" conaffinity="0" group="3" rgba="0 0 0 0"/>
    <geom name="bin_wall_py" size="0.26 0.005 0.075" pos="0.7 0.205 0.075" type="box" contype="0" conaffinity="0" rgba="0.55 0.55 0.6 0.35"/>
    <geom name="bin_plane_py" size="0.075 0.075 0.01" pos="0.7 0.21 0.075" quat="0.707107 0.707107 0 0" type="plane" contype="0" conaffinity="0" group="3" rgba="0 0 0 0"/>
    <geom name="bin_wall_ny" size="0.26 0.005 0.075" pos="0.7 -0.205 0.075" type="box" contype="0" conaffinity="0" rgba="0.55 0.55 0.6 0.35"/>
    <geom name="bin_plane_ny" size="0.075 0.075 0.01" pos="0.7 -0.21 0.075" quat="0.707107 -0.707107 0 0" type="plane" contype="0" conaffinity="0" group="3" rgba="0 0 0 0"/>
  </worldbody>
</mujoco>
