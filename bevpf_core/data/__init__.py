"""Data sources: the Frame/Log contract, ROS bags, dataset layouts and the synthetic world.

Usage::

    from bevpf_core.data import BagLog, FrameList, write_bag
    log = BagLog.open("run1/", source)      # ROS 1 .bag, ROS 2 mcap/sqlite3 directory, bare .mcap
    frame = log[0]                          # decodes frame 0 only
    write_bag(FrameList(frames, {"map_path": "ortho.tif"}), "out/run2")  # mcap + out/run2.yaml
"""

from bevpf_core.data.bag_files import BagError, BagWarning, read_sidecar, sidecar_path
from bevpf_core.data.frame import Frame, FrameList, GpsFix, Log
from bevpf_core.data.loginfo import LogInfo, format_log_info, log_info, open_log, path_length_m
from bevpf_core.data.messages import DepthUnitError, UnsupportedEncodingError, read_depth_png
from bevpf_core.data.rosbag_reader import BagLog
from bevpf_core.data.rosbag_writer import write_bag
from bevpf_core.data.tartandrive import (
    TartanDriveError,
    TartanDriveKittiLog,
    TartanDriveSceneLog,
    tartandrive_to_utm,
    utm_to_tartandrive,
)

__all__ = [
    "BagError",
    "BagLog",
    "BagWarning",
    "DepthUnitError",
    "Frame",
    "FrameList",
    "GpsFix",
    "Log",
    "LogInfo",
    "TartanDriveError",
    "TartanDriveKittiLog",
    "TartanDriveSceneLog",
    "UnsupportedEncodingError",
    "format_log_info",
    "log_info",
    "open_log",
    "path_length_m",
    "read_depth_png",
    "read_sidecar",
    "sidecar_path",
    "tartandrive_to_utm",
    "utm_to_tartandrive",
    "write_bag",
]
