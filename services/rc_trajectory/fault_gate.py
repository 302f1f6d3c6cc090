"""When a drive's feedback tells the streamer that the drive faulted or recovered.

One implementation for the trajectory node and the in-process runner, so both pause and resume the RC
update on the same feedback. A fault latched before the drive first operated (start-up) is the
controller's business and is ignored; one while operating (the drive's ERROR state or a non-zero error
code) pauses the update (:meth:`TrajectoryStreamer.report_fault`); operating again without an error (a
restarted controller acknowledged the fault) resumes it (:meth:`TrajectoryStreamer.report_recovered`).
Leaving OPERATION_ENABLED without an error once operating (a quick stop, a freeze, the drive disabled at
the end of a run) holds the update (:meth:`TrajectoryStreamer.report_hold`) until it operates again.
"""

from __future__ import annotations

from enum import Enum

import numpy as np
import numpy.typing as npt

from protocols.frames import DriveState, drive_state_name
from services.rc_trajectory.streamer import TrajectoryStreamer

__all__ = ["DriveFaultGate", "GateChange"]

_OPERATION_ENABLED = int(DriveState.OPERATION_ENABLED)  # a module int: an enum member read costs ~6x more
_ERROR = int(DriveState.ERROR)


class GateChange(Enum):
    """What :meth:`DriveFaultGate.observe` told the streamer."""

    FAULT = "fault"
    RECOVERED = "recovered"
    HELD = "held"
    RELEASED = "released"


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
    held
        The drive left OPERATION_ENABLED without a fault and has not operated since.
    faults
        Faults reported so far (the ``drive_faults`` counter).
    holds
        Holds reported so far (the ``drive_holds`` counter).
    """

    __slots__ = ("faulted", "faults", "held", "holds", "operating", "streamer")

    def __init__(self, streamer: TrajectoryStreamer) -> None:
        self.streamer = streamer
        self.operating = False
        self.faulted = False
        self.held = False
        self.faults = 0
        self.holds = 0

    def steady_over(self, states: npt.NDArray[np.integer], error_codes: npt.NDArray[np.integer]) -> bool:
        """Whether :meth:`observe` would take each row of these columns without a change (the drive
        operating, no fault reported, every row OPERATION_ENABLED without an error code)."""
        return (
            self.operating
            and not self.faulted
            and not self.held
            and bool((states == _OPERATION_ENABLED).all())
            and not error_codes.any()
        )

    def observe(self, state: int, error_code: int, seq: int) -> GateChange | None:
        """Take one feedback's drive state and error code (sample ``seq``); the change reported, if any."""
        if state == _OPERATION_ENABLED and error_code == 0:
            if self.operating and not self.faulted and not self.held:
                return None  # every sample of a run that goes well
            if not self.operating:
                # A streamer resumed from a saved state may be paused or held from before it was saved.
                self.faulted = self.faulted or bool(self.streamer.paused_reason)
                self.held = self.held or bool(self.streamer.held_reason)
            self.operating = True
            if self.faulted:
                self.faulted = False
                self.streamer.report_recovered()
                return GateChange.RECOVERED
            if self.held:
                self.held = False
                self.streamer.report_released()
                return GateChange.RELEASED
            return None
        if not self.operating or self.faulted:
            return None  # start-up is the controller's business; a fault holds until it operates again
        if state == _ERROR or error_code != 0:
            self.faulted = True
            self.held = False
            self.faults += 1
            self.streamer.report_fault(f"error code 0x{error_code:04x} at seq {seq}")
            return GateChange.FAULT
        if self.held:
            return None
        self.held = True
        self.holds += 1
        self.streamer.report_hold(f"drive {drive_state_name(state)} at seq {seq}")
        return GateChange.HELD
