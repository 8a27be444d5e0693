<?xml version="1.0"?>
<robot name="itri_7dof">
  <material name="body"><color rgba="0.75 0.78 0.82 1"/></material>
  <material name="joint"><color rgba="0.2 0.35 0.8 1"/></material>
  <link name="base_link">
    <visual name="base">
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <geometry><box size="0.16 0.16 0.04"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <link name="link1_rz">
    <visual name="joint1_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.57079632679" upper="1.57079632679" velocity="1" effort="100"/>
  </joint>
  <link name="link1"/>
  <joint name="link1_dh" type="fixed">
    <parent link="link1_rz"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="-1.57079632679 0 0"/>
  </joint>
  <link name="link2_rz">
    <visual name="joint2_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="100"/>
  </joint>
  <link name="link2"/>
  <joint name="link2_dh" type="fixed">
    <parent link="link2_rz"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="1.57079632679 0 0"/>
  </joint>
  <link name="link3_rz">
    <visual name="joint3_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link3_d">
      <origin xyz="0 0 0.165" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.33"/></geometry>
      <material name="body"/>
    </visual>
    <visual name="link3_a">
      <origin xyz="0.02 0 0.33" rpy="0 1.57079632679 0"/>
      <geometry><cylinder radius="0.04" length="0.04"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.8" upper="1.8" velocity="1" effort="100"/>
  </joint>
  <link name="link3"/>
  <joint name="link3_dh" type="fixed">
    <parent link="link3_rz"/>
    <child link="link3"/>
    <origin xyz="0.04 0 0.33" rpy="-1.57079632679 0 0"/>
  </joint>
  <link name="link4_rz">
    <visual name="joint4_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link4_a">
      <origin xyz="-0.02 0 0" rpy="0 1.57079632679 0"/>
      <geometry><cylinder radius="0.04" length="0.04"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1" effort="100"/>
  </joint>
  <link name="link4"/>
  <joint name="link4_dh" type="fixed">
    <parent link="link4_rz"/>
    <child link="link4"/>
    <origin xyz="-0.04 0 0" rpy="1.57079632679 0 0"/>
  </joint>
  <link name="link5_rz">
    <visual name="joint5_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link5_d">
      <origin xyz="0 0 0.145" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.29"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="1" effort="100"/>
  </joint>
  <link name="link5"/>
  <joint name="link5_dh" type="fixed">
    <parent link="link5_rz"/>
    <child link="link5"/>
    <origin xyz="0 0 0.29" rpy="-1.57079632679 0 0"/>
  </joint>
  <link name="link6_rz">
    <visual name="joint6_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.57079632679" upper="1.57079632679" velocity="1" effort="100"/>
  </joint>
  <link name="link6"/>
  <joint name="link6_dh" type="fixed">
    <parent link="link6_rz"/>
    <child link="link6"/>
    <origin xyz="0 0 0" rpy="1.57079632679 0 0"/>
  </joint>
  <link name="link7_rz">
    <visual name="joint7_motor">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.046" length="0.104"/></geometry>
      <material name="joint"/>
    </visual>
    <visual name="link7_d">
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.16"/></geometry>
      <material name="body"/>
    </visual>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6"/>
    <child link="link7_rz"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.2" upper="1.2" velocity="1" effort="100"/>
  </joint>
  <link name="link7"/>
  <joint name="link7_dh" type="fixed">
    <parent link="link7_rz"/>
    <child link="link7"/>
    <origin xyz="0 0 0.16" rpy="0 0 0"/>
  </joint>
  <link name="ee_link"/>
  <joint name="ee_fixed" type="fixed">
    <parent link="link7"/>
    <child link="ee_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
