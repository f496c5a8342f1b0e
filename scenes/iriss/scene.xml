<mujoco model="iriss (true world)">
  <compiler angle="radian" meshdir="assets"/>

  <asset>
    <mesh name="tool_mesh" content_type="model/stl" file="ia_tip.stl"/>
  </asset>

  <worldbody>
    <geom size="2 2 0.1" type="plane" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>
    <light pos="0 0 3"/>
    <body name="link1_link" pos="-0.00032 0 0" quat="0.7127 -0.701469 0 0">
      <inertial pos="0 0 0" mass="0.4" diaginertia="0.0002 0.0002 0.0002"/>
      <joint name="joint1_joint" range="-2 2" pos="0.00032 0 0" axis="0 -0.999874 0.0158818" limited="true"/>
      <geom name="link1_geom0" size="0.04 0.0125" pos="0 0.1625 0" quat="0.707107 0.707107 0 0" type="cylinder" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom1" size="0.015 0.0125 0.008" pos="0 0.1375 0" type="box" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom2" size="0.005 0.02084" pos="0.090525 0.075965 0" quat="0.707107 0.541696 0.454495 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom3" size="0.005 0.0208349" pos="0.059085 0.102345 0" quat="0.707107 0.35347 0.612421 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom4" size="0.005 0.0208369" pos="0.02052 0.11638 0" quat="0.707107 0.122846 0.696354 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom5" size="0.005 0.0208369" pos="-0.02052 0.11638 0" quat="0.707107 -0.122846 0.696354 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom6" size="0.005 0.0208349" pos="-0.059085 0.102345 0" quat="0.707107 -0.35347 0.612421 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom name="link1_geom7" size="0.005 0.02084" pos="-0.090525 0.075965 0" quat="0.707107 -0.541696 0.454495 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <body name="link2_link" pos="0 0 0.00015" quat="0.726134 0.687511 0.00521981 0.00551305">
        <inertial pos="0 0 0" mass="0.3" diaginertia="0.0001 0.0001 0.0001"/>
        <joint name="joint2_joint" range="-2 2" pos="0 -0.000149776 -8.19025e-06" axis="0 0.998508 0.0546016" limited="true"/>
        <geom name="link2_geom0" size="0.018 0.012 0.01" pos="0 0 -0.12" type="box" contype="0" conaffinity="0" group="1" rgba="0.3 0.3 0.35 1"/>
        <geom name="link2_geom1" size="0.008 0.005 0.045" pos="0 0.018 -0.065" type="box" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
        <body name="link3_link" pos="0.00113 0 -0.00046" quat="0.999914 0.0130896 0 0">
          <inertial pos="0 0 -0.01" mass="0.1" diaginertia="2e-05 2e-05 2e-06"/>
          <joint name="joint3_joint" type="slide" range="0.005 0.022" pos="-0.00113 1.20414e-05 0.000459842" axis="0 0.0261769 0.999657" limited="true"/>
          <geom name="link3_geom0" size="0.007 0.007 0.02" pos="0 0 -0.052" type="box" contype="0" conaffinity="0" group="1" rgba="0.9 0.9 0.92 1"/>
          <geom name="link3_geom1" size="0.006 0.003 0.01" pos="0 0.01 -0.06" type="box" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
          <body name="link4_link" pos="-0.00034 -3.99998e-05 -1.25663e-07" quat="0.999913 0.00157066 -0.0130896 -2.05611e-05">
            <inertial pos="0 0 -0.005" mass="0.02" diaginertia="2e-06 2e-06 1e-07"/>
            <joint name="joint4_joint" range="-3.14159 3.14159" pos="0.000339883 4e-05 -8.90016e-06" axis="0.0261768 0.00314159 0.999652" limited="true"/>
            <geom name="link4_geom0" size="0.00045 0.01025" pos="0 0 -0.01975" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.75 0.75 0.8 1"/>
            <geom name="link4_geom1" size="0.004 0.0235" pos="0 0 -0.0515" type="cylinder" contype="0" conaffinity="0" group="1" rgba="0.55 0.6 0.7 1"/>
            <geom name="tool_geom" quat="1 0 0 0" type="mesh" contype="0" conaffinity="0" group="1" rgba="0.75 0.75 0.8 1" mesh="tool_mesh"/>
            <site name="tool_tip_site" size="0.006" rgba="0.2 0.4 1 1"/>
            <body name="payload_link">
              <inertial pos="0 0 0" mass="1e-06" diaginertia="1e-09 1e-09 1e-09"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="device_link" pos="0.00291502 0.00730842 0.0102531" quat="0.167551 -0.683673 -0.155327 0.693102">
      <geom name="lens_housing" size="0.0165 0.03" pos="0 0 -0.0643" type="cylinder" contype="0" conaffinity="0" group="2" rgba="0.15 0.15 0.15 1"/>
      <geom name="scan_head" size="0.06 0.045 0.05" pos="0 0 -0.1443" type="box" contype="0" conaffinity="0" group="2" rgba="0.85 0.85 0.85 1"/>
      <site name="device_site" size="0.01"/>
    </body>
  </worldbody>
</mujoco>
