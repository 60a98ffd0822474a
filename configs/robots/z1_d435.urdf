<?xml version="1.0"?>
<!-- Unitree Z1 with a RealSense D435 on a bracket at the flange, written for lerobot-egoavflow from the
     vendor's public kinematic table. Links are cylinders (radius 0.02..0.0325 m) and boxes sized like
     the real ones (collision = visual); inertias are those of the primitives at uniform density with the
     link's mass. Camera: camera_mount_link = screw point on the bracket (link06 + (0.15, 0, 0.05)),
     camera_link = front glass 0.025 m ahead (D435 body 90 x 25 x 25 mm behind it), optical frame
     camera_color_optical_frame (x right, y down, z forward = camera_link x). -->
<robot name="z1_d435">
  <!-- MuJoCo reads this element: keep visual geoms (collision = visual here) and keep every body. -->
  <mujoco>
    <compiler discardvisual="false" fusestatic="false"/>
  </mujoco>
  <material name="silver"><color rgba="0.75 0.75 0.78 1"/></material>
  <material name="darkgrey"><color rgba="0.2 0.2 0.22 1"/></material>
  <link name="link00">
    <inertial>
      <origin xyz="0 0 0.02925" rpy="0 0 0"/>
      <mass value="0.47"/>
      <inertia ixx="2.5815e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.5815e-04" iyz="0.0000e+00" izz="2.4822e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02925" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.0585"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.02925" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.0585"/></geometry>
    </collision>
  </link>
  <link name="link01">
    <inertial>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <mass value="0.67"/>
      <inertia ixx="2.8998e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.8998e-04" iyz="0.0000e+00" izz="3.5384e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.045"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.045"/></geometry>
    </collision>
  </link>
  <link name="link02">
    <inertial>
      <origin xyz="-0.1776694915 0 0" rpy="0 0 0"/>
      <mass value="1.53"/>
      <inertia ixx="1.0220e-03" ixy="0.0000e+00" ixz="0.0000e+00" iyy="3.1365e-02" iyz="0.0000e+00" izz="3.1797e-02"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.03" length="0.1"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="-0.175 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.0225" length="0.29"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="-0.35 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.09"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.03" length="0.1"/></geometry>
    </collision>
    <collision>
      <origin xyz="-0.175 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.0225" length="0.29"/></geometry>
    </collision>
    <collision>
      <origin xyz="-0.35 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.09"/></geometry>
    </collision>
  </link>
  <link name="link03">
    <inertial>
      <origin xyz="0.08613972959 0 0.04623429726" rpy="0 0 0"/>
      <mass value="0.73"/>
      <inertia ixx="3.6333e-04" ixy="0.0000e+00" ixz="-5.1979e-04" iyy="3.6222e-03" iyz="0.0000e+00" izz="3.4679e-03"/>
    </inertial>
    <visual>
      <origin xyz="0.02 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.05 0.05 0.06"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="0.13 0 0.057" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.02" length="0.18"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.05 0.05 0.06"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.13 0 0.057" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.02" length="0.18"/></geometry>
    </collision>
  </link>
  <link name="link04">
    <inertial>
      <origin xyz="0.0124523507 0 0" rpy="0 0 0"/>
      <mass value="0.56"/>
      <inertia ixx="3.2663e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="4.6025e-04" iyz="0.0000e+00" izz="5.3409e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.075"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="0.035 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.025" length="0.07"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.570796327 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.075"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.035 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.025" length="0.07"/></geometry>
    </collision>
  </link>
  <link name="link05">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.39"/>
      <inertia ixx="2.1998e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.1998e-04" iyz="0.0000e+00" izz="2.0597e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.06"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.06"/></geometry>
    </collision>
  </link>
  <link name="link06">
    <inertial>
      <origin xyz="0.03778997529 0 0.005801068706" rpy="0 0 0"/>
      <mass value="0.34"/>
      <inertia ixx="1.5031e-04" ixy="0.0000e+00" ixz="-1.1452e-04" iyy="4.6963e-04" iyz="0.0000e+00" izz="4.2134e-04"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.026" length="0.05"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="0.054 0 0.0175" rpy="0 0 0"/>
      <geometry><box size="0.008 0.03 0.04"/></geometry>
      <material name="silver"/>
    </visual>
    <visual>
      <origin xyz="0.1075 0 0.035" rpy="0 0 0"/>
      <geometry><box size="0.115 0.03 0.005"/></geometry>
      <material name="silver"/>
    </visual>
    <collision>
      <origin xyz="0.025 0 0" rpy="0 1.570796327 0"/>
      <geometry><cylinder radius="0.026" length="0.05"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.054 0 0.0175" rpy="0 0 0"/>
      <geometry><box size="0.008 0.03 0.04"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.1075 0 0.035" rpy="0 0 0"/>
      <geometry><box size="0.115 0.03 0.005"/></geometry>
    </collision>
  </link>
  <link name="camera_mount_link">
  </link>
  <link name="camera_link">
    <inertial>
      <origin xyz="-0.0125 0 0" rpy="0 0 0"/>
      <mass value="0.072"/>
      <inertia ixx="5.2350e-05" ixy="0.0000e+00" ixz="0.0000e+00" iyy="7.5000e-06" iyz="0.0000e+00" izz="5.2350e-05"/>
    </inertial>
    <visual>
      <origin xyz="-0.0125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.025 0.09 0.025"/></geometry>
      <material name="darkgrey"/>
    </visual>
    <collision>
      <origin xyz="-0.0125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.025 0.09 0.025"/></geometry>
    </collision>
  </link>
  <link name="camera_color_optical_frame">
  </link>
  <joint name="joint1" type="revolute">
    <parent link="link00"/>
    <child link="link01"/>
    <origin xyz="0 0 0.0585" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.61799" upper="2.61799" effort="30" velocity="3.14"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link01"/>
    <child link="link02"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="2.96706" effort="60" velocity="3.14"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link02"/>
    <child link="link03"/>
    <origin xyz="-0.35 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.87979" upper="0" effort="30" velocity="3.14"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link03"/>
    <child link="link04"/>
    <origin xyz="0.218 0 0.057" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.51844" upper="1.51844" effort="30" velocity="3.14"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link04"/>
    <child link="link05"/>
    <origin xyz="0.07 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.3439" upper="1.3439" effort="30" velocity="3.14"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link05"/>
    <child link="link06"/>
    <origin xyz="0.0492 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.79253" upper="2.79253" effort="30" velocity="3.14"/>
  </joint>
  <joint name="camera_mount" type="fixed">
    <parent link="link06"/>
    <child link="camera_mount_link"/>
    <origin xyz="0.15 0 0.05" rpy="0 0 0"/>
  </joint>
  <joint name="camera_joint" type="fixed">
    <parent link="camera_mount_link"/>
    <child link="camera_link"/>
    <origin xyz="0.025 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="camera_color_optical_joint" type="fixed">
    <parent link="camera_link"/>
    <child link="camera_color_optical_frame"/>
    <origin xyz="0 0 0" rpy="-1.570796327 0 -1.570796327"/>
  </joint>
</robot>
