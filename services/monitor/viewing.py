"""How a run is watched live besides the file (``--viewer``): one enum for the monitor and the launcher."""

from __future__ import annotations

from enum import StrEnum

__all__ = ["ViewerMode"]


class ViewerMode(StrEnum):
    """Live view besides the file: none, a native viewer process, or the web viewer for a browser."""

    NONE = "none"
    SPAWN = "spawn"
    WEB = "web"
