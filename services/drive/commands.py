"""An operator's live commands to a drive-owning service (controller: drive A, disturbance: drive B).

``acknowledge`` a latched drive fault, ``quick-stop`` the drive, ``resume`` after an operator's quick stop.
Each is a :class:`~protocols.control.CommandSpec` run on the service's loop thread, so it changes the
drive sequencer between two samples; the reply names the sample from which the control word changes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from protocols.control import CommandRefusedError, CommandSpec, Outcome
from protocols.frames import DriveState, drive_state_name
from services.drive.sequencer import DriveSequencer

__all__ = ["drive_commands"]


class OperatedCore(Protocol):
    """What the commands need of a step object: its sequencer, the drive's last state, the acknowledge."""

    sequencer: DriveSequencer
    last_state: int

    def acknowledge_fault(self) -> None: ...


def drive_commands(
    core: OperatedCore,
    drive: str,
    next_sample: Callable[[], int],
    stopping: Callable[[], str | None] = lambda: None,
) -> list[CommandSpec]:
    """The three drive commands for ``core``; ``next_sample()`` is the first sample a change reaches,
    ``stopping()`` why the service is stopping (``None`` while it runs: it then refuses them all)."""

    def refuse_when_stopping() -> None:
        reason = stopping()
        if reason is not None:
            raise CommandRefusedError(f"the service is stopping ({reason}): drive {drive} stays stopped")

    def lost_trajectory() -> bool:
        return bool(getattr(core, "trajectory_lost", False))

    def acknowledge(args: dict[str, Any]) -> Outcome:
        refuse_when_stopping()
        if core.last_state != DriveState.ERROR and not lost_trajectory():
            raise CommandRefusedError(
                f"drive {drive} has no fault to acknowledge (state {drive_state_name(core.last_state)})"
            )
        core.acknowledge_fault()
        sample = next_sample()
        return Outcome(True, f"drive {drive}: fault acknowledge from sample {sample}", -1, sample)

    def quick_stop(args: dict[str, Any]) -> Outcome:
        refuse_when_stopping()
        if core.sequencer.quick_stop_requested:
            raise CommandRefusedError(f"drive {drive} is already quick-stopped")
        core.sequencer.request_quick_stop()
        sample = next_sample()
        return Outcome(True, f"drive {drive}: quick stop from sample {sample}", -1, sample)

    def resume(args: dict[str, Any]) -> Outcome:
        refuse_when_stopping()
        if not core.sequencer.quick_stop_requested:
            raise CommandRefusedError(f"drive {drive} is not quick-stopped: nothing to resume")
        if lost_trajectory():
            raise CommandRefusedError(
                f"drive {drive} was stopped for a lost trajectory: acknowledge it (once set-points flow)"
            )
        core.sequencer.resume()
        sample = next_sample()
        return Outcome(True, f"drive {drive}: operation enabled again from sample {sample}", -1, sample)

    return [
        CommandSpec("acknowledge", f"acknowledge drive {drive}'s latched fault", acknowledge),
        CommandSpec("quick-stop", f"quick-stop drive {drive} (it stays stopped until resume)", quick_stop),
        CommandSpec("resume", f"enable drive {drive} again after an operator's quick stop", resume),
    ]
