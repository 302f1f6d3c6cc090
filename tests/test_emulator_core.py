"""The plant emulator step object: sample timing, zero-order hold, counters, watchdog, load drive."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from plant_emulator.config import AxisConfig, DriveConfig, EmulatorConfig, EncoderConfig
from plant_emulator.emulator import PlantEmulator
from protocols.frames import ControlWord, DriveCommand, DriveFeedback, DriveState, ErrorCode
from protocols.keys import Axis

OPERATE = int(ControlWord.operate())
ARM = OPERATE & ~int(ControlWord.SWITCH_ON)


def commands(seq: int, cw_a: int, current_a: int, cw_b: int = OPERATE, current_b: int = 0) -> dict:
    return {
        Axis.A: [DriveCommand(seq, cw_a, current_a, None)],
        Axis.B: [DriveCommand(seq, cw_b, current_b, None)],
    }


def respond(
    emu: PlantEmulator, sent: dict, t_ns: int, rejected: dict[Axis, int] | None = None
) -> dict[Axis, DriveFeedback]:
    """One step with ``sent`` latched, and the sample after it: the first that shows what was latched
    (a drive applies a command from the cycle it latched it in; module docstring of the emulator)."""
    emu.step(sent, t_ns, rejected)
    return emu.feedback(t_ns)


def enable_both(emu: PlantEmulator) -> dict[Axis, DriveFeedback]:
    """Sample 0, then ARM and OPERATE: both drives OPERATION_ENABLED from sample 3 on."""
    period = emu.config.period_ns
    emu.step({}, 0)
    emu.step(commands(0, ARM, 0, ARM), period)
    fb = respond(emu, commands(1, OPERATE, 0), 2 * period)
    assert all(f.state == DriveState.OPERATION_ENABLED for f in fb.values())
    return fb


def test_feedback_has_the_same_seq_for_both_drives_and_the_given_timestamp() -> None:
    emu = PlantEmulator(EmulatorConfig())
    for k in range(5):
        fb = emu.step({}, 1_000 + k * 500_000)
        assert fb[Axis.A].seq == fb[Axis.B].seq == k
        assert fb[Axis.A].timestamp_ns == fb[Axis.B].timestamp_ns == 1_000 + k * 500_000
        assert fb[Axis.A].position_counts == fb[Axis.B].position_counts == 0
    assert emu.sample == 5


def test_a_latched_command_acts_from_its_cycle_on_and_shows_in_the_next_feedback() -> None:
    """Feedback k is ready at its boundary: the commands latched with it act over [k·Ts, (k+1)·Ts)."""
    period = 500_000
    emu, reference = PlantEmulator(EmulatorConfig()), PlantEmulator(EmulatorConfig())
    for e in (emu, reference):
        enable_both(e)
    ready = emu.feedback(3 * period)
    assert emu.feedback(3 * period) == ready, "feedback() computes nothing: asking twice gives the same"
    returned = emu.step(commands(2, OPERATE, 2000), 3 * period)
    quiet = reference.step(commands(2, OPERATE, 0), 3 * period)
    assert returned == ready == quiet, "sample 3 does not depend on the commands latched at its boundary"
    assert returned[Axis.A].seq == 3 and emu.sample == 4
    moved, held = emu.feedback(4 * period), reference.feedback(4 * period)
    assert moved[Axis.A].demand_current_ma == 2000 and held[Axis.A].demand_current_ma == 0
    assert moved[Axis.A].current_ma > 0 == held[Axis.A].current_ma
    # Over the period it acted on: a current loop's first-order response to the 2 A step.
    omega = 2 * np.pi * emu.config.drive_a.current_loop_bandwidth_hz
    assert moved[Axis.A].current_ma == round(2000 * (1 - np.exp(-omega * emu.config.period_s)))


def test_no_current_flows_unless_operation_is_enabled() -> None:
    emu = PlantEmulator(EmulatorConfig())
    emu.step({}, 0)
    for k in range(1, 50):
        fb = emu.step(commands(k - 1, OPERATE, 5000, OPERATE, 5000), k * 500_000)  # switch-on lock holds
        assert fb[Axis.A].current_ma == fb[Axis.B].current_ma == 0
        assert fb[Axis.A].demand_current_ma == 0
    assert emu.axis_state.position_m == 0.0


def test_commanded_current_moves_the_axis_through_the_encoder() -> None:
    emu = PlantEmulator(EmulatorConfig())
    enable_both(emu)
    for k in range(3, 200):
        fb = respond(emu, commands(k - 1, OPERATE, 1000), k * 500_000)
    assert fb[Axis.A].current_ma == 1000 and fb[Axis.A].demand_current_ma == 1000
    assert fb[Axis.A].position_counts > 100
    assert fb[Axis.A].position_counts == round(emu.axis_state.position_m * 1e6)


def test_zero_order_hold_missed_late_and_future_commands_are_counted() -> None:
    emu = PlantEmulator(EmulatorConfig())
    enable_both(emu)
    respond(emu, commands(2, OPERATE, 2000), 3)
    fb = respond(emu, {}, 4)  # missed: the held 2000 mA stays
    assert fb[Axis.A].demand_current_ma == 2000
    c = emu.counters
    assert c["missed_a"] == 1 and c["missed_b"] == 1 and c["late_a"] == 0
    # The command answering feedback 3 arrives a sample late: late, yet the newest the controller said.
    fb = respond(emu, {Axis.A: [DriveCommand(3, OPERATE, 3000, None)], Axis.B: []}, 5)
    assert fb[Axis.A].demand_current_ma == 3000
    # On time for feedback 5, with the late answer to feedback 4 behind it.
    late = DriveCommand(4, OPERATE, 2500, None)
    on_time = DriveCommand(5, OPERATE, 1500, None)
    fb = respond(emu, {Axis.A: [on_time, late], Axis.B: [DriveCommand(9, OPERATE, 0, None)]}, 6)
    assert fb[Axis.A].demand_current_ma == 1500, "the newest valid command wins"
    c = emu.counters
    assert c["late_a"] == 2 and c["late_b"] == 0
    fb = respond(emu, {Axis.A: [on_time, DriveCommand(6, OPERATE, 1200, None)], Axis.B: []}, 7)
    assert fb[Axis.A].demand_current_ma == 1200
    c = emu.counters
    assert c["stale_a"] == 1 and c["late_a"] == 2, "a repeated, already applied command is only stale"
    assert c["missed_a"] == 2 and c["missed_b"] == 4
    assert c["rejected_b"] == 1, "a command for a feedback never sent is rejected"
    assert c["samples"] == 8


def test_decode_failures_reported_by_the_node_count_as_rejected_and_missing() -> None:
    emu = PlantEmulator(EmulatorConfig(drive_a=DriveConfig(watchdog_samples=2)))
    enable_both(emu)
    respond(emu, commands(2, OPERATE, 500), 3)
    respond(emu, {Axis.B: commands(3, OPERATE, 0)[Axis.B]}, 4, rejected={Axis.A: 1})
    fb = respond(emu, {Axis.B: commands(4, OPERATE, 0)[Axis.B]}, 5, rejected={Axis.A: 1})
    assert fb[Axis.A].error_code == ErrorCode.COMMAND_WATCHDOG
    assert fb[Axis.B].state == DriveState.OPERATION_ENABLED
    assert emu.counters["rejected_a"] == 2 and emu.counters["missed_a"] == 2


def test_watchdog_on_a_silent_controller_cuts_the_current() -> None:
    config = EmulatorConfig(drive_a=DriveConfig(watchdog_samples=10))
    emu = PlantEmulator(config)
    enable_both(emu)
    period = config.period_ns
    k = 3
    for k in range(3, 20):
        fb = respond(emu, commands(k - 1, OPERATE, 1000), k * period)
    # The controller of drive A falls silent; the load drive B keeps answering.
    silent_from = k + 1
    for k in range(silent_from, silent_from + 30):
        fb = respond(emu, {Axis.B: commands(k - 1, OPERATE, 0)[Axis.B]}, k * period)
        samples_silent = k - silent_from + 1
        if samples_silent < 10:
            assert fb[Axis.A].state == DriveState.OPERATION_ENABLED
            assert fb[Axis.A].demand_current_ma == 1000
        else:
            assert fb[Axis.A].state == DriveState.ERROR
            assert fb[Axis.A].error_code == ErrorCode.COMMAND_WATCHDOG
            assert fb[Axis.A].demand_current_ma == 0
        if samples_silent > 10:
            assert fb[Axis.A].current_ma == 0
    assert fb[Axis.B].state == DriveState.OPERATION_ENABLED
    assert emu.counters["faults_a"] == 1 and emu.counters["faults_b"] == 0


def test_fault_and_acknowledge_through_the_emulator() -> None:
    config = EmulatorConfig(drive_a=DriveConfig(watchdog_samples=1))
    emu = PlantEmulator(config)
    enable_both(emu)
    respond(emu, {Axis.B: commands(2, OPERATE, 0)[Axis.B]}, 3)
    fb = respond(emu, commands(3, OPERATE, 0), 4)
    assert fb[Axis.A].error_code == ErrorCode.COMMAND_WATCHDOG
    fb = respond(emu, commands(4, OPERATE | int(ControlWord.ERROR_ACKNOWLEDGE), 0), 5)
    assert fb[Axis.A].state == DriveState.SWITCH_ON_DISABLED and fb[Axis.A].error_code == ErrorCode.NONE
    respond(emu, commands(5, ARM, 0), 6)
    fb = respond(emu, commands(6, OPERATE, 300), 7)
    assert fb[Axis.A].state == DriveState.OPERATION_ENABLED and fb[Axis.A].demand_current_ma == 300


def test_position_out_of_stroke_fault_through_the_emulator() -> None:
    config = EmulatorConfig(drive_a=DriveConfig(position_limit_max_m=0.002))
    emu = PlantEmulator(config)
    enable_both(emu)
    for k in range(3, 400):
        fb = respond(emu, commands(k - 1, OPERATE, 2000), k)
        if fb[Axis.A].state == DriveState.ERROR:
            break
    assert fb[Axis.A].error_code == ErrorCode.POSITION_OUT_OF_STROKE
    assert fb[Axis.A].position_counts > 2000
    assert fb[Axis.B].state == DriveState.OPERATION_ENABLED, "drive B has the default, wider range"


def run_spring_damper(
    config: EmulatorConfig, current_a: int, k_n_m: float, c_n_s_m: float, n: int
) -> np.ndarray:
    """Drive A: constant current; drive B: the paper's load F = -k q - c q' from the encoder (§4)."""
    emu = PlantEmulator(config)
    enable_both(emu)
    k_b = config.motor_b.force_constant_n_per_a
    ts = config.period_s
    positions = np.zeros(n)
    previous_m = 0.0
    fb_b = None
    for k in range(3, n):
        if fb_b is None:
            load_ma = 0
        else:
            q_m = fb_b.position_counts * config.encoder.metres_per_count
            v_m_s = (q_m - previous_m) / ts
            previous_m = q_m
            load_ma = round((-k_n_m * q_m - c_n_s_m * v_m_s) / k_b * 1000)
        fb = respond(emu, commands(k - 1, OPERATE, current_a, OPERATE, load_ma), k * config.period_ns)
        fb_b = fb[Axis.B]
        positions[k] = fb_b.position_counts * config.encoder.metres_per_count
    return positions


def test_spring_damper_step_response_with_the_load_drive_matches_the_closed_form() -> None:
    config = EmulatorConfig(axis=AxisConfig(coulomb_friction_n=0.0))
    k_n_m, c_n_s_m = 500.0, 100.0  # the paper's k and c (§4)
    current_a = 1500
    force_n = current_a * 1e-3 * config.motor_a.force_constant_n_per_a
    n = 2400
    positions = run_spring_damper(config, current_a, k_n_m, c_n_s_m, n)
    # m q'' + (b + c) q' + k q = F from rest at the step instant (sample 2, when drive A is enabled).
    m = config.axis.moving_mass_kg
    damping = config.axis.viscous_friction_n_s_per_m + c_n_s_m
    r1, r2 = np.roots([m, damping, k_n_m])
    assert np.isreal(r1) and np.isreal(r2), "overdamped with the paper's values"
    t = (np.arange(n) - 2) * config.period_s
    q_ss = force_n / k_n_m
    expected = q_ss * (1 - (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1))
    expected[t < 0] = 0.0
    error = positions[3:] - expected[3:]
    # Sampled load: one sample of delay and a finite-difference velocity; 0.5 % of the step (0.2 % seen).
    assert np.max(np.abs(error)) < 0.005 * q_ss
    assert positions[-1] == pytest.approx(expected[-1], abs=3e-6)


def test_two_emulators_with_the_same_config_give_identical_feedback_streams() -> None:
    config = EmulatorConfig(encoder=EncoderConfig(noise_std_counts=1.5, noise_seed=3))
    streams = []
    for _ in range(2):
        emu = PlantEmulator(config)
        rng = np.random.default_rng(11)
        frames = [emu.step({}, 0)]
        for k in range(1, 600):
            cw = ARM if k < 3 else OPERATE
            current = int(rng.integers(-3000, 3000))
            sent = commands(k - 1, cw, current, cw, -current // 2) if rng.random() > 0.05 else {}
            frames.append(emu.step(sent, k * config.period_ns))
        streams.append([(f[Axis.A].encode(), f[Axis.B].encode()) for f in frames])
    assert streams[0] == streams[1]
    positions_a = [DriveFeedback.decode(a).position_counts for a, _ in streams[0]]
    positions_b = [DriveFeedback.decode(b).position_counts for _, b in streams[0]]
    assert positions_a != positions_b, "each stator's encoder has its own noise"


def test_other_sample_periods_scale_the_physics() -> None:
    # Same commanded force, same elapsed time: the same free-mass displacement at Ts = 250, 500, 1000 us.
    axis = AxisConfig(coulomb_friction_n=0.0, viscous_friction_n_s_per_m=0.0, stroke_min_m=-1, stroke_max_m=1)
    finals = []
    for period_ns in (250_000, 500_000, 1_000_000):
        drive = DriveConfig(position_limit_min_m=-0.9, position_limit_max_m=0.9)
        config = EmulatorConfig(period_ns=period_ns, axis=axis, drive_a=drive, drive_b=drive)
        emu = PlantEmulator(config)
        enable_both(emu)
        steps = round(0.2 / config.period_s)
        for k in range(3, 3 + steps):
            emu.step(commands(k - 1, OPERATE, 1000), k * period_ns)
        finals.append(emu.axis_state.position_m)
    expected = 17.0 / axis.moving_mass_kg * 0.2**2 / 2
    assert finals == pytest.approx([expected] * 3, rel=0.01)


def test_core_modules_do_not_import_zenoh() -> None:
    code = (
        "import sys\n"
        "import plant_emulator.config, plant_emulator.physics\n"
        "import plant_emulator.drive, plant_emulator.emulator\n"
        "assert 'zenoh' not in sys.modules, 'zenoh imported by a core module'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_step_input_is_rejected_naming_the_parameter() -> None:
    emu = PlantEmulator(EmulatorConfig())
    with pytest.raises(ValueError, match="t_ns"):
        emu.step({}, -1)
    with pytest.raises(ValueError, match="rejected"):
        emu.step({}, 0, rejected={Axis.A: -1})
    assert dataclasses.is_dataclass(emu.config)
