"""LinUDP V2 codec against byte layouts written out by hand from LinMot's manuals.

Each expected datagram below is spelled out field by field (little-endian) from the layouts quoted in
``protocols/linudp.py``; none is produced by the code under test. The last part checks that the
frames' control word, status word and drive states sit on LinMot's bit and state numbers, and the
0.1 um <-> encoder-count scale.
"""

from __future__ import annotations

import contextlib
import itertools
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import ControlWord, DriveState, EncoderScale, StatusWord
from protocols.linudp import (
    FEEDBACK_RESPONSE,
    POSITION_STREAM_ID,
    LinUdpError,
    McHeader,
    MotionCommand,
    ParameterChannel,
    PositionScale,
    Request,
    RequestBlock,
    Response,
    ResponseBlock,
    control_word_from_linudp,
    control_word_to_linudp,
    current_command,
    next_count,
    no_operation,
    position_stream,
    state_from_linudp,
    state_var_to_linudp,
)

ALL_RESPONSE = ResponseBlock((1 << 9) - 1)


def h(text: str) -> bytes:
    """Hex literal with spaces/newlines allowed."""
    return bytes.fromhex("".join(text.split()))


# --- motion command header ------------------------------------------------------------------------


def test_header_matches_linrs_manual_example() -> None:
    # LinRS manual 8.1: "Motion Cmd Intf Header Low Byte 01h (count = 1, Sub ID = 0), High Byte 02h
    # (Master ID = 2)", target position 10 mm = "A0 86 01 00".
    command = MotionCommand(McHeader(0x02, 0x0, 1), struct.pack("<i", 100_000))
    assert command.encode()[:6] == h("01 02 a0 86 01 00")
    assert command.encode()[6:] == bytes(26)


def test_header_bit_fields() -> None:
    assert McHeader(0x03, 0x2, 0xF).encode() == 0x032F
    assert McHeader.decode(0xAB5C) == McHeader(master_id=0xAB, sub_id=0x5, count=0xC)
    with pytest.raises(LinUdpError, match="count"):
        McHeader(0x03, 0x2, 16)
    with pytest.raises(LinUdpError, match="sub_id"):
        McHeader(0x03, 0x10, 0)


def test_next_count_changes_every_time_and_skips_zero() -> None:
    seen = [0]
    for _ in range(40):
        seen.append(next_count(seen[-1]))
    assert all(a != b for a, b in itertools.pairwise(seen))
    assert 0 not in seen[1:]
    assert set(seen[1:]) == set(range(1, 16))


def test_stream_and_current_commands() -> None:
    assert position_stream(3, -1).encode() == h("23 03 ff ff ff ff") + bytes(26)
    assert POSITION_STREAM_ID == (0x03, 0x2)
    assert current_command(4, -300, (0x38, 0x1)).encode() == h("14 38 d4 fe") + bytes(28)
    assert no_operation(5).encode() == h("05 00") + bytes(30)
    with pytest.raises(LinUdpError, match="demand_current_ma"):
        current_command(1, 40_000)


# --- request --------------------------------------------------------------------------------------

FULL_REQUEST = h(
    """
    07 00 00 00   ff 01 00 00
    3f 00
    21 03  a0 86 01 00  00000000 00000000 00000000 00000000 00000000 00000000 0000
    01 11  a2 13  00 00  00 00
    """
)


def test_request_with_every_block() -> None:
    request = Request(
        response_mask=ALL_RESPONSE,
        control_word=0x003F,
        motion_command=position_stream(1, 100_000),
        parameter=ParameterChannel(code=0x11, count=1, arguments=(0x13A2, 0, 0)),
    )
    assert request.request_mask == RequestBlock(0x7)
    assert request.encode() == FULL_REQUEST
    assert len(FULL_REQUEST) == 50
    assert Request.decode(FULL_REQUEST) == request


def test_request_control_word_only() -> None:
    data = h("01 00 00 00  ff 00 00 00  bf 00")
    request = Request(response_mask=FEEDBACK_RESPONSE, control_word=0x00BF)
    assert request.encode() == data
    assert Request.decode(data) == request


def test_request_blocks_follow_bit_order_when_control_word_absent() -> None:
    data = h("02 00 00 00  01 00 00 00  21 03 a0 86 01 00") + bytes(26)
    request = Request(response_mask=ResponseBlock.STATUS_WORD, motion_command=position_stream(1, 100_000))
    assert request.encode() == data
    decoded = Request.decode(data)
    assert decoded.control_word is None
    assert decoded.motion_command is not None and decoded.motion_command.int32_parameter(0) == 100_000


# --- response -------------------------------------------------------------------------------------

FULL_RESPONSE = h(
    """
    07 00 00 00   ff 01 00 00
    37 4c   05 08   ff ff ff ff   a0 86 01 00   d4 fe   80 00   01 00
    01 00 00 00   fe ff ff ff   78 56 34 12   00 00 00 00
    01 00   34 12   78 56   00 00
    """
) + bytes(14)


