"""Live mirroring of the device: the mirror, the ROS 2 bridge, rosbag2 replay, live sessions.

* :mod:`app.live.mirror` — the device-independent mirror (validation, closure, outputs);
* :mod:`app.live.ros_bridge` — the ROS 2 node around it (the only module that imports rclpy,
  installed by the ``ros`` extra);
* :mod:`app.live.replay` — rosbag2 (MCAP/SQLite) sessions read and written without ROS;
* :mod:`app.live.sessions` — one live session per patient for the web service.
"""

from app.live.sessions import (
    DEG,
    LiveBusy,
    LiveError,
    LiveManager,
    LiveSession,
    Overlay,
    ReplaySource,
    RosSource,
    RosUnavailable,
    ros_available,
)

__all__ = [
    "DEG",
    "LiveBusy",
    "LiveError",
    "LiveManager",
    "LiveSession",
    "Overlay",
    "ReplaySource",
    "RosSource",
    "RosUnavailable",
    "ros_available",
]
