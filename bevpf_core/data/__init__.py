"""Data sources: the Frame/Log contract, ROS bags, dataset layouts and the synthetic world."""

from bevpf_core.data.frame import Frame, FrameList, GpsFix, Log

__all__ = ["Frame", "FrameList", "GpsFix", "Log"]
