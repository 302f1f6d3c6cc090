"""Helpers many test modules share: drive frames, a free port, running rc-hil, a recording's rows, keys.

Kept apart from the harnesses (``faults_harness``, ``launcher_harness``) so that a unit test importing one
helper does not load a process harness.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import rerun as rr

from benchmarks.run_all import QUIET_STEAL_PERCENT, StealMeter
from protocols.frames import DriveFeedback, DriveState, Setpoint

__all__ = ["SUMMARY_KEYS", "TS_NS", "feedback", "free_port", "host_noise", "rc_hil", "rrd_rows", "setpoint"]

TS_NS = 500_000
"""The sample period Ts of the frames built here (0.5 ms, the bench's)."""

SUMMARY_KEYS = frozenset(
    {"config", "services", "cycles", "stable", "stability_reason", "timing", "streams", "rejected_frames"}
)
"""Top-level keys every ``summary.json`` of a Zenoh run has (its schema: ``services/monitor/summary.py``)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def rrd_rows(path: Path) -> Counter[str]:
    """Rows per (non-static) entity of an ``.rrd`` file, read with ``rr.chunk.RrdReader``.

    A file whose writer was killed has no footer (the reader warns about that, which is expected here)
    and may end in a torn message, which the reader leaves out.
    """
    rows: Counter[str] = Counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*footer.*")
        for chunk in rr.chunk.RrdReader(path).stream():
            if not chunk.is_static:
                rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


def feedback(
    seq: int, counts: int = 0, state: DriveState = DriveState.OPERATION_ENABLED, *, error_code: int = 0
) -> DriveFeedback:
    """Sample ``seq`` of a drive at ``counts`` in ``state``, stamped ``seq`` periods Ts after zero."""
    return DriveFeedback(
        seq=seq,
        timestamp_ns=seq * TS_NS,
        status_word=0,
        state=int(state),
        warn_word=0,
        error_code=error_code,
        position_counts=counts,
        current_ma=0,
        demand_current_ma=0,
    )


def setpoint(sample: int, position_m: float, velocity_m_s: float = 0.0) -> Setpoint:
    """The set-point of ``sample`` (cycle 0, RC off)."""
    return Setpoint(sample=sample, position_m=position_m, velocity_m_s=velocity_m_s, cycle=0, rc_active=False)


def rc_hil(*args: str, timeout_s: float = 60, **options: Any) -> subprocess.CompletedProcess[str]:
    """Run ``rc-hil args`` (``python -m services.cli``) to its end; its output captured as text.

    ``options`` go to :func:`subprocess.run` (``env``, ``check``, ``cwd``).
    """
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        **options,
    )


def host_noise(host: StealMeter) -> str | None:
    """Why the schedule's bounds (faults, misses, stalls) measure the host, not the loop; None if they don't.

    Seen on our VMs: the host took 2-24 % of the CPUs from a 2 kHz loop, and the bare floor
    (benchmarks/bench_floor.py) missed 16-55 % of its 500 us slots; the drives' watchdogs then trip
    whatever the monitor does.
    """
    steal = host.percent()
    if steal is not None and steal >= QUIET_STEAL_PERCENT:
        return f"the host took {steal:.1f} % of the CPUs during the run: schedule bounds not measurable"
    return None