def _full_response() -> Response:
    return Response(
        request_mask=RequestBlock(0x7),
        response_mask=ALL_RESPONSE,
        status_word=0x4C37,
        state_var=0x0805,
        actual_position_0p1um=-1,
        demand_position_0p1um=100_000,
        current_ma=-300,
        warn_word=0x0080,
        error_code=0x0001,
        monitoring=(1, -2, 0x12345678, 0),
        parameter=ParameterChannel(code=0, count=1, arguments=(0x1234, 0x5678, 0)),
    )


def test_response_with_every_block_is_padded_to_64_bytes() -> None:
    assert len(FULL_RESPONSE) == 64
    assert _full_response().encode() == FULL_RESPONSE
    assert _full_response().encode(pad=False) == FULL_RESPONSE[:50]
    assert Response.decode(FULL_RESPONSE) == _full_response()
    assert Response.decode(FULL_RESPONSE[:50]) == _full_response()


def test_state_var_main_state_and_count_echo() -> None:
    response = _full_response()
    assert response.main_state is DriveState.OPERATION_ENABLED
    assert response.echoed_count == 5
    error = Response(RequestBlock(0x1), ResponseBlock.STATE_VAR, state_var=0x0412)
    assert error.main_state is DriveState.ERROR
    assert error.echoed_count is None


def test_response_subset_keeps_bit_order() -> None:
    # status word, actual position, current only: 8 + 2 + 4 + 2 = 16 bytes, padded to 64.
    mask = ResponseBlock.STATUS_WORD | ResponseBlock.ACTUAL_POSITION | ResponseBlock.CURRENT
    data = h("01 00 00 00  15 00 00 00  01 00  10 27 00 00  e8 03") + bytes(48)
    response = Response(RequestBlock(0x1), mask, status_word=1, actual_position_0p1um=10_000, current_ma=1000)
    assert response.encode() == data
    assert Response.decode(data) == response


# --- malformed datagrams --------------------------------------------------------------------------


@pytest.mark.parametrize("length", [0, 1, 7])
def test_short_datagrams(length: int) -> None:
    with pytest.raises(LinUdpError, match="shorter than the 8-byte header"):
        Request.decode(FULL_REQUEST[:length])
    with pytest.raises(LinUdpError, match="shorter than the 8-byte header"):
        Response.decode(FULL_RESPONSE[:length])


def test_truncated_blocks() -> None:
    with pytest.raises(LinUdpError, match="49 bytes, its definition masks need 50"):
        Request.decode(FULL_REQUEST[:-1])
    with pytest.raises(LinUdpError, match="its definition masks need 50"):
        Response.decode(FULL_RESPONSE[:40])


def test_reserved_mask_bits() -> None:
    bad_request = h("09 00 00 00  ff 00 00 00  3f 00")
    with pytest.raises(LinUdpError, match="request definition 0x00000009 sets reserved bits 0x00000008"):
        Request.decode(bad_request)
    bad_response = h("01 00 00 00  00 02 00 00")
    with pytest.raises(LinUdpError, match=r"response definition .* reserved bits 0x00000200"):
        Response.decode(bad_response)


def test_mask_not_matching_the_blocks() -> None:
    # The request definition announces a motion command but only a control word follows.
    with pytest.raises(LinUdpError, match="10 bytes, its definition masks need 42"):
        Request.decode(h("03 00 00 00  ff 00 00 00  3f 00"))


def test_response_that_does_not_echo_the_request() -> None:
    request = Request(response_mask=FEEDBACK_RESPONSE, control_word=0x3F)
    other = Response(RequestBlock(0x1), ResponseBlock.STATUS_WORD, status_word=0).encode()
    with pytest.raises(LinUdpError, match="echoes masks 0x1/0x1, the request sent 0x1/0xff"):
        Response.decode(other, expect=request)


def test_parameter_reply_without_parameter_request() -> None:
    data = h("01 00 00 00  00 01 00 00  00 00 00 00 00 00 00 00")
    with pytest.raises(LinUdpError, match="parameter-channel reply the request did not ask for"):
        Response.decode(data)


@settings(max_examples=300)
@given(st.binary(max_size=80))
def test_arbitrary_bytes_raise_only_linudp_error(data: bytes) -> None:
    for decode in (Request.decode, Response.decode):
        with contextlib.suppress(LinUdpError):
            decode(data)


