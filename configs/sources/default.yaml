# Our own recordings (real robot or generated world): a ROS 2 mcap bag written by
# bevpf_core.data.write_bag, which uses exactly these topic names (the TopicsConfig defaults).
kind: rosbag
topics:
  rgb: /camera/color/image_raw            # sensor_msgs/Image or CompressedImage (jpeg/png)
  depth: /camera/depth/image_raw          # 16UC1 mm / 32FC1 m Image, or compressedDepth; registered to RGB
  camera_info: /camera/color/camera_info  # sensor_msgs/CameraInfo (K)
  odometry: /odom                         # nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped
  ground_truth: /ground_truth/odom        # same types, absolute UTM (frame_id "utm"); optional
  gps: /gps/fix                           # sensor_msgs/NavSatFix; optional
  tf_static: /tf_static                   # tf2_msgs/TFMessage with robot_frame -> camera optical frame
robot_frame: base_link
camera_frame: null            # null: the RGB images' header frame_id
T_robot_camera: null          # null: from /tf_static
depth_pair_tolerance_s: 0.02  # RGB and depth paired when |dt| <= 20 ms
interp_tolerance_s: 0.2       # odometry / ground truth / GPS bridged over gaps <= 0.2 s
depth_scale_m_per_unit: 0.001 # 16UC1 depth in millimetres
max_depth_m: 100.0
