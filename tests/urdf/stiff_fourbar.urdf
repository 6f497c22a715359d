<?xml version="1.0"?>
<!-- Hand-written stiff crank-rocker (the "stiff five-bar" class of issue 10): the geometry
     of fourbar.urdf (ground 0.06 m, crank 0.02 m, coupler 0.07 m, rocker 0.05 m, x-y plane,
     axes +z) with a feather-light crank and coupler and a heavy rocker. At the rocker's dead
     points (crank and coupler collinear) dφ/dθ = 0 and the effective inertia at the crank
     drops to the light links' share: I_eff varies by more than 10³ across the crank turn,
     within a few hundredths of a radian around each dead point. -->
<robot name="stiff_fourbar">
  <link name="ground"/>
  <link name="crank_link">
    <inertial><origin xyz="0.01 0 0"/><mass value="0.0002"/><inertia ixx="1e-10" ixy="0" ixz="0" iyy="1e-10" iyz="0" izz="1e-10"/></inertial>
  </link>
  <link name="coupler">
    <inertial><origin xyz="0.035 0 0"/><mass value="0.0002"/><inertia ixx="1e-10" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/></inertial>
  </link>
  <link name="rocker_link">
    <inertial><origin xyz="0.025 0 0"/><mass value="0.5"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial>
  </link>
  <link name="tip_a"/>
  <link name="tip_b"/>
  <joint name="crank" type="continuous">
    <parent link="ground"/><child link="crank_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="coupler_joint" type="continuous">
    <parent link="crank_link"/><child link="coupler"/>
    <origin xyz="0.02 0 0" rpy="0 0 -0.7251933733103615"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="rocker" type="revolute">
    <parent link="ground"/><child link="rocker_link"/>
    <origin xyz="0.06 0 0" rpy="0 0 -1.409438406004566"/><axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="1" velocity="10"/>
  </joint>
  <joint name="tip_a_joint" type="fixed">
    <parent link="coupler"/><child link="tip_a"/><origin xyz="0.07 0 0"/>
  </joint>
  <joint name="tip_b_joint" type="fixed">
    <parent link="rocker_link"/><child link="tip_b"/><origin xyz="0.05 0 0"/>
  </joint>
</robot>
