"""LinUDP <-> protocols mapping: bit by bit, states, and the 0.1 um <-> encoder-count scale."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols import ControlWord, DriveState, EncoderScale, StatusWord
from services.bridge.linudp import LinMotMainState, LinUdpError
from services.bridge.mapping import (
    CONTROL_WORD_BITS,
    STATUS_WORD_BITS,
    PositionScale,
    control_word_from_linudp,
    control_word_to_linudp,
    state_from_linudp,
    state_var_to_linudp,
    status_word_from_linudp,
    status_word_to_linudp,
)

# LinMot control/status word bit numbers as listed in the module docstring of services.bridge.linudp.
LINMOT_CONTROL_BIT = {
    "SWITCH_ON": 0, "VOLTAGE_ENABLE": 1, "QUICK_STOP_N": 2, "ENABLE_OPERATION": 3, "ABORT_N": 4,
    "FREEZE_N": 5, "GO_TO_POSITION": 6, "ERROR_ACKNOWLEDGE": 7, "JOG_MOVE_POSITIVE": 8,
    "JOG_MOVE_NEGATIVE": 9, "SPECIAL_MODE": 10, "HOME": 11, "CLEARANCE_CHECK": 12,
    "GO_TO_INITIAL_POSITION": 13, "PHASE_SEARCH": 15,
}  # fmt: skip
LINMOT_STATUS_BIT = {
    "OPERATION_ENABLED": 0, "SWITCH_ON_ACTIVE": 1, "ENABLE_OPERATION": 2, "ERROR": 3, "VOLTAGE_ENABLED": 4,
    "QUICK_STOP_N": 5, "SWITCH_ON_LOCKED": 6, "WARNING": 7, "EVENT_HANDLER_ACTIVE": 8,
    "SPECIAL_MOTION_ACTIVE": 9, "IN_TARGET_POSITION": 10, "HOMED": 11, "FATAL_ERROR": 12, "MOTION_ACTIVE": 13,
    "RANGE_INDICATOR_1": 14, "RANGE_INDICATOR_2": 15,
}  # fmt: skip


def test_every_protocols_control_bit_lands_on_its_linmot_bit() -> None:
    assert {frame.name for frame, _ in CONTROL_WORD_BITS} == {m.name for m in ControlWord}
    for member in ControlWord:
        assert control_word_to_linudp(int(member)) == 1 << LINMOT_CONTROL_BIT[member.name]


def test_every_protocols_status_bit_comes_from_its_linmot_bit() -> None:
    assert {frame.name for frame, _ in STATUS_WORD_BITS} == {m.name for m in StatusWord}
    for member in StatusWord:
        assert status_word_from_linudp(1 << LINMOT_STATUS_BIT[member.name]) == int(member)


@given(st.integers(0, 0xFFFF))
def test_control_word_round_trip_or_clear_error(word: int) -> None:
    try:
        mapped = control_word_from_linudp(word)
    except LinUdpError as exc:
        assert word & (1 << 14) and "no counterpart" in str(exc)
        return
    assert control_word_to_linudp(mapped) == word


@given(st.integers(0, 0xFFFF))
def test_status_word_round_trip(word: int) -> None:
    assert status_word_to_linudp(status_word_from_linudp(word)) == word


def test_states() -> None:
    assert state_from_linudp(0x0812) is DriveState.OPERATION_ENABLED
    assert state_from_linudp(0x0400) is DriveState.ERROR
    assert state_from_linudp(LinMotMainState.BRAKE_RELEASE_DELAY << 8) is DriveState.READY_TO_OPERATE
    with pytest.raises(LinUdpError, match="unknown main state 99"):
        state_from_linudp(99 << 8)
    assert state_var_to_linudp(DriveState.QUICK_STOP, 0x0F) == 0x0E0F


def test_position_scale_closed_form() -> None:
    micron = PositionScale(EncoderScale(1e-6))  # 1 count = 10 LinUDP units
    assert micron.counts_to_linudp(-1234) == -12_340
    assert micron.counts_from_linudp(12_346) == 1235
    assert micron.counts_from_linudp(12_345) == 1234  # half to even
    fine = PositionScale(EncoderScale(5e-8))  # 0.05 um: 2 counts per LinUDP unit
    assert fine.counts_from_linudp(7) == 14
    with pytest.raises(LinUdpError, match="outside the LinUDP i32 range"):
        micron.counts_to_linudp(2**31 // 10 + 1)
