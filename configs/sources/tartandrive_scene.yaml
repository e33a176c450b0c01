# TartanDrive 2.0 in the BEV-Patch-PF authors' scene layout (their preprocess_tartandrive.py):
# <scene>/{color/*.png, depth/*.png, timestamps.txt, odom.csv, pycuvslam.csv}. Stream names are
# files / folders inside the scene, not ROS topics. K and T_robot_camera: the dataset's rectified
# left camera (bevpf_core.data.tartandrive.TARTANDRIVE_K / TARTANDRIVE_T_ROBOT_CAMERA).
kind: tartandrive_scene
topics:
  rgb: color
  depth: depth
  camera_info: null
  odometry: pycuvslam.csv       # camera-frame visual odometry, one row per frame
  ground_truth: odom.csv        # timestamp,x,y,angle in UTM (17N)
  gps: null
  tf_static: null
depth_scale_m_per_unit: 0.001   # uint16 PNG in millimetres
max_depth_m: 65.5               # the authors drop depth beyond 65.5 m
interp_tolerance_s: 0.8         # the authors' sync threshold
