<?xml version="1.0"?>
<!-- WidowX 250 6DOF (wx250s), written for lerobot-egoavflow from the vendor's public kinematic table.
     Joint origins and limits are the vendor's; link geometry is boxes sized like the real links
     (collision = visual); inertias are those of the boxes at uniform density with the link's mass.
     Fingers: two independent prismatic joints, value = distance of each jaw from the centre line
     (0.015..0.037 m, jaw 30..74 mm); couple them in the controller. Tool point: ee_gripper_link. -->
<robot name="wx250s">
  <!-- MuJoCo reads this element: keep visual geoms (collision = visual here) and keep every body. -->
  <mujoco>
    <compiler discardvisual="false" fusestatic="false"/>
  </mujoco>
  <material name="black"><color rgba="0.15 0.15 0.15 1"/></material>
  <material name="grey"><color rgba="0.55 0.55 0.55 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.033" rpy="0 0 0"/>
      <mass value="0.54"/>
      <inertia ixx="8.4402e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="7.4052e-04" iyz="0.0000e+00" izz="1.1925e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.033" rpy="0 0 0"/>
      <geometry><box size="0.11 0.12 0.066"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.033" rpy="0 0 0"/>
      <geometry><box size="0.11 0.12 0.066"/></geometry>
    </collision>
  </link>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.48"/>
      <inertia ixx="5.0000e-04" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.9600e-04" iyz="0.0000e+00" izz="5.9600e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.07 0.1 0.05"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.07 0.1 0.05"/></geometry>
    </collision>
  </link>
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="0.024875 0 0.125" rpy="0 0 0"/>
      <mass value="0.43"/>
      <inertia ixx="2.5875e-03" ixy="0.0000e+00" ixz="-4.8906e-04" iyy="2.6696e-03" iyz="0.0000e+00" izz="2.2722e-04"/>
    </inertial>
    <visual>
      <origin xyz="0.024875 0 0.125" rpy="0 0.1964338367 0"/>
      <geometry><box size="0.04 0.045 0.27"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0.024875 0 0.125" rpy="0 0.1964338367 0"/>
      <geometry><box size="0.04 0.045 0.27"/></geometry>
    </collision>
  </link>
  <link name="upper_forearm_link">
    <inertial>
      <origin xyz="0.0775 0 0" rpy="0 0 0"/>
      <mass value="0.23"/>
      <inertia ixx="6.1333e-05" ixy="0.0000e+00" ixz="0.0000e+00" iyy="7.5948e-04" iyz="0.0000e+00" izz="7.5948e-04"/>
    </inertial>
    <visual>
      <origin xyz="0.0775 0 0" rpy="0 0 0"/>
      <geometry><box size="0.195 0.04 0.04"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0.0775 0 0" rpy="0 0 0"/>
      <geometry><box size="0.195 0.04 0.04"/></geometry>
    </collision>
  </link>
  <link name="lower_forearm_link">
    <inertial>
      <origin xyz="0.045 0 0" rpy="0 0 0"/>
      <mass value="0.22"/>
      <inertia ixx="6.8292e-05" ixy="0.0000e+00" ixz="0.0000e+00" iyy="1.7096e-04" iyz="0.0000e+00" izz="1.9433e-04"/>
    </inertial>
    <visual>
      <origin xyz="0.045 0 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.05 0.035"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0.045 0 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.05 0.035"/></geometry>
    </collision>
  </link>
  <link name="wrist_link">
    <inertial>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <mass value="0.084"/>
      <inertia ixx="1.7150e-05" ixy="0.0000e+00" ixz="0.0000e+00" iyy="5.3375e-05" iyz="0.0000e+00" izz="5.3375e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.035 0.035"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0.025 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.035 0.035"/></geometry>
    </collision>
  </link>
  <link name="gripper_link">
    <inertial>
      <origin xyz="0.03607594937 0 0" rpy="0 0 0"/>
      <mass value="0.11"/>
      <inertia ixx="4.3066e-05" ixy="0.0000e+00" ixz="0.0000e+00" iyy="5.2271e-05" iyz="0.0000e+00" izz="7.5942e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.03 0 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.045 0.035"/></geometry>
      <material name="black"/>
    </visual>
    <visual>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <geometry><box size="0.012 0.1 0.02"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0.03 0 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.045 0.035"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <geometry><box size="0.012 0.1 0.02"/></geometry>
    </collision>
  </link>
  <link name="left_finger_link">
    <inertial>
      <origin xyz="0.011 0.005 0" rpy="0 0 0"/>
      <mass value="0.016"/>
      <inertia ixx="6.6667e-07" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.8853e-06" iyz="0.0000e+00" izz="2.4853e-06"/>
    </inertial>
    <visual>
      <origin xyz="0.011 0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.042 0.01 0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.011 0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.042 0.01 0.02"/></geometry>
    </collision>
  </link>
  <link name="right_finger_link">
    <inertial>
      <origin xyz="0.011 -0.005 0" rpy="0 0 0"/>
      <mass value="0.016"/>
      <inertia ixx="6.6667e-07" ixy="0.0000e+00" ixz="0.0000e+00" iyy="2.8853e-06" iyz="0.0000e+00" izz="2.4853e-06"/>
    </inertial>
    <visual>
      <origin xyz="0.011 -0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.042 0.01 0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.011 -0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.042 0.01 0.02"/></geometry>
    </collision>
  </link>
  <link name="ee_gripper_link">
  </link>
  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.072" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141582654" upper="3.141582654" effort="4.1" velocity="3.141592654"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.03865" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.88496" upper="1.98968" effort="8.2" velocity="3.141592654"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="upper_forearm_link"/>
    <origin xyz="0.04975 0 0.25" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.14675" upper="1.6057" effort="8.2" velocity="3.141592654"/>
  </joint>
  <joint name="forearm_roll" type="revolute">
    <parent link="upper_forearm_link"/>
    <child link="lower_forearm_link"/>
    <origin xyz="0.175 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.141582654" upper="3.141582654" effort="4.1" velocity="3.141592654"/>
  </joint>
  <joint name="wrist_angle" type="revolute">
    <parent link="lower_forearm_link"/>
    <child link="wrist_link"/>
    <origin xyz="0.075 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.74533" upper="2.14675" effort="4.1" velocity="3.141592654"/>
  </joint>
  <joint name="wrist_rotate" type="revolute">
    <parent link="wrist_link"/>
    <child link="gripper_link"/>
    <origin xyz="0.065 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.141582654" upper="3.141582654" effort="1.5" velocity="3.141592654"/>
  </joint>
  <joint name="ee_gripper" type="fixed">
    <parent link="gripper_link"/>
    <child link="ee_gripper_link"/>
    <origin xyz="0.093575 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="left_finger" type="prismatic">
    <parent link="gripper_link"/>
    <child link="left_finger_link"/>
    <origin xyz="0.066 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.015" upper="0.037" effort="5" velocity="0.1"/>
  </joint>
  <joint name="right_finger" type="prismatic">
    <parent link="gripper_link"/>
    <child link="right_finger_link"/>
    <origin xyz="0.066 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.015" upper="0.037" effort="5" velocity="0.1"/>
  </joint>
</robot>
