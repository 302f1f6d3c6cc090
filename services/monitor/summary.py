"""The run summary (``summary.json``): its schema, from health frames, cycle frames and accounting."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from protocols import CycleFrame, HealthFrame, HealthStatus
from services.monitor.accounting import FrameAccounting

__all__ = ["TIMING_COUNTERS", "TIMING_FIGURES", "build_summary"]

# HealthFrame names the summary's ``timing`` section is read from (the emulator's health frame). A
# total counter (``late_commands``) wins; otherwise the per-drive counters (``late_a`` + ``late_b``) add up.
TIMING_COUNTERS = {"samples": "samples", "late_commands": "late", "missed_commands": "missed"}
TIMING_FIGURES = {"p50": "latency_p50_us", "p99": "latency_p99_us", "max": "latency_max_us"}


def _timing_count(counters: Mapping[str, int], total: str, per_drive: str) -> int | None:
    """``counters[total]``, else the sum of the per-drive ``{per_drive}_{axis}`` counters, else None."""
    if total in counters:
        return counters[total]
    parts = [value for name, value in counters.items() if re.fullmatch(rf"{per_drive}_[a-z]", name)]
    return sum(parts) if parts else None


def _finite_or_none(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def build_summary(
    *,
    config: Mapping[str, Any],
    health: Mapping[str, HealthFrame],
    cycles: Sequence[CycleFrame],
    accounting: FrameAccounting,
    timing_service: str = "emulator",
    monitor_entry: Mapping[str, Any] | None = None,
    cycle_axes: Sequence[str] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Assemble ``summary.json`` (whole-loop issue) from health frames, cycle frames and accounting.

    Parameters
    ----------
    config
        Every parameter of the run (copied verbatim under ``"config"``).
    health
        Latest :class:`HealthFrame` per service.
    cycles
        Every :class:`CycleFrame` accepted, in arrival order.
    accounting
        The per-key counters.
    timing_service
        Service whose health supplies ``timing``: counters ``samples``, ``late_commands`` (or the
        per-drive ``late_a``, ``late_b``, ... added up), ``missed_commands`` (or ``missed_a``, ...)
        and figures ``latency_p50_us``, ``latency_p99_us``, ``latency_max_us`` (lockstep: feedback
        published -> command received), ``jitter_max_us`` and ``jitter_max_sample`` (the longest stall
        of the drive's schedule and its sample). In real time the drive measures no latency (it never
        waits for a command): ``latency_us`` is then the worst ``answer_latency_*`` (feedback stamp ->
        command put) of the services that report one, each also under ``answer_latency_us``. ``None``
        where nobody reported a figure, e.g. a real drive without the emulator.
    monitor_entry
        The monitor's own ``services`` entry (``pid`` and counters), if any.
    cycle_axes
        Axis of each cycle frame (added to a cycle entry only when more than one axis reports cycles).
    **extra
        Further top-level keys (``recording_id``, ``recordings``, ...).

    Returns
    -------
    dict
        JSON-ready: ``config``, ``services``, ``cycles``, ``stable``, ``stability_reason``, ``timing``,
        ``streams``, ``rejected_frames``, plus ``extra``. ``rejected_frames`` is the whole rig's count of
        refused frames, the sum of every service's ``rejected_frames`` in ``services`` (each service
        counts what it refused on the keys it reads; the monitor's count is ``accounting``'s, exact at
        this moment, also where no monitor entry was given).
    """
    services: dict[str, dict[str, Any]] = {}
    for name, frame in sorted(health.items()):
        services[name] = {
            "pid": frame.pid,
            "status": frame.status,
            **frame.counters,
            "figures": dict(frame.figures),
        }
    if monitor_entry is not None:
        services["monitor"] = dict(monitor_entry)
    if accounting.rejected_total or "monitor" in services:
        services.setdefault("monitor", {})["rejected_frames"] = accounting.rejected_total

    axes = list(cycle_axes) if cycle_axes is not None else []
    several_axes = len(set(axes)) > 1
    cycle_rows = []
    for i, frame in enumerate(cycles):
        row: dict[str, Any] = {
            "index": frame.cycle,
            "rc_active": frame.rc_active,
            "via_error_max_m": frame.via_error_max_m,
            "via_error_rms_m": frame.via_error_rms_m,
            "intersample_error_max_m": frame.intersample_error_max_m,
            "stable": frame.stable,
        }
        if several_axes and i < len(axes):
            row["axis"] = axes[i]
        cycle_rows.append(row)

    stable = True
    reason = ""
    for frame in cycles:
        if not frame.stable:
            stable, reason = False, f"cycle {frame.cycle}: {frame.reason or 'reported unstable'}"
            break
    if stable:
        for name, frame in sorted(health.items()):
            if frame.status == HealthStatus.UNSTABLE:
                stable, reason = False, f"service {name} reported {frame.status}"
                break

    timing_frame = health.get(timing_service)
    counters = timing_frame.counters if timing_frame is not None else {}
    figures = timing_frame.figures if timing_frame is not None else {}
    timing: dict[str, Any] = {
        name: _timing_count(counters, name, per_drive) for name, per_drive in TIMING_COUNTERS.items()
    }
    timing["latency_us"] = {
        label: _finite_or_none(figures.get(name)) for label, name in TIMING_FIGURES.items()
    }
    timing["latency_source"] = timing_service if timing["latency_us"]["p50"] is not None else None
    # Real time: the drive measures no latency (it never waits); the answering services do.
    answers = {
        name: {
            label: _finite_or_none(frame.figures.get(f"answer_{name_}"))
            for label, name_ in TIMING_FIGURES.items()
        }
        for name, frame in sorted(health.items())
        if "answer_latency_p50_us" in frame.figures
    }
    timing["answer_latency_us"] = answers
    if timing["latency_source"] is None and answers:
        timing["latency_us"] = {
            label: max((entry[label] for entry in answers.values() if entry[label] is not None), default=None)
            for label in TIMING_FIGURES
        }
        timing["latency_source"] = "answer latency (feedback stamp -> command put), worst of " + ", ".join(
            sorted(answers)
        )
    stall = _finite_or_none(figures.get("jitter_max_us"))
    timing["longest_stall_us"] = stall
    sample = figures.get("jitter_max_sample")
    timing["longest_stall_sample"] = int(sample) if stall is not None and sample is not None else None
    # Real time: emulated time lost to the emulator's own stalls (its schedule moved back by them).
    timing["slipped_us"] = _finite_or_none(figures.get("slipped_us"))
    timing["source"] = timing_service if timing_frame is not None else None

    return {
        "config": dict(config),
        "services": services,
        "cycles": cycle_rows,
        "stable": stable,
        "stability_reason": reason,
        "timing": timing,
        "streams": {key: stats.as_dict() for key, stats in sorted(accounting.streams.items())},
        "rejected_frames": sum(int(entry.get("rejected_frames", 0)) for entry in services.values()),
        **extra,
    }
