"""The per-cycle progress bar both runners show (``rc-hil up`` over Zenoh and in process)."""

from __future__ import annotations

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from protocols.frames import CycleFrame

__all__ = ["cycle_progress", "cycle_status"]


def cycle_progress(show: bool) -> Progress:
    """A progress bar of trajectory periods with the last cycle's status beside it (``error`` field)."""
    return Progress(
        TextColumn("[bold]cycle"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[error]}"),
        TimeElapsedColumn(),
        disable=not show,
    )


def cycle_status(frame: CycleFrame) -> str:
    """The text shown for a finished cycle: its largest via-point error, RC on/off, instability."""
    rc = "RC on" if frame.rc_active else "RC off"
    state = "" if frame.stable else f" [red]unstable: {frame.reason}"
    return f"via error max {frame.via_error_max_m * 1e6:9.1f} um ({rc}){state}"
