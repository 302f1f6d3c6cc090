"""Fault behaviour of the services that the process-level fault and fuzz tests rely on (fast, in process).

A drive fault (e.g. the watchdog after the controller crashed) pauses the RC update and keeps the learned
control points; the drive operating again resumes the update from a period whose FIR window was measured
after the recovery. Before, a fault reverted the points to p* for good, so a restarted controller found
the RC state lost.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from plant_emulator.loop import DriveLoop as EmulatorLoop
from plant_emulator.node import EmulatorNodeConfig, TimingMode
from protocols.bus import InprocBus, InprocNetwork, StreamClass
from protocols.frames import (
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    Frame,
    HealthStatus,
    KnotFrame,
    Setpoint,
)
from protocols.keys import Axis
from protocols.node import NodeOptions, StopFlag, run_node
from services.controller.core import PositionController, SetpointSelector, SetpointStatus
from services.controller.node import ControllerNodeConfig
from services.controller.node import run as run_controller
from services.rc_trajectory.fault_gate import DriveFaultGate, GateChange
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


# -- controller: replayed set-points and a controller that fell behind (found by the fault and fuzz runs) --


def setpoint(sample: int) -> Setpoint:
    return Setpoint(sample=sample, position_m=0.05, velocity_m_s=0.0, cycle=0, rc_active=False)


def stand_still(
    traj: TrajectoryStreamer, first: int, count: int, gate: DriveFaultGate | None = None
) -> list[Frame]:
    """A quick-stopped drive: it holds its position and reports QUICK_STOP; set-points are not followed."""
    held_at = 0.05
    frames: list[Frame] = []
    for seq in range(first, first + count):
        if gate is not None:
            gate.observe(DriveState.QUICK_STOP, 0, seq)
        frames += traj.step(held_at, seq)
    return frames


def operating(gate: DriveFaultGate, seq: int) -> GateChange | None:
    return gate.observe(DriveState.OPERATION_ENABLED, 0, seq)


def first_clean_cycle(measured: int) -> int:
    """The period the update resumes in after a release ``measured`` via-points in: the next one if at
    least 2r + 1 = 9 via-points of the current period remain for the FIR window, else the one after."""
    return measured // 20 + (1 if 20 - measured % 20 >= 9 else 2)


def test_learning_through_a_quick_stop_winds_the_control_points_up() -> None:
    """Why a quick stop holds the update: the errors of an axis that stands still do not shrink, so each
    period adds them to the control points again, far outside the stroke (0..0.1 m) within a few."""
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    learned = traj.control_points
    stand_still(traj, 3 * PERIOD, 5 * PERIOD)
    assert np.max(np.abs(traj.control_points - learned)) > 0.1


def test_a_quick_stop_holds_the_update_and_the_run_stays_stable() -> None:
    traj, plant = streamer(), LaggingPlant()
    gate = DriveFaultGate(traj)
    assert operating(gate, 0) is None  # the first operating sample: nothing to tell
    drive(traj, plant, 0, 3 * PERIOD)
    learned = traj.control_points
    assert gate.observe(DriveState.QUICK_STOP, 0, 3 * PERIOD) is GateChange.HELD
    assert traj.held_reason == f"drive QUICK_STOP at seq {3 * PERIOD}"
    frames = stand_still(traj, 3 * PERIOD, 5 * PERIOD, gate)
    assert not updates(frames) and np.array_equal(traj.control_points, learned)
    cycles = [f for f in frames if isinstance(f, CycleFrame)]
    assert len(cycles) == 5 and all(c.stable and not c.rc_active for c in cycles[1:])
    assert traj.status is HealthStatus.RUNNING and (gate.faults, gate.holds) == (0, 1)

    measured = traj._updater.measurements
    assert operating(gate, 8 * PERIOD) is GateChange.RELEASED and traj.held_reason == ""
    resumed = updates(drive(traj, plant, 8 * PERIOD, 3 * PERIOD))
    assert resumed and resumed[0].cycle == first_clean_cycle(measured)
    assert resumed[0].control_point_before_m == learned[resumed[0].updated_index]  # from the kept points


def test_a_fault_during_a_hold_is_a_fault_and_its_recovery_resumes() -> None:
    traj, plant = streamer(), LaggingPlant()
    gate = DriveFaultGate(traj)
    operating(gate, 0)
    drive(traj, plant, 0, 3 * PERIOD)
    assert gate.observe(DriveState.QUICK_STOP, 0, 3 * PERIOD) is GateChange.HELD
    assert gate.observe(DriveState.ERROR, 0x0001, 3 * PERIOD + 5) is GateChange.FAULT
    assert traj.status is HealthStatus.UNSTABLE and traj.held_reason == ""
    assert gate.observe(DriveState.SWITCH_ON_DISABLED, 0, 3 * PERIOD + 9) is None  # acknowledging
    assert operating(gate, 3 * PERIOD + 10) is GateChange.RECOVERED
    assert traj.status is HealthStatus.RUNNING and (gate.faults, gate.holds) == (1, 1)
    assert updates(drive(traj, plant, 3 * PERIOD, 3 * PERIOD))


def test_rc_switched_on_during_a_hold_starts_after_the_release() -> None:
    traj, plant = streamer(rc_start_cycle=None), LaggingPlant()
    gate = DriveFaultGate(traj)
    operating(gate, 0)
    drive(traj, plant, 0, 2 * PERIOD)
    gate.observe(DriveState.QUICK_STOP, 0, 2 * PERIOD)
    on_at = traj.schedule("rc", True)
    assert not updates(stand_still(traj, 2 * PERIOD, 3 * PERIOD, gate))  # its cycle came during the hold
    assert on_at < 5
    measured = traj._updater.measurements
    operating(gate, 5 * PERIOD)
    first = next(u.cycle for u in updates(drive(traj, plant, 5 * PERIOD, 2 * PERIOD)))
    assert first == first_clean_cycle(measured)


def test_a_hold_survives_save_and_restore() -> None:
    traj, plant = streamer(), LaggingPlant()
    drive(traj, plant, 0, 3 * PERIOD)
    traj.report_hold("drive QUICK_STOP at seq 1200")
    state = traj.state_dict()
    restored = streamer()
    restored.load_state_dict(state)
    assert restored.held_reason == "drive QUICK_STOP at seq 1200" and restored.status is HealthStatus.RUNNING
    assert not updates(stand_still(restored, 3 * PERIOD, 2 * PERIOD))
    restored.report_released()
    assert updates(drive(restored, LaggingPlant(), 5 * PERIOD, 3 * PERIOD))


def test_a_restarted_node_resumes_a_saved_pause_or_hold_once_the_drive_operates() -> None:
    """The trajectory restarted from its state file: its new gate finds the streamer paused or held."""
    for stop, change in (("report_fault", GateChange.RECOVERED), ("report_hold", GateChange.RELEASED)):
        traj, plant = streamer(), LaggingPlant()
        drive(traj, plant, 0, 3 * PERIOD)
        getattr(traj, stop)("drive gone at seq 1200")
        state = traj.state_dict()
        restored = streamer()
        restored.load_state_dict(state)
        gate = DriveFaultGate(restored)
        assert operating(gate, 3 * PERIOD) is change, stop
        assert restored.status is HealthStatus.RUNNING and not restored.held_reason
        assert updates(drive(restored, LaggingPlant(), 3 * PERIOD, 3 * PERIOD)), stop


def test_a_replayed_set_point_is_counted_and_evicts_no_live_one() -> None:
    selector = SetpointSelector(timeout_samples=200, depth=16)
    selector.offer(setpoint(200))
    for _ in range(20):  # a replay flood: older than the newest by more than the window
        selector.offer(setpoint(50))
    assert selector.out_of_order == 20
    assert selector.has(200)  # the live set-point is still there to pair with feedback 200
    assert selector.select(200).status is SetpointStatus.EXACT


def test_a_replayed_set_point_is_no_sign_of_life_of_a_dead_trajectory() -> None:
    selector = SetpointSelector(timeout_samples=3, depth=16)
    selector.offer(setpoint(100))
    assert [selector.select(k).status for k in range(100, 104)] == [
        SetpointStatus.EXACT,
        *[SetpointStatus.STALE] * 3,
    ]
    selector.offer(setpoint(10))  # replayed by someone else, the stream itself is silent
    assert selector.select(104).status is SetpointStatus.MISSING


def test_a_replay_still_ahead_of_the_served_sample_is_counted_as_repeated_and_changes_nothing() -> None:
    # Set-points go out ~300 samples ahead: a replay 0.5 s old can still lie ahead of the served sample,
    # where the served-sample rule cannot see it. Issue 8: counted, not applied, no sign of life.
    selector = SetpointSelector(timeout_samples=3, depth=1024)
    live = Setpoint(sample=300, position_m=0.05, velocity_m_s=0.0, cycle=0, rc_active=False)
    for sample in range(100, 301):
        selector.offer(live if sample == 300 else setpoint(sample))
    assert selector.select(100).status is SetpointStatus.EXACT
    replay = Setpoint(sample=300, position_m=0.07, velocity_m_s=0.0, cycle=0, rc_active=False)
    selector.offer(replay)  # held, not served yet
    selector.offer(setpoint(100))  # served just now: within the late window
    assert (selector.repeated, selector.out_of_order) == (2, 0)
    choices = [selector.select(k) for k in range(101, 301)]
    assert [choice.status for choice in choices] == [SetpointStatus.EXACT] * 200
    assert choices[-1].setpoint == live  # the first one stands


def test_repeats_of_a_dead_trajectory_are_no_sign_of_life_but_a_late_first_arrival_is() -> None:
    selector = SetpointSelector(timeout_samples=3, depth=1024)
    for sample in range(100, 104):
        selector.offer(setpoint(sample))
    assert [selector.select(k).status for k in range(100, 107)] == [
        *[SetpointStatus.EXACT] * 4,
        *[SetpointStatus.STALE] * 3,
    ]
    for sample in range(100, 104):  # replayed within the late window: repeats
        selector.offer(setpoint(sample))
    assert selector.repeated == 4 and selector.select(107).status is SetpointStatus.MISSING
    late = SetpointSelector(timeout_samples=3, depth=1024)
    late.offer(setpoint(100))
    for k in range(100, 104):
        late.select(k)
    late.offer(setpoint(103))  # first arrival of 103, late: the stream lives (real time, no lookahead)
    assert late.repeated == 0 and late.select(104).status is SetpointStatus.STALE


def test_the_controller_knows_when_the_set_point_stream_has_passed_a_sample() -> None:
    controller = PositionController()
    assert not controller.setpoint_passed(5)
    controller.offer_setpoint(setpoint(10))
    assert controller.setpoint_passed(9) and not controller.setpoint_passed(10)


def test_a_lockstep_controller_behind_the_set_points_answers_old_feedback_without_waiting() -> None:
    network = InprocNetwork()
    stop = StopFlag()
    config = ControllerNodeConfig(node=NodeOptions(), lockstep=True, lockstep_timeout_s=5.0)
    thread = threading.Thread(
        target=run_controller,
        args=(config,),
        kwargs={"bus": InprocBus("bench", network), "stop": stop, "install_signals": False},
        daemon=True,
    )
    thread.start()
    peer = InprocBus("bench", network)
    keys = peer.keys
    setpoints = peer.publisher(keys.setpoint(Axis.A), StreamClass.CONTROL)
    feedback = peer.publisher(keys.feedback(Axis.A), StreamClass.CONTROL)
    commands = peer.inbox([keys.command(Axis.A)])
    try:
        deadline = time.monotonic() + 10.0
        while not (feedback.wait_matched(0.0) and setpoints.wait_matched(0.0)):  # the node subscribes
            assert time.monotonic() < deadline, "the controller never subscribed"
            time.sleep(0.01)
        setpoints.put(setpoint(500).encode())  # the trajectory is at sample 500 ...
        started = time.monotonic()
        for seq in (100, 101, 102):  # ... and the controller still has old feedback to answer
            feedback.put(
                DriveFeedback(
                    seq, seq * 500_000, 0, int(DriveState.OPERATION_ENABLED), 0, 0, 0, 0, 0
                ).encode()
            )
        answered = []
        while len(answered) < 3:
            message = commands.recv(10.0)
            assert message is not None, "no command"
            answered.append(DriveCommand.decode(message.payload).seq)
        # Waiting for Setpoint(100..102), which can never come, took 5 s per frame before.
        assert answered == [100, 101, 102] and time.monotonic() - started < 4.0
    finally:
        stop.set("test")
        thread.join(10.0)
        peer.close()
    assert not thread.is_alive()


# -- emulator: a replayed command is no latency sample (the fuzz benchmark's p99 read seconds) ------------


def test_only_the_first_command_of_a_sample_counts_for_the_latency() -> None:
    config = EmulatorNodeConfig(mode=TimingMode.LOCKSTEP)
    with run_node("emulator", NodeOptions(), bus=InprocBus(), install_signals=False) as node:
        loop = EmulatorLoop(config, node)
        for k in range(3):
            loop.step_and_publish(k * config.emulator.period_ns)
        command = DriveCommand(seq=1, control_word=0, demand_current_ma=0).encode()
        key = node.keys.command(Axis.A)
        loop.take(command, key, time.monotonic_ns())
        assert loop.latency.count == 1
        loop.take(command, key, time.monotonic_ns() + 5_000_000_000)  # the same command replayed 5 s later
        assert loop.latency.count == 1 and loop.latency.max_ns < 5_000_000_000
        loop.close()
