"""Thin Zenoh node of the position controller: drive A's feedback and set-points in, drive A's commands out.

Per feedback frame k the node calls :meth:`PositionController.step` and publishes ``DriveCommand(seq=k)``
(docs/architecture.md, "Sample timing"). In lockstep it first waits, bounded by ``lockstep_timeout_s``, for
``Setpoint(sample=k)`` (a timeout is a counted ``missing_inputs`` and the newest set-point is held); in real
time it answers at once with the newest set-point (a stale one is counted in ``late_inputs``).

On SIGINT/SIGTERM the controller quick-stops the drive and keeps answering feedback with quick-stop words
until the drive reports it no longer operates, no feedback came for 0.1 s, or ``shutdown_timeout_s``
passes; then the session closes.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Unpack

from protocols.bus import Bus, Inbox, RecordingPublisher
from protocols.errors import ConfigError
from protocols.frames import (
    DriveFeedback,
    ProtocolError,
    Setpoint,
    decode_frames,
)
from protocols.keys import Axis, ServiceName
from protocols.node import (
    STANDARD_COUNTERS,
    Counters,
    NodeContext,
    NodeOptions,
)
from protocols.node_shell import LOG_FORMAT_EPOCH, ShellOptions, node_main, open_node
from services.controller.core import ControllerConfig, PositionController
from services.controller.position_stream import ControlLaw, make_controller
from services.drive.answering import AnsweringLoop
from services.drive.feedback import FEEDBACK_COUNTERS
from services.drive.shutdown import serve_then_quick_stop

__all__ = ["ControllerNodeConfig", "main", "run"]

_log = logging.getLogger("rc_hil.controller")

SERVICE = ServiceName.CONTROLLER
_CORE_COUNTERS = tuple(PositionController().counters())
_OWN_COUNTERS = ("lockstep_timeouts", *FEEDBACK_COUNTERS)
#: While set-points are held this many samples past the one answered, the set-point inbox is not polled
#: after an answer (the trajectory's default lead is 0.15 s, 300 samples at 2 kHz; a shorter lead polls
#: after every answer, as before).
SETPOINT_POLL_AHEAD_SAMPLES = 100


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Everything ``rc-hil controller`` needs.

    Parameters
    ----------
    node
        Rig and Zenoh options.
    controller
        Gains, limits, timeouts of the step object.
    lockstep
        Wait (bounded) for the set-point of each feedback sample instead of using the newest one.
    lockstep_timeout_s
        Longest wait for one set-point in lockstep.
    acknowledge_fault
        Acknowledge a latched drive fault found at start (faults are otherwise never acknowledged).
    shutdown_timeout_s
        Longest time spent quick-stopping the drive on exit.
    law
        ``cascade`` (demand current, current mode) or ``position-stream`` (the set-point as the drive's
        position demand, :class:`~services.controller.position_stream.PositionStreamController`).
    """

    node: NodeOptions = field(default_factory=NodeOptions)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    lockstep: bool = False
    lockstep_timeout_s: float = 0.5
    acknowledge_fault: bool = False
    shutdown_timeout_s: float = 0.5
    law: ControlLaw = ControlLaw.CASCADE

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "law", ControlLaw(self.law))
        except ValueError:
            raise ConfigError(f"law: expected cascade or position-stream, got {self.law!r}") from None
        if not self.lockstep_timeout_s > 0.0:
            raise ConfigError(f"lockstep_timeout_s: must be > 0, got {self.lockstep_timeout_s!r}")
        if not self.shutdown_timeout_s >= 0.0:
            raise ConfigError(f"shutdown_timeout_s: must be >= 0, got {self.shutdown_timeout_s!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        return {
            "service": SERVICE,
            **self.node.to_dict(),
            "mode": "lockstep" if self.lockstep else "realtime",
            "lockstep_timeout_s": self.lockstep_timeout_s,
            "acknowledge_fault": self.acknowledge_fault,
            "shutdown_timeout_s": self.shutdown_timeout_s,
            "law": self.law.value,
            "controller": self.controller.to_dict(),
        }


