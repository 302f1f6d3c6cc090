"""Fault behaviour of the step objects that the process-level fault tests rely on (fast, pure).

A drive fault (e.g. the watchdog after the controller crashed) pauses the RC update and keeps the learned
control points; the drive operating again resumes the update from a period whose FIR window was measured
after the recovery. Before, a fault reverted the points to p* for good, so a restarted controller found
the RC state lost.
"""

from __future__ import annotations

import numpy as np

from protocols.frames import CycleFrame, Frame, HealthStatus, KnotFrame, Setpoint
from services.rc_trajectory.repetitive import RepetitiveUpdater
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer, default_via_points

VIA = default_via_points(20)
N_PER = 20  # T / Ts
PERIOD = 20 * N_PER


def streamer(**overrides: object) -> TrajectoryStreamer:
    values: dict[str, object] = {
        "via_points_m": VIA,
        "knot_span_s": N_PER * 5e-4,
        "ts_s": 5e-4,
        "r": 4,
        "rc_start_cycle": 1,
        "on_divergence": "revert",
    } | overrides
    return TrajectoryStreamer(StreamerConfig(**values))  # type: ignore[arg-type]


class LaggingPlant:
    """y_k = 0.9 sp_{k-2}: a delay and a gain error the RC update must learn."""

    def __init__(self) -> None:
        self.setpoints: list[float] = [0.0, 0.0]

    def __call__(self, traj: TrajectoryStreamer, seq: int) -> list[Frame]:
        frames = traj.step(0.9 * self.setpoints[-2], seq)
        self.setpoints += [f.position_m for f in frames if isinstance(f, Setpoint)]
        return frames


def drive(traj: TrajectoryStreamer, plant: LaggingPlant, first: int, count: int) -> list[Frame]:
    frames: list[Frame] = []
    for seq in range(first, first + count):
        frames += plant(traj, seq)
    return frames


def updates(frames: list[Frame]) -> list[KnotFrame]:
    return [f for f in frames if isinstance(f, KnotFrame) and f.updated_index >= 0]


def test_a_drive_fault_keeps_the_learned_control_points_even_with_revert() -> None:
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    learned = traj.control_points
    p_star = RepetitiveUpdater(VIA, 3, 4, 1.0).ideal_control_points  # independent p*
    assert not np.allclose(learned, p_star)
    traj.report_fault("error code 0x0001 at seq 1200")
    frames = drive(traj, plant, 3 * PERIOD, 2 * PERIOD)
    assert np.array_equal(traj.control_points, learned)  # paused: neither updated nor reverted
    assert not updates(frames)
    cycles = [f for f in frames if isinstance(f, CycleFrame)]
    assert cycles and all(not c.stable and c.reason.startswith("drive fault") for c in cycles)
    assert traj.status is HealthStatus.UNSTABLE


def test_the_update_resumes_after_recovery_from_the_kept_points() -> None:
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    traj.report_fault("watchdog")
    drive(traj, plant, 3 * PERIOD, PERIOD + 5 * N_PER)  # recovery at via-point 5 of a period
    kept = traj.control_points
    measured = traj._updater.measurements  # the recovery instant, in via-points
    traj.report_recovered()
    assert traj.status is HealthStatus.RUNNING
    frames = drive(traj, plant, 4 * PERIOD + 5 * N_PER, 3 * PERIOD)
    resumed = updates(frames)
    assert resumed, "the update never resumed"
    first = resumed[0]
    # 15 via-points remain in that period (>= 2r + 1 = 9): it resumes with the next period.
    assert first.cycle == measured // 20 + 1
    assert first.control_point_before_m == kept[first.updated_index]  # continues, not from p*
    later = [c for c in frames if isinstance(c, CycleFrame) and c.cycle >= first.cycle]
    assert later and all(c.stable for c in later)


def test_a_late_recovery_skips_a_period_so_the_fir_window_is_clean() -> None:
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    traj.report_fault("watchdog")
    drive(traj, plant, 3 * PERIOD, 15 * N_PER)  # 5 via-points left in the period (< 2r + 1)
    measured = traj._updater.measurements
    traj.report_recovered()
    resumed = updates(drive(traj, plant, 3 * PERIOD + 15 * N_PER, 3 * PERIOD))
    assert resumed and resumed[0].cycle == measured // 20 + 2


def test_a_pause_survives_save_and_restore() -> None:
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    traj.report_fault("watchdog")
    drive(traj, plant, 3 * PERIOD, 10)
    state = traj.state_dict()
    restored = streamer()
    restored.load_state_dict(state)
    assert restored.status is HealthStatus.UNSTABLE and restored.unstable_reason == "drive fault: watchdog"
    kept = restored.control_points
    assert not updates(drive(restored, LaggingPlant(), 3 * PERIOD + 10, PERIOD))
    assert np.array_equal(restored.control_points, kept)
