<?xml version="1.0"?>
<!-- Hand-written planar offset slider-crank in the x-y plane, for the compiled stage's
     joint types: crank and coupler turn about -z (Pinocchio: revolute, unaligned axis),
     the slider runs along (0.8, 0.6, 0) (prismatic, unaligned axis).
     Crank r = 0.02 m, coupler l = 0.08 m; the slide line passes through (0.1, 0, 0).
     The zero pose is a little off closure (coupler yawed by 0.05 rad). -->
<robot name="slider_crank">
  <link name="ground"/>
  <link name="crank_link">
    <inertial><origin xyz="0.01 0 0"/><mass value="0.04"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="2e-6" iyz="0" izz="2e-6"/></inertial>
  </link>
  <link name="coupler">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.07"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="4e-5" iyz="0" izz="4e-5"/></inertial>
  </link>
  <link name="slider">
    <inertial><origin xyz="0 0 0"/><mass value="0.1"/><inertia ixx="2e-6" ixy="0" ixz="0" iyy="2e-6" iyz="0" izz="2e-6"/></inertial>
  </link>
  <link name="pin_a"/>
  <joint name="crank" type="revolute">
    <parent link="ground"/><child link="crank_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-3.1" upper="3.1" effort="1" velocity="10"/>
  </joint>
  <joint name="coupler_joint" type="revolute">
    <parent link="crank_link"/><child link="coupler"/>
    <origin xyz="0.02 0 0" rpy="0 0 0.05"/><axis xyz="0 0 -1"/>
    <limit lower="-3.1" upper="3.1" effort="1" velocity="10"/>
  </joint>
  <joint name="slide" type="prismatic">
    <parent link="ground"/><child link="slider"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/><axis xyz="0.8 0.6 0"/>
    <limit lower="-0.1" upper="0.1" effort="10" velocity="1"/>
  </joint>
  <joint name="pin_a_joint" type="fixed">
    <parent link="coupler"/><child link="pin_a"/><origin xyz="0.08 0 0"/>
  </joint>
</robot>
