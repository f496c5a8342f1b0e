<mujoco model="ar607 (true world)">
  <compiler angle="radian"/>

  <worldbody>
    <geom size="2 2 0.1" type="plane" contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>
    <light pos="0 0 3"/>
    <body name="link1_link" pos="0.03983 0 0.3415" quat="-0.706983 0.70723 0 0">
      <inertial pos="0 0.12 0" mass="9" diaginertia="0.06 0.05 0.06"/>
      <joint name="joint1_joint" stiffness="65108.8" range="-2.96 2.96" pos="-0.03983 0.3415 0.000119206" axis="0 -1 -0.000349066" limited="true"/>
      <geom size="0.07 0.17075" pos="-0.03983 0.17075 5.9603e-05" quat="0.70723 -0.706983 0 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <geom size="0.07 0.019915" pos="-0.019915 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
      <body name="link2_link" pos="-0.000288178 -0.27519 0" quat="-0.706736 0.000123349 -0.000123478 0.707477">
        <inertial pos="-0.1375 0 0" mass="6" diaginertia="0.012 0.045 0.045"/>
        <joint name="joint2_joint" stiffness="65108.8" range="-1.9 1.2" pos="-0.27519 0 0" axis="0 -0.000349066 1" limited="true"/>
        <geom size="0.055 0.137595" pos="-0.137595 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
        <body name="link3_link" pos="0.0250599 -6.99806e-05 -0.00022" quat="0.707353 -0.706859 0.000986962 -0.000987652">
          <inertial pos="-0.0125 0 0" mass="3.5" diaginertia="0.008 0.008 0.008"/>
          <joint name="joint3_joint" stiffness="29841.6" range="-1.2 2.6" pos="-0.02506 -0.00022 1.53589e-07" axis="0 -1 0.000698132" limited="true"/>
          <geom size="0.05 0.01253" pos="-0.01253 0 0" quat="0.707107 0 -0.707107 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
          <body name="link4_link" pos="-0.00015 1.0472e-07 0.28056" quat="0.706736 0.707477 -0.000246956 -0.000246698">
            <inertial pos="0 -0.14 0" mass="3" diaginertia="0.02 0.004 0.02"/>
            <joint name="joint4_joint" stiffness="22294.1" range="-3.3 3.3" pos="0.00015 -0.28056 0.000293802" axis="0 0.999999 -0.0010472" limited="true"/>
            <geom size="0.045 0.14028" pos="0.00015 -0.14028 0.000146901" quat="0.707477 0.706736 0 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
            <body name="link5_link" pos="0.00021 3.66519e-08 -0.00017" quat="-0.706983 0.70723 6.17175e-05 -6.16959e-05">
              <inertial pos="0 0 0" mass="1.2" diaginertia="0.0015 0.0015 0.0015"/>
              <joint name="joint5_joint" stiffness="5395.08" range="-2 2" pos="-0.00021 -0.00017 -5.93412e-08" axis="0 -1 -0.000349066" limited="true"/>
              <body name="link6_link" pos="-0.000562155 -0.000912623 0.0859514" quat="0.999973 -0.000806791 -0.00322357 -0.00662963">
                <inertial pos="0 0 0.05" mass="0.8" diaginertia="0.001 0.001 0.001"/>
                <joint name="joint6_joint" stiffness="9678.34" range="-6.2 6.2" pos="-5.04781e-06 0.00105501 -0.0859517" axis="0.00645767 -0.0015708 0.999978" limited="true"/>
                <geom size="0.035 0.0429757" pos="0.000272475 0.000987504 -0.0429769" quat="0.003323 -0.236352 -0.971662 0" type="capsule" contype="0" conaffinity="0" group="1" rgba="0.95 0.55 0.1 1"/>
                <site name="smr_a_site" size="0.006" pos="0.0500025 -2.6421e-06 0.0800128" rgba="0.2 0.4 1 1"/>
                <site name="smr_b_site" size="0.006" pos="-0.0249979 0.0429893 0.0600072" rgba="0.2 0.4 1 1"/>
                <site name="smr_c_site" size="0.006" pos="-0.0249739 -0.0429811 0.0399859" rgba="0.2 0.4 1 1"/>
                <body name="payload_link" pos="0.03 0 0.06">
                  <inertial pos="0 0 0" mass="1e-06" diaginertia="1e-09 1e-09 1e-09"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="device_link" pos="2.75907 1.93312 0.287055" quat="0.0141791 0.0310041 0.0105489 0.999363">
      <geom size="0.004 0.004" type="cylinder" contype="0" conaffinity="0" group="2" rgba="0.2 0.2 0.2 1"/>
      <site name="device_site" size="0.01"/>
    </body>
  </worldbody>
</mujoco>
