"""LinMot-style drive state machine, faults and their acknowledgement (plant_emulator.drive)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator.config import DriveConfig
from plant_emulator.drive import LinMotDrive
from protocols.frames import ControlWord, DriveCommand, DriveState, ErrorCode, StatusWord, WarnWord
from protocols.units import EncoderScale

TS_S = 500e-6
SCALE = EncoderScale(1e-6)
OPERATE = ControlWord.operate()
ARM = OPERATE & ~ControlWord.SWITCH_ON  # everything but switch-on: clears the switch-on lock
ACK = ControlWord.ERROR_ACKNOWLEDGE


class Driver:
    """Feeds one drive sample by sample, as the emulator does (apply, then observe)."""

    def __init__(self, config: DriveConfig | None = None) -> None:
        self.drive = LinMotDrive(config or DriveConfig(), SCALE, TS_S)
        self.seq = 0
        self.position_counts = 0

    def send(self, control_word: int | None, current_ma: int = 0, position: int | None = None) -> int:
        command = None
        if control_word is not None:
            command = DriveCommand(self.seq, int(control_word), current_ma, position)
        output = self.drive.apply(command)
        self.seq += 1
        self.drive.observe(self.position_counts, output.demand_current_ma)
        return output.demand_current_ma if output.powered else 0

    def enable(self) -> None:
        self.send(ARM)
        self.send(OPERATE)
        assert self.drive.state == DriveState.OPERATION_ENABLED


def test_power_up_is_switch_on_disabled_with_no_current() -> None:
    d = Driver()
    assert d.drive.state == DriveState.SWITCH_ON_DISABLED
    assert d.drive.status_word & StatusWord.SWITCH_ON_LOCKED
    assert d.send(None, 1000) == 0


def test_switch_on_lock_needs_switch_on_low_first() -> None:
    d = Driver()
    for _ in range(5):
        assert d.send(OPERATE, 1000) == 0
        assert d.drive.state == DriveState.SWITCH_ON_DISABLED
    assert d.send(ARM, 1000) == 0
    assert d.drive.state == DriveState.READY_TO_SWITCH_ON
    assert d.send(OPERATE, 1000) == 1000
    assert d.drive.state == DriveState.OPERATION_ENABLED
    word = d.drive.status_word
    assert word & StatusWord.OPERATION_ENABLED and word & StatusWord.SWITCH_ON_ACTIVE
    assert not word & StatusWord.SWITCH_ON_LOCKED and not word & StatusWord.ERROR


def test_switch_on_without_enable_operation_gives_no_current() -> None:
    d = Driver()
    d.send(ARM)
    assert d.send(OPERATE & ~ControlWord.ENABLE_OPERATION, 1000) == 0
    assert d.drive.state == DriveState.READY_TO_OPERATE
    assert d.drive.status_word & StatusWord.SWITCH_ON_ACTIVE


@pytest.mark.parametrize(
    ("cleared", "expected"),
    [
        (ControlWord.ENABLE_OPERATION, DriveState.READY_TO_OPERATE),
        (ControlWord.SWITCH_ON, DriveState.READY_TO_SWITCH_ON),
        (ControlWord.VOLTAGE_ENABLE, DriveState.SWITCH_ON_DISABLED),
        (ControlWord.QUICK_STOP_N, DriveState.QUICK_STOP),
        (ControlWord.ABORT_N, DriveState.QUICK_STOP),
    ],
)
def test_leaving_operation_enabled_stops_the_current(cleared: ControlWord, expected: DriveState) -> None:
    d = Driver()
    d.enable()
    assert d.send(OPERATE, 500) == 500
    assert d.send(OPERATE & ~cleared, 500) == 0
    assert d.drive.state == expected
    assert not d.drive.status_word & StatusWord.OPERATION_ENABLED


def test_quick_stop_is_reported_and_needs_the_full_switch_on_sequence_again() -> None:
    d = Driver()
    d.enable()
    d.send(OPERATE & ~ControlWord.QUICK_STOP_N, 500)
    assert not d.drive.status_word & StatusWord.QUICK_STOP_N
    assert d.send(OPERATE, 500) == 0, "releasing the quick stop must not restart the motor"
    assert d.drive.state == DriveState.SWITCH_ON_DISABLED
    d.enable()


def test_demand_is_saturated_at_peak_current() -> None:
    d = Driver(DriveConfig(peak_current_ma=3000, continuous_current_ma=3000))
    d.enable()
    assert d.send(OPERATE, 10_000) == 3000
    assert d.send(OPERATE, -10_000) == -3000


def fault_and_ack(d: Driver, code: ErrorCode) -> None:
    assert d.drive.state == DriveState.ERROR
    assert d.drive.error_code == code
    assert d.drive.status_word & StatusWord.ERROR
    assert d.send(OPERATE, 1000) == 0, "faults latch: a normal command does not clear them"
    assert d.drive.state == DriveState.ERROR
    assert d.send(OPERATE | ACK, 1000) == 0
    assert d.drive.state == DriveState.SWITCH_ON_DISABLED, "ack goes to the switch-on lock, not to enabled"
    assert d.drive.error_code == ErrorCode.NONE
    d.enable()
    assert d.send(OPERATE, 1000) == 1000


def test_watchdog_faults_after_configured_missing_samples_and_holds_the_command_until_then() -> None:
    d = Driver(DriveConfig(watchdog_samples=5))
    d.enable()
    d.send(OPERATE, 700)
    for _ in range(4):
        assert d.send(None) == 700, "zero-order hold of the last valid command"
        assert d.drive.warn_word & WarnWord.COMMAND_WATCHDOG
    assert d.send(None) == 0
    fault_and_ack(d, ErrorCode.COMMAND_WATCHDOG)
    assert not d.drive.warn_word & WarnWord.COMMAND_WATCHDOG


def test_watchdog_is_not_armed_before_the_first_command() -> None:
    d = Driver(DriveConfig(watchdog_samples=3))
    for _ in range(20):
        d.send(None)
    assert d.drive.state == DriveState.SWITCH_ON_DISABLED
    assert d.drive.error_code == ErrorCode.NONE


def test_a_rejected_command_counts_as_missing() -> None:
    d = Driver(DriveConfig(watchdog_samples=3))
    d.enable()
    # In current mode a position demand is malformed: rejected, never taken as a current of zero or 700.
    assert d.send(OPERATE, 700) == 700
    assert d.send(OPERATE, 0, position=1234) == 700
    assert d.send(OPERATE, 0, position=1234) == 700
    assert d.send(OPERATE, 0, position=1234) == 0
    assert d.drive.rejected == 3
    fault_and_ack(d, ErrorCode.COMMAND_WATCHDOG)


def test_error_acknowledge_needs_a_rising_edge() -> None:
    d = Driver(DriveConfig(watchdog_samples=1))
    d.enable()
    d.send(OPERATE | ACK)  # ack held high while running: no effect
    d.send(None)
    assert d.drive.error_code == ErrorCode.COMMAND_WATCHDOG
    d.send(OPERATE | ACK)
    assert d.drive.state == DriveState.ERROR, "ack was already high: no edge"
    d.send(OPERATE)
    d.send(OPERATE | ACK)
    assert d.drive.state == DriveState.SWITCH_ON_DISABLED


def test_position_out_of_stroke_faults_when_moving_out_and_allows_driving_back() -> None:
    config = DriveConfig(position_limit_min_m=-0.01, position_limit_max_m=0.02)
    d = Driver(config)
    d.enable()
    d.position_counts = 19_999
    d.send(OPERATE, 100)
    d.position_counts = 20_000  # on the limit: allowed
    d.send(OPERATE, 100)
    assert d.drive.state == DriveState.OPERATION_ENABLED
    d.position_counts = 20_001
    d.send(OPERATE, 100)
    assert d.drive.error_code == ErrorCode.POSITION_OUT_OF_STROKE
    fault_and_ack(d, ErrorCode.POSITION_OUT_OF_STROKE)
    d.position_counts = 20_000  # driven back in while outside: no new fault
    d.send(OPERATE, -100)
    assert d.drive.state == DriveState.OPERATION_ENABLED
    d.position_counts = -10_002
    d.send(OPERATE, -100)
    assert d.drive.error_code == ErrorCode.POSITION_OUT_OF_STROKE


def test_i2t_warns_then_faults_at_the_closed_form_time() -> None:
    config = DriveConfig(
        peak_current_ma=8000, continuous_current_ma=2000, i2t_time_constant_s=0.5, i2t_warning_fraction=0.8
    )
    d = Driver(config)
    d.enable()
    warn_sample = fault_sample = None
    for k in range(10_000):
        d.send(OPERATE, 8000)
        if warn_sample is None and d.drive.warn_word & WarnWord.I2T_WARNING:
            warn_sample = k
            assert d.drive.status_word & StatusWord.WARNING
            assert d.drive.state == DriveState.OPERATION_ENABLED
        if d.drive.state == DriveState.ERROR:
            fault_sample = k
            break
    assert warn_sample is not None and fault_sample is not None and warn_sample < fault_sample
    # x(t) = I^2 (1 - exp(-t / tau)) reaches a fraction f of I_c^2 at t = -tau ln(1 - f I_c^2 / I^2).
    ratio = (2.0 / 8.0) ** 2
    t_fault = -0.5 * math.log(1 - ratio)
    t_warn = -0.5 * math.log(1 - 0.8 * ratio)
    assert (fault_sample + 1) * TS_S == pytest.approx(t_fault, abs=TS_S)
    assert (warn_sample + 1) * TS_S == pytest.approx(t_warn, abs=TS_S)
    assert d.drive.error_code == ErrorCode.OVER_CURRENT_I2T
    assert d.drive.i2t_fraction >= 1.0
    d.send(OPERATE)
    d.send(OPERATE | ACK)
    assert d.drive.state == DriveState.ERROR, "no acknowledgement while the motor is still too hot"
    while d.drive.i2t_fraction >= 1.0:
        assert d.send(OPERATE, 1000) == 0
    fault_and_ack(d, ErrorCode.OVER_CURRENT_I2T)


def test_continuous_current_never_faults() -> None:
    config = DriveConfig(continuous_current_ma=2000, i2t_time_constant_s=0.05)
    d = Driver(config)
    d.enable()
    for _ in range(4000):
        assert d.send(OPERATE, 1990) == 1990
    assert d.drive.state == DriveState.OPERATION_ENABLED
    assert d.drive.i2t_fraction == pytest.approx((1.99 / 2.0) ** 2, rel=1e-6)


_WORDS = [int(word) for word in (0, ARM, OPERATE, OPERATE | ACK, ARM | ACK, ControlWord.VOLTAGE_ENABLE)]


@settings(max_examples=200, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.one_of(st.none(), st.sampled_from(_WORDS)),  # None: no command this sample
            # commanded current, mA, zero often (motion active or not), beyond the peak and I²t rating
            st.one_of(st.just(0), st.integers(-20_000, 20_000)),
            st.integers(-300_000, 300_000),  # encoder position, counts (beyond the stroke limits)
            st.floats(-20_000.0, 20_000.0),  # actual current, mA
        ),
        max_size=120,
    )
)
def test_report_gives_the_words_of_their_definitions_after_any_commands(
    steps: list[tuple[int | None, int, int, float]],
) -> None:
    """report() memoises the words between samples; after every sample they equal a fresh reading."""
    drive = LinMotDrive(DriveConfig(watchdog_samples=3), SCALE, TS_S)
    enable = [(int(ARM), 0, 0, 0.0), (int(OPERATE), 0, 0, 0.0)]  # most runs should reach operation
    for seq, (word, current_ma, position, actual_ma) in enumerate(enable + steps):
        command = None if word is None else DriveCommand(seq, word, current_ma, None)
        drive.apply(command)
        reported = drive.report(position, actual_ma)
        assert reported == (
            drive.status_word,
            int(drive.state),
            drive.warn_word,
            int(drive.error_code),
            position,
            round(actual_ma),
            drive.last_demand_ma,
        )
