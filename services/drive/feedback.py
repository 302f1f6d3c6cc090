"""Which feedback frames a drive-owning node steps its core on, and the answer to a repeated one."""

from __future__ import annotations

from protocols.bus import RecordingPublisher
from protocols.frames import DriveCommand, DriveFeedback
from protocols.node import Counters

__all__ = ["FEEDBACK_COUNTERS", "FeedbackGate"]

FEEDBACK_COUNTERS = ("feedback_out_of_order", "feedback_duplicates")
"""The node counters :class:`FeedbackGate` adds to."""


class FeedbackGate:
    """Feedback in sample order, each sample stepped once.

    A re-published sample (the emulator repeats sample 0 until its peers answer) is answered again with
    the command that answered it, without stepping the core twice (``feedback_duplicates``); a sample older
    than the last one is dropped (``feedback_out_of_order``).

    Parameters
    ----------
    counters
        The node's counters (with :data:`FEEDBACK_COUNTERS`).
    out
        Where the drive's commands go.
    """

    __slots__ = ("_counters", "_out", "last_command", "last_seq")

    def __init__(self, counters: Counters, out: RecordingPublisher) -> None:
        self._counters = counters
        self._out = out
        self.last_seq = -1
        """The newest sample admitted (-1 before the first)."""
        self.last_command: DriveCommand | None = None
        """The command that answered :attr:`last_seq`, once it is answered."""

    def settled(self, feedback: DriveFeedback) -> bool:
        """Whether ``feedback`` is dealt with here (a repeat answered again, an old one dropped).

        Otherwise it becomes :attr:`last_seq` and the caller steps the core and calls :meth:`answer`.
        """
        seq = feedback.seq
        if seq == self.last_seq and self.last_command is not None:
            self._counters.add("feedback_duplicates")
            self._out.put_frame(self.last_command)
            return True
        if seq < self.last_seq:
            self._counters.add("feedback_out_of_order")
            return True
        self.last_seq = seq
        return False

    def answer(self, command: DriveCommand) -> None:
        """Publish the command answering :attr:`last_seq` on the control key, kept for a repeat of that
        sample; its record copy waits for :meth:`record`."""
        self.last_command = command
        # A core's command: seq of a decoded feedback, its sequencer's control word, a saturated current.
        self._out.put_control(command, checked=True)

    def record(self) -> None:
        """Hold the last answer for the record batch: after the answer's put and its latency stamp, so
        that building a batch (one sample in 50) is not counted as, nor delays, the answer."""
        if self.last_command is not None:
            self._out.hold(self.last_command, checked=True)  # encoded by the put: within its rules
