"""Where hosm_ros finds its installed data (gain tables, parameter files, the Fast DDS profile)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["FASTDDS_PROFILE", "FASTDDS_PROFILE_VARIABLE", "config_dir", "config_file", "use_fastdds_profile"]

FASTDDS_PROFILE = "fastdds.xml"  # in config/: the participant profile of every hosm_ros node
# The variable Fast DDS 2.14 (the Jazzy wheels) reads its XML profiles from (3.x reads
# FASTDDS_DEFAULT_PROFILES_FILE instead); any other RMW ignores it.
FASTDDS_PROFILE_VARIABLE = "FASTRTPS_DEFAULT_PROFILES_FILE"

_SOURCE_CONFIG = Path(__file__).resolve().parent.parent / "config"


def config_dir() -> Path:
    """The ``config/`` directory: the source checkout's, else ``<prefix>/share/hosm_ros/config``."""
    if _SOURCE_CONFIG.is_dir():
        return _SOURCE_CONFIG
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        candidate = Path(prefix) / "share" / "hosm_ros" / "config"
        if prefix and candidate.is_dir():
            return candidate
    return _SOURCE_CONFIG


def config_file(name: str | os.PathLike) -> Path:
    """``name`` itself if it exists (a user's path), else ``config_dir() / name``."""
    path = Path(name)
    if path.exists() or path.is_absolute():
        return path
    return config_dir() / path


def use_fastdds_profile(environ=os.environ) -> str | None:
    """Name ``config/fastdds.xml`` in ``environ`` for Fast DDS, unless a profile is named there.

    Call before ``rclpy.init`` (the participant reads it as it is created), or on the
    environment of a child process. The profile changes two of Fast DDS's defaults
    (``config/fastdds.xml`` has the measurements): the participant's first announcements
    go on for 3 s instead of 0.5 s (processes started together, ``ros2 launch``, missed
    each other for up to 3.9 s); every writer sends a heartbeat every 100 ms instead of
    3 s (readers acknowledged the 1 kHz topics once a second, 1000 samples at a time, and
    Fast DDS took 3-4.6 ms of the receive thread to release them: the controller missed
    states). A user's own profile is left in place (then its settings apply). Returns the
    profile in effect, or None.
    """
    if not environ.get(FASTDDS_PROFILE_VARIABLE):
        profile = config_dir() / FASTDDS_PROFILE
        if not profile.is_file():
            return None
        environ[FASTDDS_PROFILE_VARIABLE] = str(profile)
    return environ[FASTDDS_PROFILE_VARIABLE]
