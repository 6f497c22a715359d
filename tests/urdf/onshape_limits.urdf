<?xml version="1.0"?>
<!-- Hand-written crank-rocker exported the Onshape way: revolute joints with limit effort/velocity but no lower/upper (unbounded). -->
<robot name="onshape_limits">
  <link name="ground"/>
  <link name="crank_link">
    <inertial><origin xyz="0.01 0 0"/><mass value="0.05"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="2e-6" iyz="0" izz="2e-6"/></inertial>
  </link>
  <link name="coupler">
    <inertial><origin xyz="0.035 0 0"/><mass value="0.08"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="3.3e-5" iyz="0" izz="3.3e-5"/></inertial>
  </link>
  <link name="rocker_link">
    <inertial><origin xyz="0.025 0 0"/><mass value="0.06"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="1.3e-5" iyz="0" izz="1.3e-5"/></inertial>
  </link>
  <link name="tip_a"/>
  <link name="tip_b"/>
  <joint name="crank" type="revolute">
    <parent link="ground"/><child link="crank_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit effort="2" velocity="12"/>
  </joint>
  <joint name="coupler_joint" type="revolute">
    <parent link="crank_link"/><child link="coupler"/>
    <origin xyz="0.02 0 0" rpy="0 0 -0.7251933733103615"/><axis xyz="0 0 1"/>
    <limit effort="2" velocity="12"/>
  </joint>
  <joint name="rocker" type="revolute">
    <parent link="ground"/><child link="rocker_link"/>
    <origin xyz="0.06 0 0" rpy="0 0 -1.409438406004566"/><axis xyz="0 0 1"/>
    <limit effort="2" velocity="12"/>
  </joint>
  <joint name="tip_a_joint" type="fixed">
    <parent link="coupler"/><child link="tip_a"/><origin xyz="0.07 0 0"/>
  </joint>
  <joint name="tip_b_joint" type="fixed">
    <parent link="rocker_link"/><child link="tip_b"/><origin xyz="0.05 0 0"/>
  </joint>
</robot>