@settings(max_examples=150)
@given(
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFF),
    st.integers(0, 0xF),
    st.integers(0, 0xF),
    st.binary(max_size=30),
    st.booleans(),
)
def test_request_round_trip(
    cw: int, master: int, sub: int, count: int, params: bytes, with_param: bool
) -> None:
    parameter = ParameterChannel(code=0x13, count=count, arguments=(1, 2, 3)) if with_param else None
    mask = FEEDBACK_RESPONSE | (ResponseBlock.PARAMETER_CHANNEL if with_param else 0)
    request = Request(mask, cw, MotionCommand(McHeader(master, sub, count), params), parameter)
    decoded = Request.decode(request.encode())
    assert decoded.control_word == cw
    assert decoded.motion_command is not None
    assert decoded.motion_command.header == McHeader(master, sub, count)
    assert decoded.motion_command.parameters == params.ljust(30, b"\0")
    assert decoded.parameter == parameter


@settings(max_examples=150)
@given(
    st.integers(0, 0x1FF),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(-(2**15), 2**15 - 1),
    st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 4),
)
def test_response_round_trip(mask: int, position: int, current: int, monitoring: tuple) -> None:
    m = ResponseBlock(mask)
    values = {
        "status_word": 0x1234,
        "state_var": 0x0801,
        "actual_position_0p1um": position,
        "demand_position_0p1um": -position - 1,
        "current_ma": current,
        "warn_word": 7,
        "error_code": 9,
        "monitoring": monitoring,
        "parameter": ParameterChannel(1, 2, (3, 4, 5)),
    }
    names = list(values)
    kwargs = {name: values[name] for i, name in enumerate(names) if mask & (1 << i)}
    request_mask = RequestBlock(0x7 if m & ResponseBlock.PARAMETER_CHANNEL else 0x1)
    response = Response(request_mask, m, **kwargs)
    assert Response.decode(response.encode()) == response
    assert Response.decode(response.encode(pad=False)) == response


# --- LinMot words and states <-> protocols frames --------------------------------------------------

# LinMot control/status word bit numbers and main-state numbers as listed in the module docstring of
# protocols.linudp (LinMot's names; the frames' names differ only in spelling).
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
LINMOT_MAIN_STATE = {
    "NOT_READY": 0, "SWITCH_ON_DISABLED": 1, "READY_TO_SWITCH_ON": 2, "SETUP_ERROR": 3, "ERROR": 4,
    "HW_TESTS": 5, "READY_TO_OPERATE": 6, "OPERATION_ENABLED": 8, "HOMING": 9, "CLEARANCE_CHECK": 10,
    "GOING_TO_INITIAL_POSITION": 11, "ABORTING": 12, "FREEZING": 13, "QUICK_STOP": 14,
    "GOING_TO_POSITION": 15, "JOG_POSITIVE": 16, "JOG_NEGATIVE": 17, "LINEARIZING": 18, "PHASE_SEARCH": 19,
    "SPECIAL_MODE": 20, "BRAKE_DELAY": 21,
}  # fmt: skip
LINMOT_BRAKE_RELEASE_DELAY = 7
LINMOT_LINEARIZING_BIT = 14


def test_every_protocols_control_bit_is_its_linmot_bit() -> None:
    assert {m.name for m in ControlWord} == set(LINMOT_CONTROL_BIT)
    for member in ControlWord:
        assert int(member) == 1 << LINMOT_CONTROL_BIT[member.name]
        assert control_word_to_linudp(int(member)) == 1 << LINMOT_CONTROL_BIT[member.name]


def test_every_protocols_status_bit_is_its_linmot_bit() -> None:
    # All 16 LinMot status bits have a member, so a status word passes through unchanged.
    assert {m.name for m in StatusWord} == set(LINMOT_STATUS_BIT)
    for member in StatusWord:
        assert int(member) == 1 << LINMOT_STATUS_BIT[member.name]


def test_every_drive_state_is_its_linmot_main_state() -> None:
    assert {m.name for m in DriveState} == set(LINMOT_MAIN_STATE)
    for member in DriveState:
        assert int(member) == LINMOT_MAIN_STATE[member.name]


@given(st.integers(0, 0xFFFF))
def test_control_word_round_trip_or_clear_error(word: int) -> None:
    try:
        mapped = control_word_from_linudp(word)
    except LinUdpError as exc:
        assert word & (1 << LINMOT_LINEARIZING_BIT) and "no counterpart" in str(exc)
        return
    assert control_word_to_linudp(mapped) == word


def test_control_word_with_unnamed_bits_is_refused_both_ways() -> None:
    with pytest.raises(LinUdpError, match="LinUDP control word 0x4001 has bits 0x4000 with no counterpart"):
        control_word_from_linudp(0x4001)
    with pytest.raises(LinUdpError, match="control word 0x10000 has bits 0x10000 with no counterpart"):
        control_word_to_linudp(1 << 16)


def test_states() -> None:
    assert state_from_linudp(0x0812) is DriveState.OPERATION_ENABLED
    assert state_from_linudp(0x0400) is DriveState.ERROR
    assert state_from_linudp(LINMOT_BRAKE_RELEASE_DELAY << 8) is DriveState.READY_TO_OPERATE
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
