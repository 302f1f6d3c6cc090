"""Record batches as columns: the wire against numpy and msgpack, every refusal naming its column, and
the frames coming back as they went in."""

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import (
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    FrameBatch,
    FrameType,
    KnotFrame,
    ProtocolError,
    RecordColumns,
    Setpoint,
    decode_any,
    decode_record,
    decode_record_table,
)
from protocols.frames import record_payloads

U16 = st.integers(0, 2**16 - 1)
U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
I32 = st.integers(-(2**31), 2**31 - 1)
F64 = st.floats(allow_nan=False, allow_infinity=False)
ROWS: dict[type, st.SearchStrategy[Any]] = {
    DriveFeedback: st.builds(
        DriveFeedback, U32, U64, U16, st.sampled_from([int(s) for s in DriveState]), U16, U16, I32, I32, I32
    ),
    DriveCommand: st.builds(DriveCommand, U32, U16, I32, st.none() | I32),
    Setpoint: st.builds(Setpoint, U32, F64, F64, U32, st.booleans()),
    KnotFrame: st.builds(
        KnotFrame, U32, U32, U32, F64, F64, F64, st.integers(-1, 2**31 - 1), F64, F64, st.booleans()
    ),
}


def commands() -> list[DriveCommand]:
    return [
        DriveCommand(10, 0x3F, -5, None),
        DriveCommand(11, 0x3F, 7, -1234),
        DriveCommand(12, 0x37, 0, None),
    ]


def columns_of(frame: RecordColumns) -> list[bytes]:
    return list(frame.columns)


def with_column(frame: RecordColumns, index: int, blob: bytes) -> bytes:
    """``frame`` encoded by msgpack with column ``index`` replaced: what no encoder of ours writes."""
    blobs = columns_of(frame)
    blobs[index] = blob
    return msgpack.packb([1, FrameType.RECORD_COLUMNS, frame.row_type, frame.rows, blobs])


def test_wire_is_one_little_endian_array_per_field_in_field_order() -> None:
    rows = commands()
    encoded = RecordColumns.from_frames(rows).encode()
    reference = msgpack.packb(
        [
            1,
            8,
            int(FrameType.DRIVE_COMMAND),
            3,
            [
                np.array([10, 11, 12], dtype="<u4").tobytes(),
                np.array([0x3F, 0x3F, 0x37], dtype="<u2").tobytes(),
                np.array([-5, 7, 0], dtype="<i4").tobytes(),
                np.array([0, -1234, 0], dtype="<i4").tobytes(),  # absent: 0, and the mask says so
                bytes([0, 1, 0]),
            ],
        ]
    )
    assert encoded == reference
    assert decode_record(DriveCommand, reference) == rows


@pytest.mark.parametrize("cls", list(ROWS))
@given(data=st.data())
@settings(max_examples=40, deadline=None)
def test_rows_come_back_as_the_frames_that_went_in(cls: type, data: st.DataObject) -> None:
    frames = data.draw(st.lists(ROWS[cls], min_size=1, max_size=256))
    payload = RecordColumns.from_frames(frames).encode()
    table = decode_record_table(payload)
    assert table.frame_type is cls and table.rows == len(frames)
    assert table.frames() == frames
    assert decode_record(cls, payload) == frames
    assert type(decode_any(payload)) is RecordColumns
    for name, column in table.columns.items():
        assert column.shape == (len(frames),), name
        assert not column.flags.writeable  # views of the payload


def test_columns_have_the_wire_dtypes() -> None:
    table = decode_record_table(RecordColumns.from_frames(commands()).encode())
    dtypes = {name: column.dtype.str for name, column in table.columns.items()}
    assert dtypes == {
        "seq": "<u4",
        "control_word": "<u2",
        "demand_current_ma": "<i4",
        "demand_position_counts": "<i4",
        "demand_position_counts_present": "|b1",
    }
    sp = decode_record_table(RecordColumns.from_frames([Setpoint(1, 0.5, 0.0, 0, True)]).encode())
    assert sp.columns["position_m"].dtype.str == "<f8" and sp.columns["rc_active"].tolist() == [True]


