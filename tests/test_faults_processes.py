"""Faults (issue 8): a service process is SIGKILLed mid-run; real router and services on loopback.

Mode: lockstep (the emulator waits at most ``lockstep_timeout_s`` = 20 ms for a missing command, then
runs on and counts a miss), so stalls of this shared box cannot fake a fault, while every figure the
scenario is about (watchdog samples, set-point timeout samples) is counted in samples exactly as in real
time. Knot span 0.05 s (N = 100) and RC from cycle 0 keep a period at 2000 samples (via-points over
0..0.04 m, ``faults_harness.STROKE_M``; at this span the RC update diverges after ~13 periods, as the
paper's T = 0.05 case does, far beyond these tests).
"""

from __future__ import annotations

import itertools
import json
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from plant_emulator.config import DriveConfig
from protocols.frames import DriveState, ErrorCode, KnotFrame, WarnWord
from protocols.keys import Axis, KeyKind
from services.rc_trajectory.repetitive import RepetitiveUpdater
from tests.faults_harness import LOOP_SERVICES, VIA_POINTS_M, FeedbackRow, Observer, RunHarness
from tests.helpers import rrd_rows

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess, pytest.mark.timeout(170)]

WAIT_S = 60.0
DRIVE = DriveConfig()  # the bench defaults the run uses: watchdog 20 samples, permitted range
LIMITS_COUNTS = (round(DRIVE.position_limit_min_m * 1e6), round(DRIVE.position_limit_max_m * 1e6))


def operating_after(observer: Observer, seq: int, what: str) -> FeedbackRow:
    return observer.wait_feedback(
        lambda r: r.seq > seq and r.state == DriveState.OPERATION_ENABLED, WAIT_S, what
    )


def learned_points(knots: list[KnotFrame]) -> dict[int, float]:
    """Latest control point value per index from the knot frames that updated one."""
    points: dict[int, float] = {}
    for knot in knots:
        if knot.updated_index >= 0:
            points[knot.updated_index] = knot.control_point_after_m
    return points


def assert_points_continue(knots: list[KnotFrame]) -> None:
    """Every update starts from the value the previous update of that index left (nothing reset)."""
    last: dict[int, float] = {}
    for knot in knots:
        if knot.updated_index < 0:
            continue
        if knot.updated_index in last:
            assert knot.control_point_before_m == last[knot.updated_index], knot
        last[knot.updated_index] = knot.control_point_after_m


