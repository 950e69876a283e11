"""Where hosm_ros finds its installed data (gain tables, parameter files)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["config_dir", "config_file"]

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
