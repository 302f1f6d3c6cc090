"""When a drive's feedback tells the streamer that the drive faulted or recovered.

One implementation for the trajectory node and the in-process runner, so both pause and resume the RC
update on the same feedback. A fault latched before the drive first operated (start-up) is the
controller's business and is ignored; one while operating (the drive's ERROR state or a non-zero error
code) pauses the update (:meth:`TrajectoryStreamer.report_fault`); operating again without an error (a
restarted controller acknowledged the fault) resumes it (:meth:`TrajectoryStreamer.report_recovered`).
"""

from __future__ import annotations

from enum import Enum

import numpy as np
import numpy.typing as npt

from protocols.frames import DriveState
from services.rc_trajectory.streamer import TrajectoryStreamer

__all__ = ["DriveFaultGate", "GateChange"]

_OPERATION_ENABLED = int(DriveState.OPERATION_ENABLED)  # a module int: an enum member read costs ~6x more


class GateChange(Enum):
    """What :meth:`DriveFaultGate.observe` told the streamer."""

    FAULT = "fault"
    RECOVERED = "recovered"


class DriveFaultGate:
    """Tracks one drive's operating and fault state from its feedback and tells ``streamer`` the changes.

    Parameters
    ----------
    streamer
        The trajectory streamer to pause and resume.

    Attributes
    ----------
    operating
        The drive has operated (OPERATION_ENABLED without an error) at least once.
    faulted
        A fault was reported and the drive has not operated since.
    faults
        Faults reported so far (the ``drive_faults`` counter).
    """

    __slots__ = ("faulted", "faults", "operating", "streamer")

    def __init__(self, streamer: TrajectoryStreamer) -> None:
        self.streamer = streamer
        self.operating = False
        self.faulted = False
        self.faults = 0

    def steady_over(self, states: npt.NDArray[np.integer], error_codes: npt.NDArray[np.integer]) -> bool:
        """Whether :meth:`observe` would take each row of these columns without a change (the drive
        operating, no fault reported, every row OPERATION_ENABLED without an error code)."""
        return (
            self.operating
            and not self.faulted
            and bool((states == _OPERATION_ENABLED).all())
            and not error_codes.any()
        )

    def observe(self, state: int, error_code: int, seq: int) -> GateChange | None:
        """Take one feedback's drive state and error code (sample ``seq``); the change reported, if any."""
        if state == _OPERATION_ENABLED and error_code == 0 and self.operating and not self.faulted:
            return None  # every sample of a run that goes well
        change = None
        if state == _OPERATION_ENABLED and error_code == 0:
            self.operating = True
            if self.faulted:
                self.faulted = False
                self.streamer.report_recovered()
                change = GateChange.RECOVERED
        if self.operating and not self.faulted and (state == DriveState.ERROR or error_code != 0):
            self.faulted = True
            self.faults += 1
            self.streamer.report_fault(f"error code 0x{error_code:04x} at seq {seq}")
            change = GateChange.FAULT
        return change
