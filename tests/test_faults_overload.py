"""Faults (issue 8): overload. A CPU hog on both cores while the loop runs in real time.

Mode: real time (late commands only exist there). The issue asks for a 10 s hog; CI runs a bounded
``HOG_S`` = 4 s one (set ``RC_HIL_HOG_S=10`` for the full figure). On this shared 2-core box the
real-time loop is already late before the hog, so the test asserts what must hold regardless: the hog
makes late / missed commands and emulator overruns grow, no process crashes, the loop still runs after
it, and whenever a drive faulted it did so safely (latched error code, zero current, the axis inside its
stroke, and past the drive's position limits only with the drive faulted).
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest

from plant_emulator.config import AxisConfig, DriveConfig
from protocols.frames import DriveState, ErrorCode
from protocols.keys import Axis, KeyKind
from services.launcher.run_config import TimingMode
from tests.faults_harness import LOOP_SERVICES, RunHarness

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(170)]

HOG_S = float(os.environ.get("RC_HIL_HOG_S", "4"))
WAIT_S = 60.0
DRIVE = DriveConfig()
LIMITS_COUNTS = (round(DRIVE.position_limit_min_m * 1e6), round(DRIVE.position_limit_max_m * 1e6))
STROKE_COUNTS = (round(AxisConfig().stroke_min_m * 1e6), round(AxisConfig().stroke_max_m * 1e6))
HOG = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"
LATE = ("late_a", "late_b", "missed_a", "missed_b")


def test_a_cpu_hog_on_both_cores_shows_as_late_commands_and_nothing_crashes(tmp_path: Path) -> None:
    with RunHarness(tmp_path / "run", mode=TimingMode.REALTIME) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer)
        observer.wait_feedback(lambda r: r.seq > 2000, WAIT_S, "a running loop")
        before = observer.wait_health("emulator", lambda h: True, WAIT_S, "health before the hog")
        hogs = [
            subprocess.Popen([sys.executable, "-c", HOG.format(seconds=HOG_S)])
            for _ in range(os.cpu_count() or 2)
        ]
        try:
            for hog in hogs:
                hog.wait(timeout=HOG_S + 30)
        finally:
            for hog in hogs:
                hog.kill()
                hog.wait()
        during = observer.wait_health(
            "emulator", lambda h: h.timestamp_ns > before.timestamp_ns, WAIT_S, "health after the hog"
        )
        late_before = sum(before.counters[name] for name in LATE)
        late_after = sum(during.counters[name] for name in LATE)
        assert late_after > late_before  # the overload is visible in the drive's counters
        assert during.counters["overruns"] > before.counters["overruns"]
        # Nothing crashed and the loop still runs after the hog.
        after = observer.wait_feedback(lambda r: r.seq > during.counters["samples"] + 1000, WAIT_S, "samples")
        run.assert_running(["emulator", *LOOP_SERVICES])
        controller = observer.wait_health("controller", lambda h: True, WAIT_S, "controller health")
        assert controller.counters["frames_out"] > 0
        for axis in (Axis.A, Axis.B):
            rows = observer.snapshot(lambda o, axis=axis: list(o.feedback[axis]))
            # Inside the mechanical stroke always. Past the drive's position limits only with the drive
            # faulted by the end of that sample: a drive holding its last current while commands are
            # missing (until the watchdog trips) can carry the mass past a limit before it latches.
            assert all(STROKE_COUNTS[0] <= r.position_counts <= STROKE_COUNTS[1] for r in rows), axis
            for i, row in enumerate(rows):
                if not LIMITS_COUNTS[0] <= row.position_counts <= LIMITS_COUNTS[1]:
                    assert any(r.state == DriveState.ERROR for r in rows[i : i + 2]), (axis, row)
            # Faulted safely: a latched, known error code and no current while it lasts (from the sample
            # after the one that latched it: an out-of-stroke fault is detected at the end of a sample).
            faulted = [r for prev, r in itertools.pairwise(rows) if r.state == prev.state == DriveState.ERROR]
            assert all(r.current_ma == 0 and r.demand_current_ma == 0 for r in faulted), axis
            assert all(r.error_code in set(ErrorCode) - {ErrorCode.NONE} for r in faulted), axis
        assert after.seq > 0
