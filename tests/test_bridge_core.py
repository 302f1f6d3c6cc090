"""Bridge step object: hold, repeat, watchdogs, drive loss and acknowledgement (no I/O)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from protocols import ControlWord, DriveCommand, DriveState, ErrorCode, StatusWord
from services.bridge.core import LINK_LOST_ERROR_CODE, SAFE_CONTROL_WORD, BridgeConfig, BridgeCore
from services.bridge.endpoint import DriveControl, DriveReading

RUN = int(
    ControlWord.SWITCH_ON
    | ControlWord.VOLTAGE_ENABLE
    | ControlWord.QUICK_STOP_N
    | ControlWord.ENABLE_OPERATION
)
ACK = RUN | int(ControlWord.ERROR_ACKNOWLEDGE)


def reading(position: int = 100) -> DriveReading:
    return DriveReading(
        status_word=int(StatusWord.OPERATION_ENABLED | StatusWord.SWITCH_ON_ACTIVE),
        state=int(DriveState.OPERATION_ENABLED),
        warn_word=0,
        error_code=0,
        position_counts=position,
        current_ma=10,
        demand_current_ma=12,
    )


def test_feedback_sequence_and_hold() -> None:
    core = BridgeCore(BridgeConfig())
    assert core.demand().control_word == SAFE_CONTROL_WORD  # nothing received yet
    fb0 = core.on_reading(reading(5), t_ns=1000)
    assert fb0 is not None and (fb0.seq, fb0.timestamp_ns, fb0.position_counts) == (0, 1000, 5)
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=300))
    first = core.demand()
    assert (first.control_word, first.demand_current_ma, first.new) == (RUN, 300, True)
    assert first.demand_position_counts is None  # current mode drops any position
    assert core.on_reading(reading(), 2000).seq == 1
    repeat = core.demand()  # no new command: same demand, marked as a repeat
    assert (repeat.demand_current_ma, repeat.new) == (300, False)


def test_commands_for_unsent_feedback_and_duplicates_are_rejected() -> None:
    core = BridgeCore(BridgeConfig())
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=1))
    assert core.counters()["rejected"] == 1
    core.on_reading(reading(), 0)
    core.on_reading(reading(), 1)
    core.on_command(DriveCommand(seq=1, control_word=RUN, demand_current_ma=1))
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=2))
    core.on_command(DriveCommand(seq=1, control_word=RUN, demand_current_ma=3))
    assert core.counters()["duplicates"] == 2
    assert core.demand().demand_current_ma == 1


def test_position_stream_mode_forwards_position() -> None:
    core = BridgeCore(BridgeConfig(mode=DriveControl.POSITION_STREAM))
    core.on_reading(reading(), 0)
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=0, demand_position_counts=-77))
    assert core.demand().demand_position_counts == -77


def test_command_watchdog_latches_until_acknowledged() -> None:
    core = BridgeCore(BridgeConfig(command_timeout_samples=3))
    core.on_reading(reading(), 0)
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=500))
    demands = []
    for k in range(1, 6):
        demands.append(core.demand())
        core.on_reading(reading(), k)
    assert [d.demand_current_ma for d in demands[:3]] == [500, 500, 500]
    assert demands[3].control_word == SAFE_CONTROL_WORD and demands[3].demand_current_ma == 0
    fb = core.on_reading(reading(), 9)
    assert fb.state == DriveState.ERROR and fb.error_code == ErrorCode.COMMAND_WATCHDOG
    assert fb.status_word & StatusWord.ERROR and not fb.status_word & StatusWord.OPERATION_ENABLED
    core.on_command(DriveCommand(seq=fb.seq, control_word=ACK, demand_current_ma=0))
    assert core.fault is None and core.counters()["acknowledged"] == 1
    assert core.demand().control_word == ACK


def test_drive_that_stops_answering_is_reported_and_latched() -> None:
    core = BridgeCore(BridgeConfig(lost_after_samples=4))
    core.on_reading(reading(), 0)
    core.on_command(DriveCommand(seq=0, control_word=RUN, demand_current_ma=200))
    for k in range(4):
        core.demand()
        assert core.on_reading(None, k) is None
    assert core.drive_lost and core.fault == LINK_LOST_ERROR_CODE
    assert core.counters()["drive_lost"] == 1 and core.counters()["missed_replies"] == 4
    safe = core.demand()
    assert safe.control_word == SAFE_CONTROL_WORD and safe.demand_current_ma == 0
    # The drive answers again: feedback resumes, but reports the latched loss until acknowledged.
    fb = core.on_reading(reading(), 10)
    assert fb is not None and fb.state == DriveState.ERROR and fb.error_code == LINK_LOST_ERROR_CODE
    assert not core.drive_lost
    core.on_command(DriveCommand(seq=fb.seq, control_word=ACK, demand_current_ma=0))
    assert core.fault is None


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="lost_after_samples"):
        BridgeConfig(lost_after_samples=0)


def test_bridge_cores_and_the_face_do_not_import_zenoh() -> None:
    code = (
        "import sys, services.bridge.core, services.bridge.endpoint, protocols.linudp, "
        "plant_emulator.linudp_face; print('zenoh' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "False"
