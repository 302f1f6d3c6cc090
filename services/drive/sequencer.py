"""Master side of the LinMot-style drive state machine: the control word that follows the reported state.

A controller never jumps the drive into operation: it asks for one transition at a time and waits for the
drive to report the new state (LinMot MC sequence, the emulator in ``plant_emulator`` follows it too):

=========================  ===========================================================  =================
reported state             control word sent                                            why
=========================  ===========================================================  =================
NOT_READY                  base (switch on cleared)                                     wait for the drive
SWITCH_ON_DISABLED         base (switch on cleared)                                     a rising edge of
                                                                                        switch on is due
READY_TO_SWITCH_ON         base + SWITCH_ON                                             switch on
HW_TESTS                   base + SWITCH_ON                                             wait for the tests
READY_TO_OPERATE           base + SWITCH_ON + ENABLE_OPERATION                          enable operation
OPERATION_ENABLED          base + SWITCH_ON + ENABLE_OPERATION (demand current live)     normal operation
ERROR                      base, + ERROR_ACKNOWLEDGE only once acknowledging was asked   faults latch
=========================  ===========================================================  =================

``base`` is VOLTAGE_ENABLE + QUICK_STOP_N + ABORT_N + FREEZE_N (the active-low bits set: no stop requested).
After :meth:`DriveSequencer.request_quick_stop`, QUICK_STOP_N is cleared in every word (a quick stop), and
the sequencer never enables the drive again until :meth:`DriveSequencer.resume` is called. The sequencer is
pure: the owner calls :meth:`DriveSequencer.control_word` once per feedback frame.
"""

from __future__ import annotations

from protocols.frames import ControlWord, DriveState

__all__ = ["BASE_WORD", "DriveSequencer"]

BASE_WORD = ControlWord.VOLTAGE_ENABLE | ControlWord.QUICK_STOP_N | ControlWord.ABORT_N | ControlWord.FREEZE_N
"""Voltage on, no quick stop / abort / freeze requested (active-low bits set), drive switched off."""

_SWITCHED_ON = BASE_WORD | ControlWord.SWITCH_ON
_OPERATE = _SWITCHED_ON | ControlWord.ENABLE_OPERATION

# Per-sample path in plain ints: on Python 3.11 reading an enum member (DriveState.ERROR) costs ~130 ns
# and IntFlag arithmetic microseconds, ~10x a local int compare.
_WORD_BASE = int(BASE_WORD)
_WORD_ACKNOWLEDGE = int(BASE_WORD | ControlWord.ERROR_ACKNOWLEDGE)
_WORD_SWITCHED_ON = int(_SWITCHED_ON)
_WORD_OPERATE = int(_OPERATE)
_WORD_STOP_OPERATING = int(_OPERATE & ~ControlWord.QUICK_STOP_N)
_WORD_STOP = int(BASE_WORD & ~ControlWord.QUICK_STOP_N)
_ERROR = int(DriveState.ERROR)
_OPERATION_ENABLED = int(DriveState.OPERATION_ENABLED)
_QUICK_STOP = int(DriveState.QUICK_STOP)
_READY_TO_SWITCH_ON = int(DriveState.READY_TO_SWITCH_ON)
_HW_TESTS = int(DriveState.HW_TESTS)
_READY_TO_OPERATE = int(DriveState.READY_TO_OPERATE)


class DriveSequencer:
    """Compute the control word that walks one drive into operation, out of a fault, or into a quick stop.

    Notes
    -----
    Faults latch in the drive (issue 4); the sequencer sends ERROR_ACKNOWLEDGE only after
    :meth:`acknowledge_fault` was called, holds the bit until the drive leaves ERROR (the drive acts on its
    rising edge) and then clears the request, so one call acknowledges one fault. After the acknowledge the
    normal enabling sequence resumes by itself, unless a quick stop is requested.
    """

    def __init__(self) -> None:
        self._acknowledge = False
        self._quick_stop = False
        self.acknowledges_sent = 0
        """Number of words sent with ERROR_ACKNOWLEDGE set."""

    def acknowledge_fault(self) -> None:
        """Ask to acknowledge the drive's latched fault at the next ERROR feedback."""
        self._acknowledge = True

    def request_quick_stop(self) -> None:
        """Quick-stop the drive (QUICK_STOP_N cleared) from the next word on, and never re-enable it."""
        self._quick_stop = True

    def resume(self) -> None:
        """Withdraw a quick-stop request: the enabling sequence starts again."""
        self._quick_stop = False

    @property
    def quick_stop_requested(self) -> bool:
        """Whether a quick stop was requested (and not resumed)."""
        return self._quick_stop

    @property
    def acknowledge_pending(self) -> bool:
        """Whether a fault acknowledge was asked for and not yet seen through."""
        return self._acknowledge

    def control_word(self, state: int) -> int:
        """Control word answering a feedback frame whose drive reports ``state``.

        Parameters
        ----------
        state
            ``DriveFeedback.state`` (a :class:`protocols.frames.DriveState` value).

        Returns
        -------
        int
            The control word (:class:`protocols.frames.ControlWord` bits) to send with this sample.
        """
        if state == _OPERATION_ENABLED and not self._quick_stop:  # the common case first
            self._acknowledge = False
            return _WORD_OPERATE
        if state == _ERROR:
            if self._acknowledge:
                self.acknowledges_sent += 1
                return _WORD_ACKNOWLEDGE
            return _WORD_BASE
        # Any state other than ERROR means a pending acknowledge has done its work (or was not needed).
        self._acknowledge = False
        if self._quick_stop:
            if state in (_OPERATION_ENABLED, _QUICK_STOP):
                return _WORD_STOP_OPERATING
            return _WORD_STOP
        if state in (_READY_TO_SWITCH_ON, _HW_TESTS):
            return _WORD_SWITCHED_ON
        if state in (_READY_TO_OPERATE, _QUICK_STOP):
            # QUICK_STOP: someone else stopped the drive; releasing QUICK_STOP_N lets it return to operation.
            return _WORD_OPERATE
        # NOT_READY, SWITCH_ON_DISABLED and any state the master does not drive: switch on cleared.
        return _WORD_BASE

    @staticmethod
    def current_allowed(state: int) -> bool:
        """Whether a non-zero demand current may be sent to a drive reporting ``state``."""
        return state == _OPERATION_ENABLED
