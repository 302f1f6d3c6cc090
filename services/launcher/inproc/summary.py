"""``summary.json`` of an in-process run, in the monitor's schema."""

from __future__ import annotations

import os
from typing import Any

from protocols.control import event_record
from protocols.frames import HealthFrame
from protocols.keys import Axis, RigKeys
from services.launcher.inproc.loop import InprocResult
from services.monitor.accounting import FrameAccounting
from services.monitor.summary import build_summary

__all__ = ["inproc_summary"]


def inproc_summary(
    result: InprocResult, run_config: dict[str, Any], rig: str, **extra: Any
) -> dict[str, Any]:
    """``summary.json`` of an in-process run, in the monitor's schema (:func:`build_summary`).

    ``services`` hold this process's pid and each step object's counters, ``timing`` the emulator's
    samples and late/missed commands (latency ``null``: nothing crosses a transport), ``streams`` the
    frames each key would have carried (no gaps: nothing can be lost in process).
    """
    pid = os.getpid()
    t_ns = max(result.samples - 1, 0) * result.setup.emulator.period_ns
    health = {
        name: HealthFrame(
            service=name,
            pid=pid,
            timestamp_ns=t_ns,
            status=result.statuses[name],
            counters=counters,
            figures={},
        )
        for name, counters in result.counters.items()
    }
    keys = RigKeys(rig)
    accounting = FrameAccounting()
    received = {
        keys.feedback(Axis.A): result.samples,
        keys.feedback(Axis.B): result.samples,
        keys.command(Axis.A): result.samples,
        keys.command(Axis.B): result.samples,
        keys.setpoint(Axis.A): result.samples + 1,
        keys.knot(Axis.A): len(result.knots),
        keys.cycle(Axis.A): len(result.cycles),
    }
    for key, count in received.items():
        accounting.stats(key).received = count
    return build_summary(
        config=run_config,
        health=health,
        cycles=result.cycles,
        accounting=accounting,
        cycle_axes=["A"] * len(result.cycles),
        commands=[event_record(event) for event in result.commands],
        **extra,
    )
