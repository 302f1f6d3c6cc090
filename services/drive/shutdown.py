"""Thin-shell shutdown shared by the nodes that command a drive (controller: drive A, disturbance: B)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Protocol

from protocols.frames import HealthStatus
from protocols.node import NodeContext

#: Quick-stop phase ends after this long without feedback: the drive (or the emulator) is gone.
QUICK_STOP_IDLE_S = 0.1


class ServingLoop(Protocol):
    """What :func:`serve_then_quick_stop` needs of a node loop (controller and disturbance nodes)."""

    last_feedback_s: float

    @property
    def core(self) -> StoppableCore: ...

    def serve(self, running: Callable[[], bool]) -> None: ...


class StoppableCore(Protocol):
    """A step object that can quick-stop its drive and tell when the drive no longer operates."""

    @property
    def stopped(self) -> bool: ...

    def shutdown(self) -> None: ...


def serve_then_quick_stop(
    loop: ServingLoop, node: NodeContext, shutdown_timeout_s: float, log: logging.Logger, drive: str
) -> None:
    """Serve until the node is asked to stop, then quick-stop the drive before the session closes.

    The quick-stop phase keeps answering feedback with quick-stop control words until the drive reports
    that it no longer operates, ``shutdown_timeout_s`` passes, or no feedback came for
    :data:`QUICK_STOP_IDLE_S` (the drive is gone).
    """
    loop.serve(lambda: not node.stop)
    log.info("stopping (%s): quick-stopping drive %s", node.stop.reason, drive)
    loop.core.shutdown()
    node.set_status(HealthStatus.STOPPING)
    deadline = time.monotonic() + shutdown_timeout_s
    loop.last_feedback_s = time.monotonic()
    loop.serve(
        lambda: (
            not loop.core.stopped
            and time.monotonic() < min(deadline, loop.last_feedback_s + QUICK_STOP_IDLE_S)
        )
    )
