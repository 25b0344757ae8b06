<?xml version="1.0"?>
<!-- A two-link arm over a table for data/push/scene.py, seen from above. The base stands beside the
     table (its origin on the floor); both joints turn about z, so the arm moves in a horizontal
     plane, and a vertical pusher at the end of the forearm reaches down to 1 cm above the table:
     the end effector (`tip`) moves in the table plane at that fixed height. The links run above the
     objects (at most 6 cm tall), so only the pusher touches them. -->
<robot name="pusharm">
  <material name="arm"><color rgba="0.25 0.25 0.3 1"/></material>
  <material name="forearm"><color rgba="0.45 0.45 0.5 1"/></material>
  <material name="pusher"><color rgba="0.95 0.95 0.95 1"/></material>

  <link name="base_link">
    <inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual>
      <origin xyz="0 0 0.06"/>
      <geometry><cylinder radius="0.03" length="0.12"/></geometry>
      <material name="arm"/>
    </visual>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="base_link"/><child link="upper_arm"/>
    <origin xyz="0 0 0.12"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="200" velocity="20"/>
  </joint>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0.165 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0091" iyz="0" izz="0.0091"/>
    </inertial>
    <visual>
      <origin xyz="0.165 0 0"/>
      <geometry><box size="0.33 0.03 0.02"/></geometry>
      <material name="arm"/>
    </visual>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/><child link="forearm"/>
    <origin xyz="0.33 0 -0.025"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="200" velocity="20"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0.165 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0055" iyz="0" izz="0.0055"/>
    </inertial>
    <visual>
      <origin xyz="0.165 0 0"/>
      <geometry><box size="0.33 0.025 0.02"/></geometry>
      <material name="forearm"/>
    </visual>
  </link>

  <!-- The pusher: a rod from the forearm's end down to 1 cm above the table (z = 0.12 - 0.025 - 0.085). -->
  <joint name="wrist" type="fixed">
    <parent link="forearm"/><child link="pusher"/>
    <origin xyz="0.33 0 -0.0425"/>
  </joint>
  <link name="pusher">
    <contact><lateral_friction value="0.3"/></contact>
    <inertial><mass value="0.1"/><inertia ixx="0.00006" ixy="0" ixz="0" iyy="0.00006" iyz="0" izz="0.00001"/></inertial>
    <visual>
      <geometry><cylinder radius="0.015" length="0.085"/></geometry>
      <material name="pusher"/>
    </visual>
    <collision>
      <geometry><cylinder radius="0.015" length="0.085"/></geometry>
    </collision>
  </link>

  <!-- The end effector: the pusher's bottom, 1 cm above the table. -->
  <joint name="tip_joint" type="fixed">
    <parent link="pusher"/><child link="tip"/>
    <origin xyz="0 0 -0.0425"/>
  </joint>
  <link name="tip">
    <inertial><mass value="0.001"/><inertia ixx="1e-8" ixy="0" ixz="0" iyy="1e-8" iyz="0" izz="1e-8"/></inertial>
  </link>
</robot>
