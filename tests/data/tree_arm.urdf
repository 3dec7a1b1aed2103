<?xml version="1.0"?>
<!-- A test robot for the compiled dynamics: a tree (two branches from link 1), joints about
     Z, X, Y and unaligned axes, rotated joint placements, a fixed tool link merged into l5.
     Inertias are made up, asymmetric on purpose (off-diagonal terms, offset CoMs). -->
<robot name="tree_arm">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0 0 0.10" rpy="0.1 0.2 0.3"/><mass value="2.0"/><inertia ixx="0.020" iyy="0.018" izz="0.010" ixy="0.001" ixz="0.0005" iyz="0.002"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.05 0.01 0.15" rpy="0.1 0.2 0.3"/><mass value="1.5"/><inertia ixx="0.012" iyy="0.011" izz="0.004" ixy="0.0003" ixz="-0.0002" iyz="0.0001"/></inertial></link>
  <link name="l3"><inertial><origin xyz="0.02 0.03 0.10" rpy="0.1 0.2 0.3"/><mass value="0.8"/><inertia ixx="0.005" iyy="0.006" izz="0.002" ixy="0.0001" ixz="0.0002" iyz="-0.0001"/></inertial></link>
  <link name="l4"><inertial><origin xyz="-0.04 0.02 0.12" rpy="0.1 0.2 0.3"/><mass value="1.2"/><inertia ixx="0.009" iyy="0.010" izz="0.003" ixy="-0.0004" ixz="0.0001" iyz="0.0002"/></inertial></link>
  <link name="l5"><inertial><origin xyz="0.01 -0.02 0.06" rpy="0.1 0.2 0.3"/><mass value="0.6"/><inertia ixx="0.002" iyy="0.003" izz="0.0015" ixy="0.0001" ixz="0.0" iyz="0.0001"/></inertial></link>
  <link name="tool"><inertial><origin xyz="0 0 0.03" rpy="0.1 0.2 0.3"/><mass value="0.3"/><inertia ixx="0.0004" iyy="0.0004" izz="0.0002" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="50" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.2" rpy="0.3 0 0"/><axis xyz="1 0 0"/><limit lower="-2.5" upper="2.5" effort="50" velocity="2"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0.05 0 0.3" rpy="0 0.4 0.1"/><axis xyz="0.3 0.5 0.8124038404635961"/><limit lower="-2.5" upper="2.5" effort="50" velocity="2"/></joint>
  <joint name="j4" type="revolute"><parent link="l1"/><child link="l4"/><origin xyz="0.1 0.05 0.15" rpy="0 -0.5 0.2"/><axis xyz="0 1 0"/><limit lower="-2.5" upper="2.5" effort="50" velocity="2"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/><origin xyz="0 0.02 0.25" rpy="0.2 0.1 0"/><axis xyz="-0.6 0 0.8"/><limit lower="-2.5" upper="2.5" effort="50" velocity="2"/></joint>
  <joint name="tool_fixed" type="fixed"><parent link="l5"/><child link="tool"/><origin xyz="0 0 0.1" rpy="0 0 0"/></joint>
</robot>
