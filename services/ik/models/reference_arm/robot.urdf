<?xml version="1.0"?>
<!--
  colonypick reference arm: a 3D-printed desktop arm of the HowToMechatronics kind with a syringe
  pipette on the tool and a USB camera at the rear of the tool. Written by the colonypick project
  (MIT). Dimensions and conventions: robots/README.md.

  Frames: base_link origin on the table, directly under the base yaw axis; x forward (towards the
  plate), y left, z up. Every joint's zero is its servo's centre; limits are the servo travel
  around that centre (MG996R-class servos, 180 degrees of travel).
  Zero pose: upper arm vertical, forearm horizontal pointing forward, tool bent 45 deg down from
  the forearm (syringe pointing forward and down).
-->
<robot name="colonypick_reference_arm">

  <material name="pla_white"><color rgba="0.92 0.92 0.92 1"/></material>
  <material name="pla_orange"><color rgba="0.95 0.55 0.15 1"/></material>
  <material name="steel"><color rgba="0.6 0.6 0.65 1"/></material>

  <!-- Fixed base: printed housing with the yaw servo, on the table. -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.45"/>
      <inertia ixx="6.0e-4" ixy="0" ixz="0" iyy="6.0e-4" iyz="0" izz="9.0e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.05"/></geometry>
      <material name="pla_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.05"/></geometry>
    </collision>
  </link>

  <!-- Turntable driven by the base yaw servo (servo channel 0). -->
  <joint name="base_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="turntable"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5708" upper="1.5708" effort="1.1" velocity="5.2"/>
  </joint>

  <link name="turntable">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.12"/>
      <inertia ixx="6.0e-5" ixy="0" ixz="0" iyy="6.0e-5" iyz="0" izz="8.0e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.06 0.05 0.04"/></geometry>
      <material name="pla_orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.06 0.05 0.04"/></geometry>
    </collision>
  </link>

  <!-- Shoulder servo (channel 1), 90 mm above the table. Positive tilts the upper arm forward. -->
  <joint name="shoulder_pitch" type="revolute">
    <parent link="turntable"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.04" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="1.1" velocity="5.2"/>
  </joint>

  <!-- Upper arm: 120 mm between the shoulder and elbow axes. -->
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <mass value="0.11"/>
      <inertia ixx="1.4e-4" ixy="0" ixz="0" iyy="1.4e-4" iyz="0" izz="1.5e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><box size="0.03 0.04 0.135"/></geometry>
      <material name="pla_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><box size="0.03 0.04 0.135"/></geometry>
    </collision>
  </link>

  <!-- Elbow servo (channel 2). At zero the forearm is at right angles to the upper arm; positive
       bends it further down, negative straightens the arm (-90 deg: arm straight). -->
  <joint name="elbow_pitch" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 0.12" rpy="0 1.5708 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.3090" effort="1.1" velocity="5.2"/>
  </joint>

  <!-- Forearm: 120 mm between the elbow and wrist axes, along its local +z
       (horizontal, pointing forward, at the zero pose). -->
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <mass value="0.09"/>
      <inertia ixx="1.1e-4" ixy="0" ixz="0" iyy="1.1e-4" iyz="0" izz="1.2e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><box size="0.025 0.035 0.13"/></geometry>
      <material name="pla_orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><box size="0.025 0.035 0.13"/></geometry>
    </collision>
  </link>

  <!-- Wrist servo (channel 3). The servo horn is mounted so that at zero the tool is bent 45 deg
       down from the forearm: the +-90 deg travel then covers the syringe pointing straight down
       over the whole source dish. Positive bends the tool further down. -->
  <joint name="wrist_pitch" type="revolute">
    <parent link="forearm"/>
    <child link="tool"/>
    <origin xyz="0 0 0.12" rpy="0 0.7854 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="1.1" velocity="5.2"/>
  </joint>

  <!-- Tool: the syringe carrier. Its local +z is the syringe axis, pointing out of the needle.
       Local -x is the camera side (up at the zero pose). -->
  <link name="tool">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.08"/>
      <inertia ixx="3.0e-5" ixy="0" ixz="0" iyy="3.0e-5" iyz="0" izz="1.0e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
      <material name="pla_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.008" length="0.05"/></geometry>
    </collision>
  </link>

  <!-- Syringe needle tip: 60 mm from the wrist axis along the syringe axis. -->
  <joint name="syringe_tip_joint" type="fixed">
    <parent link="tool"/>
    <child link="syringe_tip"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/>
  </joint>

  <link name="syringe_tip">
    <visual>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0005" length="0.01"/></geometry>
      <material name="steel"/>
    </visual>
  </link>

  <!-- Syringe plunger on a linear actuator along the syringe barrel (servo channel 4). It moves
       the plunger only, never the tip: the IK masks it. 0 = empty, 0.02 m = 1 ml drawn. -->
  <joint name="syringe_plunger" type="prismatic">
    <parent link="tool"/>
    <child link="plunger"/>
    <origin xyz="0 0 0.01" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="0.0" upper="0.02" effort="20" velocity="0.01"/>
  </joint>

  <link name="plunger">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1.0e-7" ixy="0" ixz="0" iyy="1.0e-7" iyz="0" izz="1.0e-7"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.004" length="0.02"/></geometry>
      <material name="pla_orange"/>
    </visual>
  </link>

  <!-- USB camera at the rear of the tool, 40 mm to the side of the syringe axis, looking along
       the syringe axis. camera_optical is the OpenCV optical frame: z out of the lens (parallel
       to the syringe), x right, y down in the image. -->
  <joint name="camera_joint" type="fixed">
    <parent link="tool"/>
    <child link="camera_link"/>
    <origin xyz="-0.04 0 0.01" rpy="0 0 0"/>
  </joint>

  <link name="camera_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="5.0e-6" ixy="0" ixz="0" iyy="5.0e-6" iyz="0" izz="5.0e-6"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.03 0.02"/></geometry>
      <material name="pla_white"/>
    </visual>
  </link>

  <joint name="camera_optical_joint" type="fixed">
    <parent link="camera_link"/>
    <child link="camera_optical"/>
    <origin xyz="0 0 0" rpy="0 0 -1.5708"/>
  </joint>

  <link name="camera_optical"/>
</robot>
