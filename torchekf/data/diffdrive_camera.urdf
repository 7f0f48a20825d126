<?xml version="1.0"?>
<!-- A differential-drive base with a forward-looking camera, for torchekf examples.
     camera_link follows REP-103 body axes (x forward, y left, z up); it sits 0.20 m
     ahead of and 0.30 m above base_link, pitched 5 degrees down.
     camera_optical_link is the REP-103 optical frame (z forward, x right, y down):
     rpy = (-pi/2, 0, -pi/2) relative to camera_link. -->
<robot name="diffdrive_camera">
  <link name="base_link"/>
  <link name="camera_link"/>
  <link name="camera_optical_link"/>
  <joint name="base_to_camera" type="fixed">
    <parent link="base_link"/>
    <child link="camera_link"/>
    <origin xyz="0.20 0.0 0.30" rpy="0 0.0872664625997165 0"/>
  </joint>
  <joint name="camera_to_optical" type="fixed">
    <parent link="camera_link"/>
    <child link="camera_optical_link"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 -1.5707963267948966"/>
  </joint>
</robot>
