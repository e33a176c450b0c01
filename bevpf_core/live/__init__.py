"""Live sources: a robot streams RGB-D, odometry, camera info and GPS to the console over a websocket.

- `schema`: the versioned wire format (message headers, binary framing, size limits).
- `codec`: RGB (JPEG / PNG) and depth (16-bit PNG, float32) payloads, with size checks before decoding.
- `assembler`: `FrameAssembler` pairs RGB with depth, integrates every odometry message, interpolates
  the pose at the camera stamp and puts `Frame`s into a latest-wins `FrameSlot`; refusals are counted
  by named reason.
- `live_log`: `LiveLog`, a growing `Log` that the network pipeline fills from the slot and a
  `RunStepper` steps through.
- `client`: `IngestClient` (robot side) and `replay_log` (any `Log` replayed as live).
- `ros2`: conversions between ROS 2 messages and ours (for `app/ros2_bridge.py`; no rclpy needed).

See docs/live.md. Usage::

    from bevpf_core.live import FrameAssembler, LiveLog
    assembler = FrameAssembler(source, utm_epsg=geomap.epsg, bounds_utm=geomap.bounds_utm)
    live = LiveLog(assembler.slot)
"""

from bevpf_core.live.assembler import AssemblerConfig, AssemblerStats, FrameAssembler, FrameSlot, Outcome, Rejection
from bevpf_core.live.client import IngestClient, IngestConnectionError, ReplayReport, read_bag_streams, replay_log
from bevpf_core.live.live_log import FrameReleasedError, LiveLog
from bevpf_core.live.schema import SCHEMA_VERSION, IngestLimits, IngestMessage, MessageRejected

__all__ = [
    "SCHEMA_VERSION",
    "AssemblerConfig",
    "AssemblerStats",
    "FrameAssembler",
    "FrameReleasedError",
    "FrameSlot",
    "IngestClient",
    "IngestConnectionError",
    "IngestLimits",
    "IngestMessage",
    "LiveLog",
    "MessageRejected",
    "Outcome",
    "Rejection",
    "ReplayReport",
    "read_bag_streams",
    "replay_log",
]
