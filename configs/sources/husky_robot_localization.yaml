# The real Clearpath Husky bag of cra-ros-pkg/robot_localization (test/test1.bag, BSD-3-Clause):
# wheel odometry and GPS only, no camera. Enough for `bevpf log info`; not a BagLog (no images).
kind: rosbag
topics:
  rgb: null
  depth: null
  camera_info: null
  odometry: /husky_velocity_controller/odom
  ground_truth: null
  gps: /fix
  tf_static: null
robot_frame: base_link
interp_tolerance_s: 0.5       # GPS at ~2.5 Hz