def test_numpy_values_are_taken_and_from_frames_checks_every_frame() -> None:
    frames = [Setpoint(np.uint32(3), np.float32(0.25), 1, 0, True)]  # type: ignore[arg-type]
    payload = RecordColumns.from_frames(frames).encode()
    assert decode_record(Setpoint, payload) == [Setpoint(3, 0.25, 1.0, 0, True)]
    with pytest.raises(ProtocolError, match=r"Setpoint\.position_m: expected a finite float"):
        RecordColumns.from_frames([Setpoint(3, math.nan, 0.0, 0, True)])
    with pytest.raises(ProtocolError, match="one type only"):
        RecordColumns.from_frames([Setpoint(3, 0.0, 0.0, 0, True), commands()[0]])  # type: ignore[list-item]


FEEDBACK = [DriveFeedback(k, k * 500_000, 0x37, 8, 0, 0, k * 10, 1, 2) for k in range(4)]
SETPOINTS = [Setpoint(k, k * 1e-3, 0.0, 0, True) for k in range(4)]


def _floats(values: list[float]) -> bytes:
    return np.array(values, dtype="<f8").tobytes()


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        # a column one byte short, or one missing, or one too many
        (
            with_column(RecordColumns.from_frames(FEEDBACK), 0, b"\x00" * 15),
            r"columns\[seq\]: expected 16 bytes",
        ),
        (
            msgpack.packb([1, 8, 1, 4, columns_of(RecordColumns.from_frames(FEEDBACK))[:-1]]),
            r"RecordColumns\.columns: expected 9 \(seq, ",
        ),
        (
            msgpack.packb([1, 8, 1, 4, [*columns_of(RecordColumns.from_frames(FEEDBACK)), b""]]),
            r"RecordColumns\.columns: expected 9",
        ),
        # floats finite
        (
            with_column(RecordColumns.from_frames(SETPOINTS), 1, _floats([0.0, math.nan, 0.0, 0.0])),
            r"columns\[position_m\]: row 1: expected a finite float, got nan",
        ),
        (
            with_column(RecordColumns.from_frames(SETPOINTS), 2, _floats([0.0, 0.0, 0.0, -math.inf])),
            r"columns\[velocity_m_s\]: row 3: expected a finite float, got -inf",
        ),
        # enum members, flags 0/1, the optional's mask
        (
            with_column(RecordColumns.from_frames(FEEDBACK), 3, np.array([8, 8, 7, 8], "<u2").tobytes()),
            r"columns\[state\]: row 2: not a known value, got 7",
        ),
        (
            with_column(RecordColumns.from_frames(SETPOINTS), 4, bytes([1, 1, 2, 1])),
            r"columns\[rc_active\]: row 2: expected 0 or 1",
        ),
        (
            with_column(RecordColumns.from_frames(commands()), 4, bytes([0, 3, 0])),
            r"columns\[demand_position_counts_present\]: row 1: expected 0 or 1",
        ),
        (
            with_column(RecordColumns.from_frames(commands()), 3, np.array([0, 5, 9], "<i4").tobytes()),
            r"columns\[demand_position_counts\]: row 2: expected 0 where demand_position_counts_present is 0",
        ),
        # integers where the dtype is wider than the wire range
        (
            with_column(
                RecordColumns.from_frames([KnotFrame(0, 0, 0, 0.0, 0.0, 0.0, -1, 0.0, 0.0, True)]),
                6,
                np.array([-2], "<i4").tobytes(),
            ),
            r"columns\[updated_index\]: row 0: expected an integer in \[-1, 2147483647\]",
        ),
        # row type and row count
        (
            msgpack.packb([1, 8, 5, 1, [b"\x00" * 4]]),
            r"RecordColumns\.row_type: expected one of \[1, 2, 3, 4, 9\]",
        ),
        (msgpack.packb([1, 8, 99, 1, [b"\x00" * 4]]), r"RecordColumns\.row_type"),
        (msgpack.packb([1, 8, 1, 0, [b""] * 9]), r"RecordColumns\.rows: expected an integer in \[1, 256\]"),
        (msgpack.packb([1, 8, 1, 257, [b""] * 9]), r"RecordColumns\.rows"),
        (
            msgpack.packb([1, 8, 1, 3, columns_of(RecordColumns.from_frames(FEEDBACK))]),
            r"columns\[seq\]: expected 12 bytes \(3 rows of <u4\), got 16",
        ),
        (msgpack.packb([1, 8, 1, 4, [b"x", "text"]]), r"RecordColumns\.columns\[1\]: expected bytes"),
        (msgpack.packb([1, 8, 1, 4, []]), r"RecordColumns\.columns: expected 1 to 32 columns"),
        (msgpack.packb([1, 8, 1, 4]), r"RecordColumns\.columns: missing field"),
    ],
)
def test_a_bad_record_is_refused_naming_its_column(payload: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode_record_table(payload)
    with pytest.raises(ProtocolError, match=match):
        decode_any(payload)
    with pytest.raises(ProtocolError, match=match):
        RecordColumns.decode(payload)


def test_a_record_built_in_code_is_checked_when_encoded() -> None:
    good = RecordColumns.from_frames(SETPOINTS)
    bad = RecordColumns(
        good.row_type, good.rows, (good.columns[0], _floats([1.0, math.inf, 0.0, 0.0]), *good.columns[2:])
    )
    with pytest.raises(ProtocolError, match=r"columns\[position_m\]: row 1"):
        bad.encode()
    with pytest.raises(ProtocolError, match=r"RecordColumns\.row_type"):
        RecordColumns(int(FrameType.CYCLE), 1, (b"",)).encode()
    with pytest.raises(ProtocolError, match=r"no column layout"):
        RecordColumns.from_rows(CycleFrame, [(0, 0.0, 0.0, 0.0, True, True, "")])
    with pytest.raises(ProtocolError, match=r"columns\[sample\]"):
        RecordColumns.from_rows(Setpoint, [(-1, 0.0, 0.0, 0, True)])
    with pytest.raises(ProtocolError, match=r"rows: expected 1 to 256 rows, got 0"):
        RecordColumns.from_rows(Setpoint, [])


@given(
    st.integers(-2, 130),
    st.integers(-1, 300),
    st.lists(st.binary(max_size=40), max_size=12),
)
@settings(max_examples=400, deadline=None)
def test_arbitrary_records_only_raise_protocol_error(row_type: int, rows: int, blobs: list[bytes]) -> None:
    payload = msgpack.packb([1, 8, row_type, rows, blobs])
    try:
        table = decode_record_table(payload)
    except ProtocolError:
        return
    assert RecordColumns.from_frames(table.frames()).encode() == payload  # valid by chance: canonical


def test_record_payloads_keep_order_and_send_what_is_not_a_frame_as_a_frame_batch() -> None:
    held: list[Any] = [*FEEDBACK[:2], b"\xc1junk", FEEDBACK[2], *commands()[:1], *FEEDBACK[3:]]
    payloads = record_payloads(held)
    assert [type(decode_any(p)).__name__ for p in payloads] == [
        "RecordColumns",
        "FrameBatch",
        "RecordColumns",
        "RecordColumns",
        "RecordColumns",
    ]
    assert decode_record(DriveFeedback, payloads[0]) == FEEDBACK[:2]
    assert FrameBatch.decode(payloads[1]).frames == (b"\xc1junk",)
    assert decode_record(DriveCommand, payloads[3]) == commands()[:1]
    many = [Setpoint(k, 0.0, 0.0, 0, False) for k in range(600)]
    rows = [decode_record_table(p).rows for p in record_payloads(many)]
    assert rows == [256, 256, 88]


def test_decode_record_refuses_other_row_types_and_takes_frame_batches() -> None:
    payload = RecordColumns.from_frames(FEEDBACK).encode()
    with pytest.raises(
        ProtocolError, match=r"row_type: expected 2 \(DriveCommand\), got 1 \(DriveFeedback\)"
    ):
        decode_record(DriveCommand, payload)
    batch = FrameBatch(tuple(f.encode() for f in FEEDBACK)).encode()
    assert decode_record(DriveFeedback, batch) == FEEDBACK
    with pytest.raises(ProtocolError, match=r"FrameBatch\.frames\[0\]"):
        decode_record(DriveCommand, batch)
    with pytest.raises(ProtocolError, match="expected a RecordColumns or FrameBatch"):
        decode_record(DriveFeedback, FEEDBACK[0].encode())


def test_the_fast_build_takes_frames_of_one_type_only() -> None:
    from protocols.frames import DriveCommand, DriveFeedback, checked_record_payload

    feedback = DriveFeedback(1, 0, 0, 8, 0, 0, 0, 0, 0)
    command = DriveCommand(1, 0, 0, None)
    assert checked_record_payload([feedback, command]) is None, "mixed types go to record_payloads' runs"
    assert checked_record_payload([feedback, feedback]) is not None
