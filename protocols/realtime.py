"""Real-time scheduling of the loop's processes (Linux SCHED_FIFO); no zenoh, no clock of the loop.

A 2 kHz loop on a shared machine needs its processes woken on time: under the normal policy a sleeper
woke hundreds of microseconds late whenever other jobs kept the cores busy. ``--rt-priority`` takes

``auto`` (the default of ``rc-hil up``)
    SCHED_FIFO where the process may use it (root, ``CAP_SYS_NICE``, or an ``RLIMIT_RTPRIO`` high
    enough); elsewhere the normal policy with one warning that names the capability.
``off`` (or ``0``)
    The normal policy.
``1`` .. ``99``
    SCHED_FIFO at that base priority; refused with a clear error where it is not permitted.

The launcher gives each service the base plus its :data:`REALTIME_OFFSETS` entry; a service started by
hand applies its own ``--rt-priority`` before its Zenoh session (and its threads) start, so every thread
of the process runs under the same policy (threads inherit it from the thread that starts them).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

__all__ = [
    "AUTO_BASE_PRIORITY",
    "CAPABILITY_HINT",
    "EMULATOR_COMPUTE_STEP_DOWN",
    "REALTIME_OFFSETS",
    "RealtimeRefusedError",
    "RtPriority",
    "make_realtime",
    "realtime_permitted",
]

#: Base SCHED_FIFO priority of ``auto``: low in the 1..99 range, below the kernel's own threads (50).
AUTO_BASE_PRIORITY = 10

#: Offsets above the base: the answers to a feedback frame (controller, disturbance) before the set-point
#: one sample ahead (trajectory), so on two cores the trajectory's step never sits between a feedback and
#: its command; the monitor lowest, but real-time too, so that normal-priority jobs cannot starve it.
REALTIME_OFFSETS = {
    "emulator": 3,
    "controller": 2,
    "disturbance": 2,
    "bridge": 3,
    "trajectory": 1,
    "monitor": 0,
    # Where services are its clients (a rig split over two hosts, one router each, linked) every feedback
    # and command passes the router twice: as high as the services that answer a feedback.
    "router": 2,
}

#: How far below its own priority the emulator computes its next sample (decodes what it latched, steps
#: the drives and the axis) once that sample's feedback is out: to the trajectory's level, under the
#: controller and the disturbance, whose answers are due in the same period; it has until the next
#: boundary. Back up before it sleeps, so it wakes on time. Measured: docs/performance.md, "Ninth session".
EMULATOR_COMPUTE_STEP_DOWN = REALTIME_OFFSETS["emulator"] - REALTIME_OFFSETS["trajectory"]

CAPABILITY_HINT = (
    "SCHED_FIFO is not permitted here: run as root, grant CAP_SYS_NICE (docker compose: cap_add: "
    "[SYS_NICE]; a binary: setcap cap_sys_nice+ep), or raise RLIMIT_RTPRIO (ulimit -r)"
)


class RealtimeRefusedError(RuntimeError):
    """An explicit ``--rt-priority N`` that this process may not have."""


@dataclass(frozen=True, slots=True)
class RtPriority:
    """A parsed ``--rt-priority`` value.

    Parameters
    ----------
    base
        SCHED_FIFO base priority 1..99, or 0 for the normal policy.
    auto
        Chosen by ``auto``: fall back to the normal policy (with a warning) where SCHED_FIFO is refused.
    """

    base: int = 0
    auto: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.base, bool) or not isinstance(self.base, int) or not 0 <= self.base <= 99:
            raise ValueError(
                f"rt_priority: expected auto, off or a SCHED_FIFO priority 1..99, got {self.base!r}"
            )

    @classmethod
    def parse(cls, value: str | int | RtPriority) -> RtPriority:
        """``"auto"``, ``"off"``/``"0"``/``0`` or ``"1"``..``"99"``; ``ValueError`` naming the option."""
        if isinstance(value, RtPriority):
            return value
        if isinstance(value, str):
            text = value.strip().lower()
            if text == "auto":
                return cls(AUTO_BASE_PRIORITY, auto=True)
            if text == "off":
                return cls(0)
            try:
                value = int(text)
            except ValueError:
                raise ValueError(f"rt_priority: expected auto, off or 1..99, got {value!r}") from None
        return cls(value)

    @property
    def enabled(self) -> bool:
        """Whether SCHED_FIFO is asked for."""
        return self.base > 0

    def for_service(self, service: str) -> int:
        """The SCHED_FIFO priority of ``service`` (base + offset, at most 99; 0 when off)."""
        if not self.enabled:
            return 0
        role = service.split("-", 1)[0]  # bridge-a, bridge-b: the bridge's offset
        return min(self.base + REALTIME_OFFSETS.get(role, 0), 99)

    def cli_value(self) -> str:
        """The value that parses back to this setting (for a child's command line)."""
        if self.auto:
            return "auto"
        return str(self.base) if self.enabled else "off"

    def __str__(self) -> str:
        return self.cli_value()


def make_realtime(pid: int, priority: int) -> bool:
    """Put process ``pid`` (``0``: this one; every thread it has now) under SCHED_FIFO ``priority``.

    Returns False where it is not permitted (no capability, or the process is gone).
    """
    param = os.sched_param(priority)
    target = os.getpid() if pid == 0 else pid
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{target}/task")]
    except OSError:
        tids = [target]
    try:
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
    except OSError:  # PermissionError, ProcessLookupError: the same answer, not permitted here
        return False
    return True


def realtime_permitted(priority: int = 99) -> bool:
    """Whether this process may run SCHED_FIFO at ``priority`` (tried on this thread, then undone)."""
    try:
        policy = os.sched_getscheduler(0)
        param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    with contextlib.suppress(OSError):  # leaving SCHED_FIFO is always permitted
        os.sched_setscheduler(0, policy, param)
    return True
