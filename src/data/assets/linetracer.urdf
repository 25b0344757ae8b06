<?xml version="1.0"?>
<!-- A small differential-drive line tracer for data/linetracer/scene.py.
     base_link's origin is the middle of the wheel axle, at wheel-centre height (0.03 m), x forward,
     y left. Two driven wheels (radius 0.03 m, 0.10 m apart) on continuous joints about y, a
     frictionless ball caster at the rear, and a massless-looking `camera` frame 0.10 m ahead of
     the axle and 0.08 m above the floor from which the downward camera looks. The chassis ends
     0.05 m ahead of the axle so that it stays out of the camera's view. -->
<robot name="linetracer">
  <material name="body"><color rgba="0.2 0.4 0.8 1"/></material>
  <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="-0.01 0 0.01"/>
      <mass value="0.4"/>
      <inertia ixx="0.00024" ixy="0" ixz="0" iyy="0.00051" iyz="0" izz="0.00069"/>
    </inertial>
    <visual>
      <origin xyz="-0.01 0 0.01"/>
      <geometry><box size="0.12 0.08 0.03"/></geometry>
      <material name="body"/>
    </visual>
    <collision>
      <origin xyz="-0.01 0 0.01"/>
      <geometry><box size="0.12 0.08 0.03"/></geometry>
    </collision>
  </link>

  <link name="left_wheel">
    <contact><lateral_friction value="1.0"/></contact>  <!-- rubber; with the floor's 1.0 the wheels grip -->
    <inertial>
      <mass value="0.05"/>
      <inertia ixx="0.0000122" ixy="0" ixz="0" iyy="0.0000225" iyz="0" izz="0.0000122"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.03" length="0.015"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.03" length="0.015"/></geometry>
    </collision>
  </link>
  <joint name="left_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="left_wheel"/>
    <origin xyz="0 0.05 0"/>
    <axis xyz="0 1 0"/>
  </joint>

  <link name="right_wheel">
    <contact><lateral_friction value="1.0"/></contact>  <!-- rubber; with the floor's 1.0 the wheels grip -->
    <inertial>
      <mass value="0.05"/>
      <inertia ixx="0.0000122" ixy="0" ixz="0" iyy="0.0000225" iyz="0" izz="0.0000122"/>
    </inertial>
    <visual>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.03" length="0.015"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.03" length="0.015"/></geometry>
    </collision>
  </link>
  <joint name="right_wheel_joint" type="continuous">
    <parent link="base_link"/>
    <child link="right_wheel"/>
    <origin xyz="0 -0.05 0"/>
    <axis xyz="0 1 0"/>
  </joint>

  <!-- Ball caster: no friction, so it slides and only the wheels steer. -->
  <link name="caster">
    <contact>
      <lateral_friction value="0"/>
      <rolling_friction value="0"/>
      <spinning_friction value="0"/>
    </contact>
    <inertial>
      <mass value="0.01"/>
      <inertia ixx="0.0000009" ixy="0" ixz="0" iyy="0.0000009" iyz="0" izz="0.0000009"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.015"/></geometry>
      <material name="tyre"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.015"/></geometry>
    </collision>
  </link>
  <joint name="caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="caster"/>
    <origin xyz="-0.055 0 -0.015"/>
  </joint>

  <!-- Camera frame: x forward, z up; the camera looks along -z. -->
  <link name="camera">
    <inertial>
      <mass value="0.001"/>
      <inertia ixx="0.0000001" ixy="0" ixz="0" iyy="0.0000001" iyz="0" izz="0.0000001"/>
    </inertial>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="base_link"/>
    <child link="camera"/>
    <origin xyz="0.10 0 0.05"/>
  </joint>
</robot>
