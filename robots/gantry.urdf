<?xml version="1.0"?>
<!--
  colonypick Cartesian gantry: three prismatic axes (x, y, z) over the table, a syringe pipette on
  the z carriage pointing down and a camera beside it. The paper's "future work" robot, written by
  the colonypick project (MIT) to show the IK method is robot-agnostic.

  Frames: base_link origin on the table at the corner of the travel; x along the long rail, y
  across, z up. Travel: x 0-300 mm, y 0-250 mm, z 0-120 mm (z = 0: carriage at its lowest).
-->
<robot name="colonypick_gantry">
  <link name="base_link">
    <inertial>
      <origin xyz="0.15 0.125 0.01" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.05"/>
    </inertial>
  </link>

  <!-- Gantry bridge on the x rails, 200 mm above the table. -->
  <joint name="axis_x" type="prismatic">
    <parent link="base_link"/>
    <child link="bridge"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0.0" upper="0.3" effort="50" velocity="0.1"/>
  </joint>
  <link name="bridge">
    <inertial>
      <origin xyz="0 0.125 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="4.0e-3" ixy="0" ixz="0" iyy="1.0e-4" iyz="0" izz="4.0e-3"/>
    </inertial>
  </link>

  <joint name="axis_y" type="prismatic">
    <parent link="bridge"/>
    <child link="carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.25" effort="50" velocity="0.1"/>
  </joint>
  <link name="carriage">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="2.0e-4" ixy="0" ixz="0" iyy="2.0e-4" iyz="0" izz="2.0e-4"/>
    </inertial>
  </link>

  <!-- The z slide: positive lifts the tool. At z = 0 the needle tip is 10 mm above the table. -->
  <joint name="axis_z" type="prismatic">
    <parent link="carriage"/>
    <child link="z_slide"/>
    <origin xyz="0 0 -0.13" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.12" effort="50" velocity="0.05"/>
  </joint>
  <link name="z_slide">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="1.0e-4" ixy="0" ixz="0" iyy="1.0e-4" iyz="0" izz="5.0e-5"/>
    </inertial>
  </link>

  <!-- Syringe pointing straight down; its tip frame's +z is the syringe axis (down). -->
  <joint name="syringe_tip_joint" type="fixed">
    <parent link="z_slide"/>
    <child link="syringe_tip"/>
    <origin xyz="0 0 -0.06" rpy="3.14159265 0 0"/>
  </joint>
  <link name="syringe_tip"/>

  <joint name="syringe_plunger" type="prismatic">
    <parent link="z_slide"/>
    <child link="plunger"/>
    <origin xyz="0 0 0.0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.02" effort="20" velocity="0.01"/>
  </joint>
  <link name="plunger">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1.0e-7" ixy="0" ixz="0" iyy="1.0e-7" iyz="0" izz="1.0e-7"/>
    </inertial>
  </link>

  <!-- Camera 50 mm beside the syringe, looking down (OpenCV optical frame). -->
  <joint name="camera_optical_joint" type="fixed">
    <parent link="z_slide"/>
    <child link="camera_optical"/>
    <origin xyz="0.05 0 0" rpy="3.14159265 0 -1.5707963"/>
  </joint>
  <link name="camera_optical"/>
</robot>
