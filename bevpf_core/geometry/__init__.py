"""Geometry: batched SE(2) functions, SE(3) → SE(2) conversions, the pinhole camera and static tf trees.

The leaf of the package: imports only torch and numpy. The pose and camera functions are pure and
batched over leading dimensions; see each module's "Convention" block for frames and
parameterisations. `se2` works on tensors; `se2_np` is its float64 numpy twin (angle wrap, compose,
inverse, relative, and `se3`'s yaw of a quaternion) for host-side poses such as UTM trajectories and
odometry streams. `tf_tree` chains 4×4 static transforms (ROS tf) between two frames of a tree; its
`TransformTree` is the one stateful object here (a thread-safe set of edges that grows as messages
arrive).

Usage::

    from bevpf_core.geometry import chain_transform, se2, se2_np
    T_map_robot = se2.compose(T_map_odom, T_odom_robot)   # (..., 3) = (x, y, θ)
    u_t = se2.relative(T_odom_prev, T_odom_curr)           # odometry increment
    theta = se2_np.wrap_angle(theta_utm)                   # float64 numpy, same wrap as se2.wrap_angle
    T_robot_camera = chain_transform(tf_static, "base_link", "camera_optical")   # 4×4, or None
"""

from bevpf_core.geometry import camera, se2, se2_np, se3, tf_tree
from bevpf_core.geometry.camera import backproject, backproject_depth_image, camera_to_robot, project
from bevpf_core.geometry.se2 import (
    compose,
    exp,
    identity,
    interpolate,
    inverse,
    log,
    matrix3_from_se2,
    relative,
    se2_from_matrix3,
    transform_points,
    wrap_angle,
)
from bevpf_core.geometry.se3 import matrix4_from_se2, se2_from_matrix4, transform_points3, yaw_from_quaternion
from bevpf_core.geometry.tf_tree import TransformTree, chain_transform

__all__ = [
    "TransformTree",
    "backproject",
    "backproject_depth_image",
    "camera",
    "camera_to_robot",
    "chain_transform",
    "compose",
    "exp",
    "identity",
    "interpolate",
    "inverse",
    "log",
    "matrix3_from_se2",
    "matrix4_from_se2",
    "project",
    "relative",
    "se2",
    "se2_from_matrix3",
    "se2_from_matrix4",
    "se2_np",
    "se3",
    "tf_tree",
    "transform_points",
    "transform_points3",
    "wrap_angle",
    "yaw_from_quaternion",
]
