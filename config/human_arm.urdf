<?xml version="1.0"?>
<!--
  7-DOF right human arm of the AAC paper (Movellan & Ruvolo style experiment), for aac_ros.

  Base frame (base_link): origin at the centre of the right shoulder (gleno-humeral joint),
  x forward, y left, z up; gravity is -z (9.81 m/s^2, set by the simulator / Pinocchio default).
  At q = 0 the arm hangs straight down (-z), elbow extended, forearm in neutral
  (thumb forward, palm facing the body, i.e. +y), wrist straight.

  Joint sign conventions (positive direction):
    shoulder_flexion   +: arm swings forward/up (axis -y of base)
    shoulder_abduction +: arm swings out to the right side (axis -x)
    shoulder_rotation  +: internal rotation (axis +z of the upper arm, i.e. proximal)
    elbow_flexion      +: forearm swings forward (axis -y)
    elbow_pronation    +: pronation (palm turns backward at q = 0; axis +z of forearm)
    wrist_flexion      +: hand bends toward the palm (axis +x)
    wrist_deviation    +: radial deviation (hand toward the thumb side; axis -y)
  Shoulder flexion -> abduction -> rotation is gimbal-locked at 90 deg abduction (rotation
  axis parallel to the flexion axis): the two intermediate links carry a small inertia so that
  the joint-space inertia matrix M(q) stays positive definite there.

  Segments are solid ellipsoids of ice (rho = 917 kg/m^3) with de Leva (1996) male lengths
  L and masses m = f * 73 kg (f = 0.0271, 0.0162, 0.0061); the equatorial radius r follows from
  m = rho * (4/3) pi (L/2) r^2. Inertia about the centre (long axis z, semi-axes L/2, r, r):
  Ixx = Iyy = m (r^2 + (L/2)^2) / 5, Izz = 2 m r^2 / 5. URDF has no ellipsoid: each segment's
  <visual> is the cylinder of the same length L and radius r that encloses it.
    upper_arm: L = 0.2817 m, m = 1.9783 kg, r = 0.06047 m
    forearm  : L = 0.2689 m, m = 1.1826 kg, r = 0.04785 m
    hand     : L = 0.0862 m, m = 0.4453 kg, r = 0.05186 m
  Intermediate links (shoulder_link1/2, elbow_link, wrist_link): solid spheres, m = 0.05 kg,
  radius 0.03 m (I = 2/5 m r^2 = 1.800e-05 kg m^2).
  Limits: clinical ranges of motion (AAOS), effort limits (N m) and velocity limits (rad/s)
  plausible for an adult male.
  The frame "hand" is at the centre of the hand ellipsoid (middle of the third metacarpal,
  L_hand/2 = 0.0431 m distal to the wrist joint).
-->
<robot name="human_arm">
  <link name="base_link"/>
  <joint name="shoulder_flexion" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.047198" upper="3.141593" effort="95" velocity="10"/>
  </joint>
  <link name="shoulder_link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.050000"/>
      <inertia ixx="1.800000000e-05" ixy="0" ixz="0" iyy="1.800000000e-05" iyz="0" izz="1.800000000e-05"/>
    </inertial>
  </link>
  <joint name="shoulder_abduction" type="revolute">
    <parent link="shoulder_link1"/>
    <child link="shoulder_link2"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.523599" upper="3.141593" effort="90" velocity="10"/>
  </joint>
  <link name="shoulder_link2">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.050000"/>
      <inertia ixx="1.800000000e-05" ixy="0" ixz="0" iyy="1.800000000e-05" iyz="0" izz="1.800000000e-05"/>
    </inertial>
  </link>
  <joint name="shoulder_rotation" type="revolute">
    <parent link="shoulder_link2"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.570796" upper="1.221730" effort="80" velocity="10"/>
  </joint>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 -0.14085" rpy="0 0 0"/>
      <mass value="1.978300"/>
      <inertia ixx="9.296158966e-03" ixy="0" ixz="0" iyy="9.296158966e-03" iyz="0" izz="2.893540044e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.14085" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06047" length="0.2817"/></geometry>
    </visual>
  </link>
  <joint name="elbow_flexion" type="revolute">
    <parent link="upper_arm"/>
    <child link="elbow_link"/>
    <origin xyz="0 0 -0.2817" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.000000" upper="2.530727" effort="60" velocity="15"/>
  </joint>
  <link name="elbow_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.050000"/>
      <inertia ixx="1.800000000e-05" ixy="0" ixz="0" iyy="1.800000000e-05" iyz="0" izz="1.800000000e-05"/>
    </inertial>
  </link>
  <joint name="elbow_pronation" type="revolute">
    <parent link="elbow_link"/>
    <child link="forearm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.396263" upper="1.396263" effort="10" velocity="15"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 -0.13445" rpy="0 0 0"/>
      <mass value="1.182600"/>
      <inertia ixx="4.817135725e-03" ixy="0" ixz="0" iyy="4.817135725e-03" iyz="0" izz="1.083220796e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.13445" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04785" length="0.2689"/></geometry>
    </visual>
  </link>
  <joint name="wrist_flexion" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_link"/>
    <origin xyz="0 0 -0.2689" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.221730" upper="1.396263" effort="20" velocity="20"/>
  </joint>
  <link name="wrist_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.050000"/>
      <inertia ixx="1.800000000e-05" ixy="0" ixz="0" iyy="1.800000000e-05" iyz="0" izz="1.800000000e-05"/>
    </inertial>
  </link>
  <joint name="wrist_deviation" type="revolute">
    <parent link="wrist_link"/>
    <child link="hand_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.523599" upper="0.349066" effort="15" velocity="20"/>
  </joint>
  <link name="hand_link">
    <inertial>
      <origin xyz="0 0 -0.0431" rpy="0 0 0"/>
      <mass value="0.445300"/>
      <inertia ixx="4.049909505e-04" ixy="0" ixz="0" iyy="4.049909505e-04" iyz="0" izz="4.791044078e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.0431" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05186" length="0.0862"/></geometry>
    </visual>
  </link>
  <joint name="hand_joint" type="fixed">
    <parent link="hand_link"/>
    <child link="hand"/>
    <origin xyz="0 0 -0.0431" rpy="0 0 0"/>
  </joint>
  <link name="hand"/>
</robot>
