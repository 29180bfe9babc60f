<?xml version="1.0"?>
<!-- A planar two-link arm in the horizontal plane: uniform rods of 0.3 m and 1 kg (inertia about
     the centre m l^2 / 12), revolute joints about z. The `urdf` model's smallest robot
     (config/planar2.yaml). -->
<robot name="planar2">
  <link name="base"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="5.0" velocity="10.0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0075" iyz="0" izz="0.0075"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.015" length="0.3"/></geometry>
    </visual>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.05" upper="3.0" effort="5.0" velocity="10.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0075" iyz="0" izz="0.0075"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.015" length="0.3"/></geometry>
    </visual>
  </link>
  <joint name="hand_joint" type="fixed">
    <parent link="link2"/>
    <child link="hand"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
  <link name="hand"/>
</robot>
