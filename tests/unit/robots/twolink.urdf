<?xml version="1.0"?>
<robot name="twolink">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="base">
    <visual><geometry><box size="0.1 0.1 0.02"/></geometry><material name="grey"/></visual>
  </link>
  <link name="upper">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="1e-4" iyy="1e-4" izz="2e-5" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <collision><geometry><cylinder radius="0.02" length="0.1"/></geometry></collision>
  </link>
  <link name="tool">
    <visual><geometry><mesh filename="tool.stl" scale="0.001 0.001 0.001"/></geometry></visual>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.045" rpy="0 0 1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.9" upper="1.9" velocity="3.14" effort="2.9"/>
    <dynamics damping="0.1" friction="0.01"/>
  </joint>
  <joint name="wrist" type="continuous">
    <parent link="upper"/><child link="tool"/>
    <limit velocity="6" effort="1"/>
  </joint>
</robot>
