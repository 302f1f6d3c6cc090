"""The part of a drive-owning node's loop that is not its answer path: set-up, figures, health sync.

The controller (drive A) and the disturbance (drive B) answer each feedback frame with a command; how
they receive and step stays in each node (:meth:`serve`, the real-time path). What is the same in both is
here: the feedback gate, the answer latency, the operator's drive commands, and the sync that mirrors
the core's counters into the node's health at most every 0.1 s.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Protocol

from protocols.bus import RecordingPublisher
from protocols.frames import DriveState, HealthStatus
from protocols.node import NodeContext, TotalsMirror
from protocols.timing import AnswerLatency
from services.drive.commands import OperatedCore, drive_commands
from services.drive.feedback import FeedbackGate

__all__ = ["SYNC_EVERY_S", "AnsweringCore", "AnsweringLoop"]

SYNC_EVERY_S = 0.1
"""Longest time between two mirrors of the core's counters into the node's (while frames come)."""


class AnsweringCore(OperatedCore, Protocol):
    """What the loop needs of a drive's step object beyond the commands: its counters."""

    def counters(self) -> Mapping[str, int]: ...


class AnsweringLoop:
    """Shared state and health of a drive-owning node's loop; a subclass adds ``serve``.

    Parameters
    ----------
    node
        The open node (counters, figures, control desk, stop flag).
    core
        The drive's step object.
    drive
        ``"A"`` or ``"B"``, as the operator's commands name it.
    out
        Where the drive's commands go.
    acknowledge_fault
        Acknowledge a latched drive fault found at start.
    """

    def __init__(
        self,
        node: NodeContext,
        core: AnsweringCore,
        drive: str,
        out: RecordingPublisher,
        acknowledge_fault: bool,
    ) -> None:
        self.node = node
        self.out = out
        self.core = core
        if acknowledge_fault:
            self.core.acknowledge_fault()
        self.feedback = FeedbackGate(node.counters, out)
        self.last_feedback_s = 0.0
        self._mirror = TotalsMirror(node.counters)
        # Frame counts of the answer path, plain ints: mirrored into the node's locked counters with the
        # core's totals (every sync), not two locked adds per answer.
        self.frames_in = 0
        self.frames_out = 0
        self.rejected_frames = 0
        self._next_sync = 0.0
        self.latency = AnswerLatency()
        self.control = node.control
        stopping = lambda: (node.stop.reason or "stop requested") if node.stop else None  # noqa: E731
        for spec in drive_commands(self.core, drive, lambda: self.feedback.last_seq + 1, stopping):
            self.control.register(spec)

    def publish_figures(self) -> None:
        """The answer latency's percentiles into the node's figures (from the health thread)."""
        for name, value in self.latency.figures().items():
            self.node.figures.set(name, value)

    def totals(self) -> dict[str, int]:
        """The core's counters and the loop's frame counts, cumulative (what the mirror takes)."""
        return {
            **self.core.counters(),
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "rejected_frames": self.rejected_frames,
        }

    def mirror_counters(self) -> dict[str, int]:
        """Mirror :meth:`totals` into the node's counters; the names that grew and by how much (a
        subclass may map some onto standard ones)."""
        return self._mirror.update(self.totals())

    def faulted(self) -> bool:
        """Whether the health status is ``FAULTED``: the drive reports an error."""
        return self.core.last_state == DriveState.ERROR

    def sync(self, force: bool = False) -> None:
        """Mirror the core's counters into the node's (every 0.1 s) and set the health status."""
        now = time.monotonic()
        if not force and now < self._next_sync:
            return
        self._next_sync = now + SYNC_EVERY_S
        if force:
            self.publish_figures()
        self.mirror_counters()
        if self.node.stop:
            status = HealthStatus.STOPPING
        else:
            status = HealthStatus.FAULTED if self.faulted() else HealthStatus.RUNNING
        if status != self.node.status:
            self.node.set_status(status)