def test_controller_dies_the_watchdog_stops_the_drive_and_a_restarted_controller_resumes(
    tmp_path: Path,
) -> None:
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.COMMAND, KeyKind.KNOT, KeyKind.HEALTH))
        run.start_loop(observer)
        # Learn for a period and a half (RC is on from cycle 0), then kill the controller mid-period.
        operating = operating_after(observer, 3 * run.samples_per_cycle // 2, "RC learning")
        learned_before = observer.snapshot(lambda o: learned_points(o.knots))
        assert len(learned_before) >= 10
        run.kill("controller")

        fault = observer.wait_feedback(lambda r: r.state == DriveState.ERROR, WAIT_S, "watchdog fault")
        rows = observer.snapshot(lambda o: [r for r in o.feedback[Axis.A] if r.seq > operating.seq])
        first_missing = next(r for r in rows if r.warn_word & WarnWord.COMMAND_WATCHDOG)
        assert fault.error_code == ErrorCode.COMMAND_WATCHDOG
        # Faulted on the 20th sample without a command (20 x 0.5 ms = 10 ms of sample time).
        assert fault.seq - first_missing.seq + 1 == DRIVE.watchdog_samples
        assert fault.current_ma == 0 and fault.demand_current_ma == 0

        run.start("controller", ["--acknowledge-fault"])
        back = operating_after(observer, fault.seq, "operation after the acknowledge")
        safe = observer.snapshot(lambda o: [r for r in o.feedback[Axis.A] if fault.seq <= r.seq < back.seq])
        # Faulted until the restarted controller's acknowledge, then switched back on step by step:
        # no current in any of those samples, the axis inside the permitted range.
        faulted = list(itertools.takewhile(lambda r: r.state == DriveState.ERROR, safe))
        assert faulted  # latched until the acknowledge (how long depends on the restart)
        assert all(r.current_ma == 0 and r.demand_current_ma == 0 for r in safe)
        assert all(LIMITS_COUNTS[0] <= r.position_counts <= LIMITS_COUNTS[1] for r in safe)
        # The controller reports the recovery. Its health frame from the acknowledge itself (status
        # faulted, sent before the drive left ERROR) comes from another process at a lower priority than
        # the feedback: it may reach the observer after the feedback showing the drive in operation.
        observer.wait_health(
            "controller",
            lambda h: h.counters.get("fault_acknowledges_sent", 0) >= 1 and h.status == "running",
            WAIT_S,
            "running after the acknowledge",
        )

        # The loop continues: commands answer feedback again, and the RC update resumes from the kept
        # control points (the trajectory service was never touched) once a clean period has started.
        observer.wait_for(
            lambda: any(k.sample > back.seq and k.updated_index >= 0 for k in observer.knots),
            WAIT_S,
            "RC updates after the restart",
        )
        knots = observer.snapshot(lambda o: list(o.knots))
        assert_points_continue(knots)
        p_star = RepetitiveUpdater(VIA_POINTS_M, 3, 4, 1.0).ideal_control_points
        after_restart = [k for k in knots if k.sample > back.seq and k.updated_index >= 0]
        assert after_restart
        first = after_restart[0]
        assert first.control_point_before_m != pytest.approx(p_star[first.updated_index], abs=1e-9)
        commands = observer.snapshot(lambda o: [c[0] for c in o.commands[Axis.A] if c[0] > back.seq])
        assert len(commands) > 500
        run.assert_running(["emulator", "disturbance", "trajectory", "controller"])
        trajectory = observer.wait_health("trajectory", lambda h: True, WAIT_S, "any")
        assert trajectory.counters["drive_faults"] == 1 and trajectory.status == "running"


def test_trajectory_dies_the_controller_holds_then_quick_stops_and_the_restart_resumes_the_state(
    tmp_path: Path,
) -> None:
    state_file = tmp_path / "trajectory_state.json"
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.SETPOINT, KeyKind.KNOT, KeyKind.HEALTH))
        run.start_loop(
            observer,
            extra={
                "trajectory": ["--state-file", str(state_file)],
                "controller": ["--lockstep-timeout", "0.01"],
            },
        )
        # Two periods done: the state file holds control points learned over a whole period.
        operating_after(observer, 2 * run.samples_per_cycle + 300, "two periods")
        run.kill("trajectory")
        saved = json.loads(state_file.read_text())
        saved_points = np.array(saved["updater"]["control_points_m"])
        p_star = RepetitiveUpdater(VIA_POINTS_M, 3, 4, 1.0).ideal_control_points
        assert np.max(np.abs(saved_points - p_star)) > 1e-5  # RC has learned something
        last_setpoint = observer.snapshot(lambda o: o.setpoints[-1])

        # The controller holds the newest set-point, counts the stream missing, then quick-stops.
        stopped = observer.wait_feedback(
            lambda r: r.state == DriveState.QUICK_STOP, WAIT_S, "quick stop after the set-point timeout"
        )
        hold = observer.snapshot(
            lambda o: [r for r in o.feedback[Axis.A] if last_setpoint.sample < r.seq < stopped.seq]
        )
        assert len(hold) >= 150  # --setpoint-timeout-samples 200, minus samples in flight at the kill
        settled = hold[-20:]
        assert all(abs(r.position_counts * 1e-6 - last_setpoint.position_m) < 5e-3 for r in settled)
        health = observer.wait_health(
            "controller", lambda h: h.counters.get("trajectory_lost", 0) == 1, WAIT_S, "trajectory lost"
        )
        assert health.status == "faulted"
        assert health.counters["setpoints_missing"] > 0 and health.counters["late_inputs"] >= 150
        after_stop = observer.wait_feedback(lambda r: r.seq > stopped.seq + 20, WAIT_S, "stopped samples")
        assert after_stop.current_ma == 0

        # Restarted with the same state file, it resumes from the saved control points, not from p*.
        before_restart = observer.snapshot(lambda o: len(o.knots))
        run.start("trajectory", ["--state-file", str(state_file)])
        observer.wait_for(
            lambda: any(k.updated_index >= 0 for k in observer.knots[before_restart:]),
            WAIT_S,
            "RC updates of the restarted service",
        )
        # Its first update (catching up the samples it missed, or live) starts from the saved point.
        first = observer.snapshot(lambda o: next(k for k in o.knots[before_restart:] if k.updated_index >= 0))
        assert first.control_point_before_m == saved_points[first.updated_index]
        run.assert_running(["emulator", "disturbance", "controller", "trajectory"])


