"""Thin Zenoh node of the disturbance service: drive B's feedback in, drive B's commands out.

Per feedback frame k of drive B it calls :meth:`DisturbanceService.step` and publishes
``DriveCommand(seq=k)`` (docs/architecture.md, "Sample timing", step 4). On SIGINT/SIGTERM it quick-stops
drive B and answers feedback with quick-stop words until the drive reports it no longer operates, no
feedback came for 0.1 s, or ``shutdown_timeout_s`` passes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Unpack

from protocols.bus import Bus, Inbox, RecordingPublisher
from protocols.errors import ConfigError
from protocols.frames import DriveFeedback, ProtocolError
from protocols.keys import Axis, ServiceName
from protocols.node import (
    STANDARD_COUNTERS,
    Counters,
    NodeContext,
    NodeOptions,
)
from protocols.node_shell import LOG_FORMAT_EPOCH, ShellOptions, node_main, open_node
from services.disturbance.core import DisturbanceConfig, DisturbanceService
from services.drive.answering import AnsweringLoop
from services.drive.feedback import FEEDBACK_COUNTERS
from services.drive.shutdown import serve_then_quick_stop

__all__ = ["DisturbanceNodeConfig", "main", "run"]

_log = logging.getLogger("rc_hil.disturbance")

SERVICE = ServiceName.DISTURBANCE
_CORE_COUNTERS = tuple(DisturbanceService().counters())
_OWN_COUNTERS = FEEDBACK_COUNTERS


@dataclass(frozen=True)
class DisturbanceNodeConfig:
    """Everything ``rc-hil disturbance`` needs.

    Parameters
    ----------
    node
        Rig and Zenoh options.
    disturbance
        Load model and drive B's constants.
    acknowledge_fault
        Acknowledge a latched drive-B fault found at start (faults are otherwise never acknowledged).
    shutdown_timeout_s
        Longest time spent quick-stopping drive B on exit.
    """

    node: NodeOptions = field(default_factory=NodeOptions)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    acknowledge_fault: bool = False
    shutdown_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.shutdown_timeout_s >= 0.0:
            raise ConfigError(f"shutdown_timeout_s: must be >= 0, got {self.shutdown_timeout_s!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        return {
            "service": SERVICE,
            **self.node.to_dict(),
            "acknowledge_fault": self.acknowledge_fault,
            "shutdown_timeout_s": self.shutdown_timeout_s,
            "disturbance": self.disturbance.to_dict(),
        }


class _Loop(AnsweringLoop):
    """The node body: decode, step, publish; counters mirrored into the node's health."""

    core: DisturbanceService

    def __init__(
        self, node: NodeContext, config: DisturbanceNodeConfig, inbox: Inbox, out: RecordingPublisher
    ) -> None:
        super().__init__(node, DisturbanceService(config.disturbance), "B", out, config.acknowledge_fault)
        self.inbox = inbox

    def serve(self, running: Callable[[], bool]) -> None:
        """Answer drive B's feedback frames while ``running()``."""
        control = self.control
        while running():
            message = self.inbox.recv(0.05)
            received_ns = time.time_ns()
            if control.pending:  # between two samples: a command never lands mid-step
                control.apply_pending()
            if message is None:
                self.sync()  # idle: keep the health counters current
                continue
            try:
                feedback = DriveFeedback.decode(message.payload)
            except ProtocolError:
                self.rejected_frames += 1
                continue
            self.frames_in += 1
            self.last_feedback_s = time.monotonic()
            if self.feedback.settled(feedback):
                continue
            self.feedback.answer(self.core.step(feedback))
            self.latency.note(feedback.timestamp_ns, time.time_ns(), received_ns)
            self.feedback.record()
            self.frames_out += 1
            self.sync()


def run(
    config: DisturbanceNodeConfig,
    *,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> int:
    """Run the disturbance node until ``stop`` (or SIGINT/SIGTERM), then quick-stop drive B; exit code."""
    counters = Counters(*[n for n in _CORE_COUNTERS if n not in STANDARD_COUNTERS], *_OWN_COUNTERS)
    with open_node(SERVICE, config, counters=counters, bus=bus, **shell) as node:
        inbox = node.bus.inbox([node.keys.feedback(Axis.B)])
        out = node.control_publisher(node.keys.command(Axis.B))
        loop = _Loop(node, config, inbox, out)
        node.health_hooks.append(loop.publish_figures)  # percentiles off the answer path
        try:
            serve_then_quick_stop(loop, node, config.shutdown_timeout_s, _log, "B")
        finally:
            loop.sync(force=True)
            inbox.close()
    return 0


def main(config: DisturbanceNodeConfig) -> int:
    """Entry point of ``rc-hil disturbance``."""
    return node_main(run, config, log_format=LOG_FORMAT_EPOCH, log=_log)
