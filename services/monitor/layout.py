"""The recording layout: the files of a run directory and the entity paths and event texts of a recording.

One implementation for the monitor (which records what crossed the bus) and the in-process runner (which
writes the same recording from the arrays it kept), so a viewer, a plot or a test reads either alike.
Pure: names and strings only, no Rerun.
"""

from __future__ import annotations

from protocols.frames import ErrorCode, drive_state_name

__all__ = [
    "CONTROL_POINTS",
    "CYCLE_SERIES",
    "DRIVE_WORDS",
    "EVENTS",
    "FEEDBACK_SERIES",
    "KNOT_SERIES",
    "LIVE_NAME",
    "RECORDING_FILE",
    "SETPOINT_SERIES",
    "SUMMARY_FILE",
    "TRACE_FILE",
    "TRACKING_ERROR",
    "axis_prefix",
    "drive_event",
    "recording_name",
    "unstable_cycle_event",
]

#: ``summary.json``: the monitor's run summary (:func:`services.monitor.summary.build_summary`).
SUMMARY_FILE = "summary.json"
#: ``trace.npz``: the trace axis's sample-rate signals for the run plots.
TRACE_FILE = "trace.npz"
#: The first recording of a run; a restarted monitor continues in ``recording-2.rrd``, ...
RECORDING_FILE = "recording.rrd"
#: The monitor's note in the run directory of where to watch the run (``live_stream``, ``web_viewer``,
#: ``recording``), written by its node before it goes alive; ``rc-hil up`` prints it.
LIVE_NAME = "live.json"

#: Text log entity: drive state changes, health status changes, instability reasons, live commands.
EVENTS = "events"
#: Series of an axis's feedback (``axis_X/feedback/...``), one row per sample.
FEEDBACK_SERIES = ("position_m", "current_ma", "demand_current_ma")
#: The drive words (``axis_X/drive/...``): one row whenever any of them changes.
DRIVE_WORDS = ("state", "status_word", "warn_word", "error_code")
#: Series of an axis's set-points (``axis_X/setpoint/...``), one row per sample.
SETPOINT_SERIES = ("position_m", "velocity_m_s")
#: Series of an axis's knot frames (``axis_X/knot/...``), one row per knot (paper Fig. 6 and Fig. 8).
KNOT_SERIES = ("error_m", "target_m", "measured_m")
#: Series of an axis's cycle frames (``axis_X/cycle/...``), one row per trajectory period.
CYCLE_SERIES = ("via_error_max_m", "via_error_rms_m", "intersample_error_max_m", "rc_active", "stable")
#: Set-point of sample k minus the measured position of sample k (``axis_X/tracking_error_m``).
TRACKING_ERROR = "tracking_error_m"
#: The vector of p^r_j − p*_j of every control point j, one row per RC update (eq. 8).
CONTROL_POINTS = "control_points/change_m"


def axis_prefix(axis: str) -> str:
    """Entity path prefix of an axis's series: ``"axis_A"``."""
    return f"axis_{axis}"


def recording_name(rig: str, run_name: str) -> str:
    """The name a recording shows in the viewer: rig and run directory."""
    return f"rc-hil {rig} {run_name}"


def drive_event(axis: str, state: int, error_code: int, sample: int) -> tuple[str, str]:
    """The event text and level (``"INFO"``, ``"WARN"`` with an error) of a drive state or error change."""
    text = f"drive {axis}: {drive_state_name(state)} at sample {sample}"
    if not error_code:
        return text, "INFO"
    try:
        error = ErrorCode(error_code).name
    except ValueError:
        error = f"0x{error_code:04x}"
    return f"{text}, error {error}", "WARN"


def unstable_cycle_event(axis: str, cycle: int, reason: str) -> str:
    """The event text (level ``"WARN"``) of a cycle the trajectory reported unstable."""
    return f"axis {axis} cycle {cycle} unstable: {reason}"
