<?xml version="1.0"?>
<!-- A small 3-joint arm for the robot-file tests: pan, lift, elbow. Written
     the way published descriptions are (materials by name, a dummy TCP frame,
     a transmission), kept in its own folder as a vendor package would be. -->
<robot name="threelink">
  <material name="blue"><color rgba="0.2 0.3 0.8 1"/></material>

  <link name="base">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="2e-4" iyy="2e-4" izz="2e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02"/>
      <geometry><box size="0.08 0.08 0.04"/></geometry>
      <material name="blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.02"/>
      <geometry><box size="0.08 0.08 0.04"/></geometry>
    </collision>
  </link>

  <link name="turret">
    <inertial>
      <origin xyz="0 0 0.02"/>
      <mass value="0.08"/>
      <inertia ixx="3e-5" iyy="3e-5" izz="2e-5" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual><geometry><cylinder radius="0.02" length="0.04"/></geometry><material name="blue"/></visual>
  </link>

  <link name="upper">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="0.06"/>
      <inertia ixx="5e-5" iyy="5e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><box size="0.02 0.02 0.1"/></geometry>
      <material name="orange"><color rgba="1 0.5 0 1"/></material>
    </visual>
  </link>

  <link name="fore">
    <inertial>
      <origin xyz="0 0 0.04"/>
      <mass value="0.04"/>
      <inertia ixx="2e-5" iyy="2e-5" izz="5e-6" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0.04"/>
      <geometry><sphere radius="0.015"/></geometry>
    </collision>
  </link>

  <link name="tcp">
    <inertial>
      <mass value="1e-9"/>
      <inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="pan" type="revolute">
    <parent link="base"/><child link="turret"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" effort="2.94" velocity="4.7"/>
    <dynamics damping="0.05" friction="0.01"/>
  </joint>

  <joint name="lift" type="revolute">
    <parent link="turret"/><child link="upper"/>
    <origin xyz="0 0 0.04"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="2.94" velocity="4.7"/>
  </joint>

  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0 0 0.1"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.2" upper="2.2" effort="2.94" velocity="4.7"/>
  </joint>

  <joint name="tcp_joint" type="fixed">
    <parent link="fore"/><child link="tcp"/>
    <origin xyz="0 0 0.08"/>
  </joint>

  <transmission name="pan_trans">
    <type>transmission_interface/SimpleTransmission</type>
  </transmission>
</robot>