def test_disturbance_dies_and_restarts_the_loop_keeps_running_and_the_drop_is_recorded(
    tmp_path: Path,
) -> None:
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer, services=("monitor", "disturbance", "controller", "trajectory"))
        operating_after(observer, 1000, "running loop")
        run.kill("disturbance")
        fault_b = observer.wait_feedback(
            lambda r: r.state == DriveState.ERROR, WAIT_S, "drive B watchdog", axis=Axis.B
        )
        assert fault_b.error_code == ErrorCode.COMMAND_WATCHDOG
        # Drive A and its loop keep going while B is down.
        a_during = observer.wait_feedback(
            lambda r: r.seq > fault_b.seq + 30 and r.state == DriveState.OPERATION_ENABLED, WAIT_S, "A runs"
        )
        run.start("disturbance", ["--acknowledge-fault"])
        back_b = observer.wait_feedback(
            lambda r: r.seq > a_during.seq and r.state == DriveState.OPERATION_ENABLED,
            WAIT_S,
            "drive B back",
            axis=Axis.B,
        )
        end = observer.wait_feedback(lambda r: r.seq > back_b.seq + 500, WAIT_S, "more samples")
        assert end.state == DriveState.OPERATION_ENABLED
        run.assert_running(["emulator", "controller", "trajectory", "monitor", "disturbance"])
        run.stop(["emulator", "trajectory", "controller", "disturbance"])
        run.stop(["monitor"], timeout_s=30.0)
        summary = json.loads((run.out_dir / "summary.json").read_text())
        streams = summary["streams"]
        b_commands = streams["hil/bench/drive/B/command"]
        a_commands = streams["hil/bench/drive/A/command"]
        down = back_b.seq - fault_b.seq
        assert b_commands["gaps"] >= down  # every sample B was down is a gap on its command stream
        assert a_commands["gaps"] <= 5  # lockstep: A answered (nearly) every sample meanwhile
        assert summary["services"]["emulator"]["faults_b"] >= 1


def test_monitor_dies_its_recording_is_readable_and_a_restart_continues_the_same_recording(
    tmp_path: Path,
) -> None:
    with RunHarness(tmp_path / "run", lockstep_timeout_s=0.02) as run:
        run.start_router()
        observer = run.observer((KeyKind.FEEDBACK, KeyKind.HEALTH))
        run.start_loop(observer, services=("monitor", *LOOP_SERVICES))
        first = observer.wait_feedback(lambda r: True, WAIT_S, "a running loop")
        # Seconds of feedback, not only samples: a fast box passes sample 2,500 within the first second,
        # and the check below needs what the monitor took more than 1 s before the kill.
        observer.wait_feedback(
            lambda r: r.seq > 2500 and r.arrival_ns - first.arrival_ns > 2_500_000_000,
            WAIT_S,
            "2,500 samples over 2.5 s",
        )
        run.kill("monitor")
        killed_ns = time.monotonic_ns()
        first = run.out_dir / "recording.rrd"
        # Flushed at least every second: what the monitor received up to 1 s before the kill is on disk.
        flushed_seq = observer.snapshot(
            lambda o: max(r.seq for r in o.feedback[Axis.A] if r.arrival_ns < killed_ns - 1_000_000_000)
        )
        rows = rrd_rows(first)
        position = rows["axis_A/feedback/position_mm"]
        assert position >= flushed_seq, (position, flushed_seq, sorted(rows))
        first_ids = recording_ids(first)
        assert len(first_ids) == 1

        run.start("monitor")
        run.wait_alive(observer, ["monitor"])
        # Alive is not yet recording: the record streams reach it once its peers' links and routes to it
        # are up (under a loaded suite, hundreds of samples later). Count from when frames flow: more
        # than the few health frames a new monitor gets before that.
        observer.wait_health("monitor", lambda h: h.counters.get("frames_in", 0) > 100, WAIT_S, "recording")
        restarted_at = observer.latest_feedback()
        assert restarted_at is not None
        observer.wait_feedback(lambda r: r.seq > restarted_at.seq + 1000, WAIT_S, "samples after the restart")
        run.stop(["emulator", "trajectory", "controller", "disturbance"])
        run.stop(["monitor"], timeout_s=30.0)
        second = run.out_dir / "recording-2.rrd"
        assert recording_ids(second) == first_ids  # the same recording, continued in a second file
        assert rrd_rows(second)["axis_A/feedback/position_mm"] >= 1000
        summary = json.loads((run.out_dir / "summary.json").read_text())
        assert summary["recording_id"] == next(iter(first_ids))
        assert summary["recordings"] == ["recording.rrd", "recording-2.rrd"]


def recording_ids(path: Path) -> set[str]:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*footer.*")
        return {str(entry.recording_id) for entry in rr.chunk.RrdReader(path).recordings()}
