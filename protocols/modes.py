"""The loop's modes, named once for every layer: how samples are paced and how drive A closes the loop.

The emulator, the drive bridge, the launcher and their command lines take these values (``--mode``,
``--command-mode``, ``--drive-control``); they are part of the run configuration in ``summary.json``.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["DriveControl", "TimingMode"]


class TimingMode(StrEnum):
    """How the emulator paces the samples."""

    REALTIME = "realtime"
    """Paced at Ts by an absolute schedule, as a drive's cycle."""
    LOCKSTEP = "lockstep"
    """Sample k+1 once both commands for sample k arrived: as fast as the loop answers, deterministic."""


class DriveControl(StrEnum):
    """How the loop is closed through drive A (issue 9)."""

    CURRENT = "current"
    """rc-hil's position controller computes the demand current; the drive runs its current loop."""
    POSITION_STREAM = "position-stream"
    """The set-points go to the drive; its own position controller is the plant's controller."""
