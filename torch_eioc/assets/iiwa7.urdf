<?xml version="1.0"?>
<!-- KUKA LBR iiwa 7 R800-like kinematic chain (no meshes, no inertias), written for torch_eioc from the arm's public kinematic data: base-to-shoulder 0.340 m, shoulder-to-elbow 0.400 m, elbow-to-wrist 0.400 m, wrist-to-flange 0.126 m; axes z, y, z, -y, z, y, z in the stretched (zero) pose; limits +-170/120/170/120/170/120/175 deg; velocity limits 98/98/100/130/140/180/180 deg/s. Equivalent standard DH: d = (0.34, 0, 0.4, 0, 0.4, 0, 0.126), a = 0, alpha = (-90, 90, 90, -90, -90, 90, 0) deg. -->
<robot name="iiwa7">
  <link name="iiwa7_link0"/>
  <link name="iiwa7_link1"/>
  <link name="iiwa7_link2"/>
  <link name="iiwa7_link3"/>
  <link name="iiwa7_link4"/>
  <link name="iiwa7_link5"/>
  <link name="iiwa7_link6"/>
  <link name="iiwa7_link7"/>
  <link name="iiwa7_flange"/>
  <joint name="iiwa7_joint1" type="revolute">
    <parent link="iiwa7_link0"/>
    <child link="iiwa7_link1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.7104" effort="176"/>
  </joint>
  <joint name="iiwa7_joint2" type="revolute">
    <parent link="iiwa7_link1"/>
    <child link="iiwa7_link2"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="1.7104" effort="176"/>
  </joint>
  <joint name="iiwa7_joint3" type="revolute">
    <parent link="iiwa7_link2"/>
    <child link="iiwa7_link3"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.7453" effort="110"/>
  </joint>
  <joint name="iiwa7_joint4" type="revolute">
    <parent link="iiwa7_link3"/>
    <child link="iiwa7_link4"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="2.2689" effort="110"/>
  </joint>
  <joint name="iiwa7_joint5" type="revolute">
    <parent link="iiwa7_link4"/>
    <child link="iiwa7_link5"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="2.4435" effort="110"/>
  </joint>
  <joint name="iiwa7_joint6" type="revolute">
    <parent link="iiwa7_link5"/>
    <child link="iiwa7_link6"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="3.1416" effort="40"/>
  </joint>
  <joint name="iiwa7_joint7" type="revolute">
    <parent link="iiwa7_link6"/>
    <child link="iiwa7_link7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543" upper="3.0543" velocity="3.1416" effort="40"/>
  </joint>
  <joint name="iiwa7_flange_joint" type="fixed">
    <parent link="iiwa7_link7"/>
    <child link="iiwa7_flange"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
</robot>
