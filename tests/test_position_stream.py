"""Position-stream mode: the drive's own position loop is the plant's controller, RC only shapes its input.

The closed loop here wires the step objects by hand (docs/architecture.md, "Sample timing"): the RC
trajectory never sees the drive's law, the controller sends no current, and RC still drives the via-point
error down (the paper's "no access to the plant's control law").
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from plant_emulator.config import EmulatorConfig
from plant_emulator.emulator import PlantEmulator
from plant_emulator.linudp_face import PositionStreamDemand
from plant_emulator.node import EmulatorNodeConfig, demand_laws
from protocols import Axis, CycleFrame, DriveCommand, DriveFeedback, DriveState, Setpoint
from services.controller.core import ControllerConfig, PositionController
from services.controller.position_stream import ControlLaw, PositionStreamController, make_controller
from services.disturbance.core import DisturbanceConfig, DisturbanceService
from services.launcher.run_config import DriveControl, RunConfig
from services.launcher.up import service_arguments, write_run_config
from services.rc_trajectory.bspline import BSplineFilter
from services.rc_trajectory.streamer import StreamerConfig, TrajectoryStreamer
from services.rc_trajectory.viapoints import default_via_points
from tests.helpers import free_port, rc_hil
from tests.launcher_harness import up_argv


def feedback(seq: int, state: DriveState, counts: int) -> DriveFeedback:
    return DriveFeedback(seq, 0, 0, int(state), 0, 0, counts, 0, 0)


def test_position_stream_command_carries_the_setpoint_in_counts_and_no_current() -> None:
    config = ControllerConfig(metres_per_count=2e-6, catch_up_speed_m_s=math.inf)  # the mapping alone
    stream = PositionStreamController(config)
    cascade = PositionController(config)
    states = [DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON, DriveState.READY_TO_OPERATE]
    states += [DriveState.OPERATION_ENABLED] * 3
    setpoints_m = {4: 0.0123457, 5: -0.004}
    for seq, state in enumerate(states):
        if seq in setpoints_m:
            for core in (stream, cascade):
                core.offer_setpoint(Setpoint(seq, setpoints_m[seq], 0.0, 0, False))
        fb = feedback(seq, state, counts=100 + seq)
        command = stream.step(fb)
        reference = cascade.step(fb)
        # The drive's state machine is walked exactly as in current mode.
        assert command.control_word == reference.control_word, seq
        assert command.seq == seq and command.demand_current_ma == 0
        if seq < 3:  # not operating: the demand follows the measurement, so enabling never jumps
            assert command.demand_position_counts == 100 + seq
        elif seq == 3:  # operating, no set-point yet: hold where operation was enabled
            assert command.demand_position_counts == 103
        else:  # 0.0123457 m / 2 um = 6172.85 counts -> 6173; -0.004 m -> -2000
            assert command.demand_position_counts == {4: 6173, 5: -2000}[seq]
    assert stream.counters().keys() == cascade.counters().keys()


def test_position_stream_controller_quick_stops_when_the_trajectory_is_lost() -> None:
    stream = PositionStreamController(ControllerConfig(setpoint_timeout_samples=3))
    stream.offer_setpoint(Setpoint(0, 0.001, 0.0, 0, False))
    words = [stream.step(feedback(k, DriveState.OPERATION_ENABLED, 0)).control_word for k in range(8)]
    assert stream.trajectory_lost
    assert words[0] != words[-1]  # quick-stop bit dropped once the set-points stopped


def test_make_controller_and_emulator_laws_by_mode() -> None:
    assert type(make_controller(ControlLaw.POSITION_STREAM)) is PositionStreamController
    assert type(make_controller(ControlLaw.CASCADE)) is PositionController
    bench = EmulatorConfig()
    assert demand_laws(bench, DriveControl.CURRENT) == {}
    laws = demand_laws(bench, DriveControl.POSITION_STREAM)
    assert set(laws) == {Axis.A} and isinstance(laws[Axis.A], PositionStreamDemand)
    with pytest.raises(ValueError, match="command_mode"):
        EmulatorNodeConfig(command_mode="torque")


def closed_loop(
    cycles: int, knot_span_s: float, rc_start: int
) -> tuple[list[CycleFrame], list[DriveCommand]]:
    bench = EmulatorConfig()
    emulator = PlantEmulator(bench, demand_laws(bench, DriveControl.POSITION_STREAM))
    controller = PositionStreamController(ControllerConfig())
    disturbance = DisturbanceService(DisturbanceConfig())
    via = default_via_points(20)
    streamer = TrajectoryStreamer(
        StreamerConfig(
            via_points_m=via,
            knot_span_s=knot_span_s,
            ts_s=bench.period_s,
            rc_start_cycle=rc_start,
            initial_position_m=None,
        )
    )
    samples_per_knot = round(knot_span_s / bench.period_s)
    knot_delay = BSplineFilter(3, samples_per_knot).knot_delay
    samples = (cycles * 20 + knot_delay) * samples_per_knot
    commands: dict[Axis, tuple[DriveCommand, ...]] = {}
    cycle_frames: list[CycleFrame] = []
    sent: list[DriveCommand] = []
    for k in range(samples):
        fb = emulator.step(commands, k * bench.period_ns)
        for frame in streamer.step(fb[Axis.A].position_counts * bench.encoder.metres_per_count, k):
            if isinstance(frame, Setpoint):
                controller.offer_setpoint(frame)
            elif isinstance(frame, CycleFrame):
                cycle_frames.append(frame)
        command_a = controller.step(fb[Axis.A])
        sent.append(command_a)
        commands = {Axis.A: (command_a,), Axis.B: (disturbance.step(fb[Axis.B]),)}
    assert emulator.counters["faults_a"] == 0 and emulator.counters["rejected_a"] == 0
    return cycle_frames, sent


def test_rc_converges_through_the_drives_own_position_loop() -> None:
    cycles, rc_start = 6, 1
    frames, sent = closed_loop(cycles=cycles, knot_span_s=0.1, rc_start=rc_start)
    assert [f.cycle for f in frames] == list(range(cycles))
    # The controller never computed a current: the drive's own law closed the loop.
    assert all(c.demand_current_ma == 0 for c in sent)
    assert sum(c.demand_position_counts is not None for c in sent) == len(sent)
    errors = np.array([f.via_error_max_m for f in frames])
    assert not frames[0].rc_active and frames[-1].rc_active
    assert all(f.stable for f in frames)
    # The drive's PD leaves a static error against the spring (RC off): RC removes most of it.
    assert errors[0] > 1e-4, errors
    assert errors[-1] < 0.2 * errors[0], errors
    assert np.all(np.diff(errors[rc_start:]) < 0), errors


def test_launcher_passes_position_stream_to_controller_and_emulator(tmp_path: Path) -> None:
    config = RunConfig(
        out_dir=tmp_path, cycles=2, knot_span_s=0.1, drive_control=DriveControl.POSITION_STREAM
    )
    write_run_config(config)
    arguments = service_arguments(config)
    assert arguments["controller"][-2:] == ["--law", "position-stream"]
    assert arguments["emulator"][-2:] == ["--command-mode", "position-stream"]
    for name in ("controller", "emulator"):
        result = rc_hil(*arguments[name], "--check-config")
        assert result.returncode == 0, result.stderr
        effective = json.loads(result.stdout)
        assert effective.get("law", effective.get("command_mode")) == "position-stream"


@pytest.mark.slow
@pytest.mark.multiprocess
def test_up_lockstep_position_stream_over_zenoh_converges(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = up_argv(out, "bench", f"tcp/127.0.0.1:{free_port()}", cycles=3)
    result = rc_hil(*argv, "--drive-control", "position-stream", "--rc-start", "1", timeout_s=240)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["drive_control"] == "position-stream"
    errors = [c["via_error_max_m"] for c in summary["cycles"]]
    assert [c["index"] for c in summary["cycles"]] == [0, 1, 2], errors
    assert summary["stable"] is True, summary["stability_reason"]
    # In memory the same run gives 28.3 mm -> 1.36 mm; lockstep over Zenoh must agree closely.
    assert errors[0] > 0.01 and errors[2] < 0.2 * errors[0], errors
    assert summary["services"]["emulator"]["rejected_a"] == 0  # every command fit position-stream mode
    assert summary["services"]["emulator"]["faults_a"] == 0


def test_position_stream_demand_starts_at_the_axis_and_catches_up_with_the_stream() -> None:
    config = ControllerConfig()  # 1 um per count, 0.2 m/s: 100 counts a sample at Ts = 500 us
    stream = PositionStreamController(config)
    demands = []
    for seq in range(6):
        stream.offer_setpoint(Setpoint(seq, 0.01, 0.0, 0, False))
        demands.append(
            stream.step(feedback(seq, DriveState.OPERATION_ENABLED, counts=0)).demand_position_counts
        )
    step = round(config.catch_up_speed_m_s * config.period_s / config.metres_per_count)
    assert demands == [step * (k + 1) for k in range(6)]  # from the axis at 0 towards 10 mm, no jump