class _Loop(AnsweringLoop):
    """The node body: decode, pair, step, publish; counters mirrored into the node's health."""

    core: PositionController

    def __init__(
        self,
        node: NodeContext,
        config: ControllerNodeConfig,
        inbox: Inbox,
        out: RecordingPublisher,
        setpoints: Inbox,
    ) -> None:
        core = make_controller(config.law, config.controller)
        super().__init__(node, core, "A", out, config.acknowledge_fault)
        self.config = config
        self.inbox = inbox
        self.setpoints = setpoints
        self.pending: deque[tuple[DriveFeedback, int]] = deque()  # with the wall clock it came at
        self._setpoint_key = node.keys.setpoint(Axis.A)
        self._feedback_key = node.keys.feedback(Axis.A)

    def take(self, key: str, payload: bytes) -> None:
        """Decode one message: set-points go to the core, feedback to ``pending``."""
        try:
            if key == self._feedback_key:
                received_ns = time.time_ns()
                self.pending.append((DriveFeedback.decode(payload), received_ns))
            else:  # the inbox carries exactly the feedback and set-point keys of axis A
                # One set-point, or a FrameBatch of them (the trajectory sends them ahead in batches).
                for setpoint in decode_frames(Setpoint, payload):
                    self.core.offer_setpoint(setpoint)
        except ProtocolError:
            self.rejected_frames += 1
            return
        self.frames_in += 1

    def take_setpoints(self) -> None:
        """Offer the core every set-point already received (they arrive a sample ahead of their feedback)."""
        recv = self.setpoints.recv
        while (message := recv(0)) is not None:
            self.take(message.key, message.payload)

    def wait_for_setpoint(self, sample: int) -> None:
        """Lockstep: take set-points until ``Setpoint(sample)`` is there or the timeout passes.

        No wait once the set-point stream is past ``sample``: set-points come in order, so this one is
        lost for good (e.g. published before a restarted controller subscribed). Waiting for it anyway
        left a controller that had fallen behind the emulator waiting the full timeout for every old
        feedback frame in its queue, so it never caught up.
        """
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        while not self.core.has_setpoint(sample) and not self.core.setpoint_passed(sample):
            remaining = deadline - time.monotonic()
            if remaining <= 0.0 or self.node.stop:
                self.node.counters.add("lockstep_timeouts")
                return
            message = self.setpoints.recv(min(remaining, 0.1))
            if message is not None:
                self.take(message.key, message.payload)

    def answer(self, feedback: DriveFeedback, received_ns: int | None = None) -> None:
        """Step the core on one feedback frame (received at wall clock ``received_ns``), publish its
        command."""
        self.last_feedback_s = time.monotonic()
        if self.feedback.settled(feedback):
            return
        if self.config.lockstep and not self.core.sequencer.quick_stop_requested:
            self.wait_for_setpoint(feedback.seq)
        self.feedback.answer(self.core.step(feedback))
        self.latency.note(feedback.timestamp_ns, time.time_ns(), received_ns)
        self.feedback.record()
        self.frames_out += 1
        self.sync()

    def mirror_counters(self) -> dict[str, int]:
        """The core's counters, its stale and missing set-points also as the standard input counters."""
        grown = super().mirror_counters()
        if "setpoints_stale" in grown:
            self.node.counters.add("late_inputs", grown["setpoints_stale"])
        if "setpoints_missing" in grown:
            self.node.counters.add("missing_inputs", grown["setpoints_missing"])
        return grown

    def faulted(self) -> bool:
        """A drive error, or the set-point stream lost."""
        return super().faulted() or self.core.trajectory_lost

    def serve(self, running: Callable[[], bool]) -> None:
        """Answer feedback frames while ``running()``.

        Feedback and set-points come from two single-key inboxes, so the wait for feedback blocks inside
        Zenoh (:mod:`protocols.zenoh_bus`); the set-points received meanwhile are taken after each answer
        (before it only when its own set-point is not there yet).
        """
        control = self.control
        has_setpoint = self.core.has_setpoint
        setpoint_passed = self.core.setpoint_passed
        while running():
            if control.pending:  # between two samples: a command never lands mid-step
                control.apply_pending()
            answered = None
            while self.pending:
                feedback, received_ns = self.pending.popleft()
                if not has_setpoint(feedback.seq):
                    self.take_setpoints()  # its set-point may be in the inbox still
                self.answer(feedback, received_ns)
                answered = feedback.seq
            # After the answer, off the feedback -> command path: the set-points run ahead (a batch of
            # them, decoded and offered one by one, took its sample's answer ~0.1 ms later). While the
            # ones held reach far enough ahead, the inbox is left for later: a batch comes every ~50
            # samples, and a poll of an empty inbox after each answer was a Zenoh call in vain.
            if answered is None or not setpoint_passed(answered + SETPOINT_POLL_AHEAD_SAMPLES):
                self.take_setpoints()
            message = self.inbox.recv(0.05)
            if message is None:
                self.sync()  # idle: keep the health counters current
            else:
                self.take(message.key, message.payload)


def run(
    config: ControllerNodeConfig,
    *,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> int:
    """Run the controller node until ``stop`` (or SIGINT/SIGTERM), then quick-stop the drive; exit code."""
    counters = Counters(*[n for n in _CORE_COUNTERS if n not in STANDARD_COUNTERS], *_OWN_COUNTERS)
    with open_node(SERVICE, config, counters=counters, bus=bus, **shell) as node:
        keys = node.keys
        inbox = node.bus.inbox([keys.feedback(Axis.A)])
        setpoints = node.bus.inbox([keys.setpoint(Axis.A)])
        out = node.control_publisher(keys.command(Axis.A))
        loop = _Loop(node, config, inbox, out, setpoints)
        node.health_hooks.append(loop.publish_figures)  # percentiles off the answer path
        try:
            serve_then_quick_stop(loop, node, config.shutdown_timeout_s, _log, "A")
        finally:
            loop.sync(force=True)
            inbox.close()
            setpoints.close()
    return 0


def main(config: ControllerNodeConfig) -> int:
    """Entry point of ``rc-hil controller``."""
    return node_main(run, config, log_format=LOG_FORMAT_EPOCH, log=_log)
