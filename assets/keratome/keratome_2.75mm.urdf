<?xml version="1.0"?>
<robot name="keratome_2.75mm">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="x_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="y_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="z_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="yaw_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="pitch_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <link name="blade_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <joint name="tool_x" type="prismatic">
    <parent link="base"/>
    <child link="x_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.016" upper="0.016" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="tool_y" type="prismatic">
    <parent link="x_link"/>
    <child link="y_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.016" upper="0.016" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="tool_z" type="prismatic">
    <parent link="y_link"/>
    <child link="z_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.002" upper="0.03" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="tool_yaw" type="revolute">
    <parent link="z_link"/>
    <child link="yaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="tool_pitch" type="revolute">
    <parent link="yaw_link"/>
    <child link="pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.4" upper="1.4" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <joint name="tool_roll" type="revolute">
    <parent link="pitch_link"/>
    <child link="blade_tip"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="1000" velocity="100"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <link name="blade">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="blade_2.75mm.glb"/></geometry>
    </visual>
  </link>
  <link name="shaft">
    <inertial>
      <origin xyz="0.00608599889 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="shaft.glb"/></geometry>
    </visual>
  </link>
  <link name="handle">
    <inertial>
      <origin xyz="0.0180859989 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="handle.glb"/></geometry>
    </visual>
  </link>
  <joint name="blade_fixed" type="fixed">
    <parent link="blade_tip"/>
    <child link="blade"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="shaft_fixed" type="fixed">
    <parent link="blade_tip"/>
    <child link="shaft"/>
    <origin xyz="-0.00608599889 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="handle_fixed" type="fixed">
    <parent link="blade_tip"/>
    <child link="handle"/>
    <origin xyz="-0.0180859989 0 0" rpy="0 0 0"/>
  </joint>
</robot>
