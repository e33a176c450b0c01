# TartanDrive 2.0 "KITTI" trajectory folders (rosbag_to_dataset): one folder per stream, each with a
# timestamps.txt. gps_odom is the GPS/INS ground truth in TartanDrive's frame (x = N, y = -E).
kind: tartandrive_kitti
topics:
  rgb: image_left_color
  depth: depth_left             # float32 metres (.npy) or uint16 PNG (depth_scale_m_per_unit)
  camera_info: null
  odometry: super_odom          # or tartanvo_odom
  ground_truth: gps_odom
  gps: null
  tf_static: null
depth_pair_tolerance_s: 0.05
interp_tolerance_s: 0.8
max_depth_m: 65.5
