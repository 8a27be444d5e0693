<?xml version="1.0"?>
<robot name="two_link">
  <material name="body"><color rgba="0.85 0.55 0.15 1"/></material>
  <material name="joint"><color rgba="0.2 0.35 0.8 1"/></material>
  <link name="base_link">
    <visual name="base">
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <geometry><box size="0.1 0.1 0.04"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <link name="link1_rz">
    <visual name="joint1_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02875" length="0.065"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link1_a">
      <origin xyz="0.16 0 0" rpy="0 1.57079632679 0"/>
      <geometry><cylinder radius="0.025" length="0.32"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159265359" upper="3.14159265359" velocity="1.2" effort="100"/>
  </joint>
  <link name="link1"/>
  <joint name="link1_dh" type="fixed">
    <parent link="link1_rz"/>
    <child link="link1"/>
    <origin xyz="0.32 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link2_rz">
    <visual name="joint2_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02875" length="0.065"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link2_a">
      <origin xyz="0.1075 0 0" rpy="0 1.57079632679 0"/>
      <geometry><cylinder radius="0.025" length="0.215"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159265359" upper="3.14159265359" velocity="1.28" effort="100"/>
  </joint>
  <link name="link2"/>
  <joint name="link2_dh" type="fixed">
    <parent link="link2_rz"/>
    <child link="link2"/>
    <origin xyz="0.215 0 0" rpy="0 0 0"/>
  </joint>
  <link name="ee_link"/>
  <joint name="ee_fixed" type="fixed">
    <parent link="link2"/>
    <child link="ee_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
