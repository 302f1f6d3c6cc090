"""Frame round trips, validation errors naming the field, and hypothesis properties over every frame type."""

import contextlib
import math
import struct
import sys
from typing import Annotated, Any

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from msgspec.structs import astuple

from protocols import (
    SCHEMA_VERSION,
    ControlWord,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    EncoderScale,
    ErrorCode,
    Frame,
    FrameBatch,
    FrameType,
    HealthFrame,
    HealthStatus,
    KnotFrame,
    ProtocolError,
    RecordColumns,
    Setpoint,
    StatusWord,
    decode_any,
    encode_all,
)

U16 = st.integers(0, 2**16 - 1)
U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
I32 = st.integers(-(2**31), 2**31 - 1)
F64 = st.floats(allow_nan=False, allow_infinity=False)
NAME = st.text(min_size=1, max_size=20)

FRAMES: dict[type[Frame], st.SearchStrategy[Any]] = {
    DriveFeedback: st.builds(
        DriveFeedback, U32, U64, U16, st.sampled_from(list(DriveState)), U16, U16, I32, I32, I32
    ),
    DriveCommand: st.builds(DriveCommand, U32, U16, I32, st.none() | I32),
    Setpoint: st.builds(Setpoint, U32, F64, F64, U32, st.booleans()),
    KnotFrame: st.builds(
        KnotFrame, U32, U32, U32, F64, F64, F64, st.integers(-1, 2**31 - 1), F64, F64, st.booleans()
    ),
    CycleFrame: st.builds(CycleFrame, U32, F64, F64, F64, st.booleans(), st.booleans(), st.text(max_size=50)),
    HealthFrame: st.builds(
        HealthFrame,
        NAME,
        U32,
        U64,
        st.sampled_from(list(HealthStatus)),
        st.dictionaries(NAME, U64, max_size=8),
        st.dictionaries(NAME, F64, max_size=8),
    ),
    DriveTiming: st.builds(DriveTiming, U32, U32, st.booleans(), U16),
    FrameBatch: st.builds(FrameBatch, st.lists(st.binary(max_size=64), min_size=1, max_size=40).map(tuple)),
}
FRAMES[RecordColumns] = st.one_of(
    *(
        st.lists(FRAMES[cls], min_size=1, max_size=20)
        for cls in (DriveFeedback, DriveCommand, Setpoint, DriveTiming)
    )
).map(RecordColumns.from_frames)


def feedback(**changes: Any) -> DriveFeedback:
    values: dict[str, Any] = dict(
        seq=7,
        timestamp_ns=1_000_000,
        status_word=int(StatusWord.OPERATION_ENABLED | StatusWord.VOLTAGE_ENABLED),
        state=DriveState.OPERATION_ENABLED,
        warn_word=0,
        error_code=ErrorCode.NONE,
        position_counts=-12_345,
        current_ma=250,
        demand_current_ma=260,
    )
    values.update(changes)
    return DriveFeedback(**values)


def wire(frame_type: int, *fields: Any, version: int = SCHEMA_VERSION) -> bytes:
    return msgpack.packb([version, frame_type, *fields])


@pytest.mark.parametrize("cls", list(FRAMES))
@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_round_trip_every_frame_type(cls: type[Frame], data: st.DataObject) -> None:
    frame = data.draw(FRAMES[cls])
    encoded = frame.encode()
    assert cls.decode(encoded) == frame
    assert decode_any(encoded) == frame
    assert type(decode_any(encoded)) is cls


@pytest.mark.parametrize("cls", [DriveFeedback, DriveCommand])
@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_encode_checked_is_encode_within_the_rules(cls: type[Frame], data: st.DataObject) -> None:
    frame = data.draw(FRAMES[cls])
    assert frame.encode_checked() == frame.encode()


def test_a_frame_encoded_unchecked_against_its_rules_is_refused_by_the_reader() -> None:
    """encode_checked trusts its builder; the reader's decode is still the guard."""
    for frame in (feedback(status_word=70_000), feedback(state=7), DriveCommand(0, 0, 2**31)):
        with pytest.raises(ProtocolError):
            type(frame).decode(frame.encode_checked())


@given(st.binary(max_size=200))
@settings(max_examples=500, deadline=None)
def test_arbitrary_bytes_only_raise_protocol_error(data: bytes) -> None:
    try:
        frame = decode_any(data)
    except ProtocolError:
        return
    assert isinstance(frame, Frame)  # a valid frame by chance: it must re-encode to the same bytes
    assert decode_any(frame.encode()) == frame


ANY_SCALAR = st.one_of(
    st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=5), st.booleans(), st.none()
)


@given(st.lists(ANY_SCALAR, max_size=12))
@settings(max_examples=300, deadline=None)
def test_arbitrary_msgpack_arrays_with_valid_header_only_raise_protocol_error(fields: list[Any]) -> None:
    for tag in FrameType:
        with contextlib.suppress(ProtocolError):
            decode_any(wire(tag, *fields))


def test_wire_layout_is_version_tag_then_fields_in_order() -> None:
    frame = DriveCommand(seq=3, control_word=int(ControlWord.operate()), demand_current_ma=-40)
    assert msgpack.unpackb(frame.encode()) == [SCHEMA_VERSION, 2, 3, 0x3F, -40, None]
    assert FrameType.DRIVE_COMMAND == 2


def test_feedback_encode_is_compact() -> None:
    assert len(feedback().encode()) < 40


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (wire(1, 7, 1, 0, 8, 0, 0, 0, 0, 0, version=2), "schema_version"),
        (wire(1, 7, 1, 0, 8, 0, 0, 0, 0, 0, version="1"), "schema_version"),  # type: ignore[arg-type]
        (wire(99, 1), "frame_type"),
        (wire(1, 7, 1, 0, 8, 0, 0, 0, 0), r"DriveFeedback\.demand_current_ma: missing field"),
        (wire(1, 7), r"DriveFeedback\.timestamp_ns: missing field"),
        (wire(1, 7, 1, 0, 8, 0, 0, 0, 0, 0, 0), "extra field"),
        (wire(1, -1, 1, 0, 8, 0, 0, 0, 0, 0), r"DriveFeedback\.seq: expected an integer in"),
        (wire(1, 2**32, 1, 0, 8, 0, 0, 0, 0, 0), r"DriveFeedback\.seq"),
        (wire(1, 7, -1, 0, 8, 0, 0, 0, 0, 0), r"DriveFeedback\.timestamp_ns"),
        (wire(1, 7, 1, 2**16, 8, 0, 0, 0, 0, 0), r"DriveFeedback\.status_word"),
        (wire(1, 7, 1, 0, 7, 0, 0, 0, 0, 0), r"DriveFeedback\.state: not a known value"),
        (wire(1, 7, 1, 0, 8, 0, 0, 2**31, 0, 0), r"DriveFeedback\.position_counts"),
        (wire(1, 7, 1, 0, 8, 0, 0, 1.5, 0, 0), r"DriveFeedback\.position_counts: expected an integer"),
        (wire(1, 7, 1, 0, 8, 0, 0, True, 0, 0), r"DriveFeedback\.position_counts: expected an integer"),
        (wire(1, 7, 1, 0, 8, 0, 0, "3", 0, 0), r"DriveFeedback\.position_counts"),
        (wire(2, 1, 0, 0, 1.0), r"DriveCommand\.demand_position_counts"),
        (wire(2, 1, 0, None, None), r"DriveCommand\.demand_current_ma"),
        (wire(3, 1, math.nan, 0.0, 0, True), r"Setpoint\.position_m: expected a finite float"),
        (wire(3, 1, 0.0, math.inf, 0, True), r"Setpoint\.velocity_m_s: expected a finite float"),
        (wire(3, 1, "x", 0.0, 0, True), r"Setpoint\.position_m: expected a float"),
        (wire(3, 1, 0.0, 0.0, 0, 1), r"Setpoint\.rc_active: expected a bool"),
        (wire(4, 0, 0, 0, 0.0, 0.0, 0.0, -2, 0.0, 0.0, True), r"KnotFrame\.updated_index"),
        (wire(5, 0, 0.0, 0.0, 0.0, True, False, 5), r"CycleFrame\.reason: expected a string"),
        (wire(6, "svc", 1, 2, "dancing", {}, {}), r"HealthFrame\.status: expected one of"),
        (wire(6, "svc", 1, 2, "running", {"a": -1}, {}), r"HealthFrame\.counters\['a'\]"),
        (wire(6, "svc", 1, 2, "running", {"a": 1}, {"f": math.nan}), r"HealthFrame\.figures\['f'\]"),
        (wire(6, "svc", 1, 2, "running", [1], {}), r"HealthFrame\.counters: expected a map"),
        (wire(6, "svc", 1, 2, "running", {"": 1}, {}), r"HealthFrame\.counters"),
        (b"", "not a valid msgpack"),
        (wire(1, 7, 1, 0, 8, 0, 0, 0, 0, 0)[:-3], "not a valid msgpack"),
        (msgpack.packb({"seq": 1}), "expected a msgpack array"),
        (msgpack.packb([1]), "fewer than 2"),
        (b"\xc1", "not a valid msgpack"),
        (b"\xdd\xff\xff\xff\xff", "not a valid msgpack"),  # array header claiming 2**32-1 elements
    ],
)
def test_decode_errors_name_the_field(data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode_any(data)


def test_decode_checks_the_tag_of_the_requested_class() -> None:
    with pytest.raises(ProtocolError, match="frame_type: expected 3"):
        Setpoint.decode(feedback().encode())


def test_decode_rejects_non_bytes_and_oversized_payloads() -> None:
    with pytest.raises(ProtocolError, match="expected bytes"):
        decode_any("not bytes")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="limit"):
        decode_any(b"\x00" * 70_000)


def test_an_invalid_frame_built_in_code_is_refused_when_encoded() -> None:
    # Construction is msgspec's C __init__ (no checks); encode() refuses, naming the field.
    cases = [
        (Setpoint(sample=0, position_m=math.nan, velocity_m_s=0.0, cycle=0, rc_active=False),
         r"Setpoint\.position_m: expected a finite float"),
        (feedback(seq=-1), r"DriveFeedback\.seq: expected an integer in"),
        (feedback(timestamp_ns=2**64), r"DriveFeedback\.timestamp_ns: expected an integer in"),
        (feedback(state=7), r"DriveFeedback\.state: not a known value"),
        (DriveCommand(seq=0, control_word=1.0, demand_current_ma=0),  # type: ignore[arg-type]
         r"DriveCommand\.control_word: expected an integer"),
        (DriveCommand(seq=0, control_word=0, demand_current_ma=None),  # type: ignore[arg-type]
         r"DriveCommand\.demand_current_ma: expected an integer"),
        (Setpoint(0, 0.0, 0.0, 0, np.bool_(True)), r"Setpoint\.rc_active: expected a bool"),  # type: ignore[arg-type]
        (HealthFrame("svc", 1, 2, "dancing", {}, {}), r"HealthFrame\.status: expected one of"),
        (HealthFrame("svc", 1, 2, "running", {"n": -1}, {}), r"HealthFrame\.counters\['n'\]"),
        (FrameBatch(tuple([b"x"] * 257)), r"FrameBatch.frames: expected 1 to 256 frames"),
    ]  # fmt: skip
    for frame, match in cases:
        with pytest.raises(ProtocolError, match=match):
            frame.encode()


def test_numpy_scalars_are_normalised_on_the_wire() -> None:
    sp = Setpoint(sample=np.uint32(4), position_m=np.float32(0.5), velocity_m_s=1, cycle=0, rc_active=True)
    assert (
        sp.encode() == Setpoint(4, 0.5, 1.0, 0, True).encode() == msgpack.packb([1, 3, 4, 0.5, 1.0, 0, True])
    )
    decoded = Setpoint.decode(sp.encode())
    assert (
        type(decoded.sample) is int
        and type(decoded.position_m) is float
        and type(decoded.velocity_m_s) is float
    )
    assert decoded == sp and hash(decoded) == hash(sp)  # numpy scalars compare and hash like their values
    health = HealthFrame("svc", 1, 2, HealthStatus.RUNNING, {"n": np.int64(3)}, {"lat_us": np.float64(2.5)})
    decoded_health = HealthFrame.decode(health.encode())
    assert type(decoded_health.status) is str and type(decoded_health.counters["n"]) is int
    assert decoded_health == health


def test_integer_on_the_wire_is_accepted_for_a_float_field() -> None:
    assert Setpoint.decode(wire(3, 1, 0, 2, 0, False)).position_m == 0.0


def test_linmot_bits_are_documented_positions() -> None:
    assert ControlWord.SWITCH_ON == 1 and ControlWord.ERROR_ACKNOWLEDGE == 0x80
    assert ControlWord.QUICK_STOP_N == 0x04 and ControlWord.ENABLE_OPERATION == 0x08
    assert StatusWord.OPERATION_ENABLED == 1 and StatusWord.ERROR == 0x08 and StatusWord.FATAL_ERROR == 0x1000
    assert DriveState.OPERATION_ENABLED == 8 and DriveState.ERROR == 4


def test_encoder_scale_converts_with_the_given_scale() -> None:
    scale = EncoderScale(metres_per_count=1e-6)
    assert scale.to_counts(0.0123456) == 12346
    assert scale.to_metres(12346) == pytest.approx(0.012346, rel=1e-15)
    assert EncoderScale(metres_per_count=5e-7).to_counts(0.001) == 2000
    with pytest.raises(ValueError, match="metres_per_count"):
        EncoderScale(metres_per_count=0.0)
    with pytest.raises(ValueError, match="metres_per_count"):
        EncoderScale(metres_per_count=math.nan)
    with pytest.raises(ValueError, match="position_m"):
        scale.to_counts(3000.0)
    with pytest.raises(ValueError, match="position_m"):
        scale.to_counts(math.inf)


def test_frame_batch_carries_frames_verbatim_and_checks_its_shape() -> None:
    inner = (feedback().encode(), b"\x00not a frame", DriveCommand(7, 0, 1).encode())
    batch = FrameBatch(inner)
    assert FrameBatch.decode(batch.encode()).frames == inner
    assert decode_any(batch.encode()) == batch
    assert msgpack.unpackb(batch.encode()) == [SCHEMA_VERSION, FrameType.FRAME_BATCH, list(inner)]
    with pytest.raises(ProtocolError, match=r"FrameBatch.frames: expected 1 to 256 frames"):
        FrameBatch.decode(wire(FrameType.FRAME_BATCH, []))
    with pytest.raises(ProtocolError, match=r"FrameBatch.frames: expected 1 to 256 frames"):
        FrameBatch(tuple([b"x"] * 257)).encode()
    with pytest.raises(ProtocolError, match=r"FrameBatch.frames\[1\]: expected bytes"):
        FrameBatch.decode(wire(FrameType.FRAME_BATCH, [b"x", "text"]))
    with pytest.raises(ProtocolError, match=r"FrameBatch.frames: expected an array"):
        FrameBatch.decode(wire(FrameType.FRAME_BATCH, 3))


# ------------------------------------------------------------------------ the wire against msgpack itself
def msgpack_reference(frame: Frame) -> bytes:
    """The frame as msgpack-python packs ``[SCHEMA_VERSION, tag, *fields]``: the independent encoder."""
    return msgpack.packb([SCHEMA_VERSION, int(frame.frame_type), *astuple(frame)])


@pytest.mark.parametrize("cls", list(FRAMES))
@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_encoding_is_byte_identical_to_msgpack_and_msgpack_bytes_decode(
    cls: type[Frame], data: st.DataObject
) -> None:
    frame = data.draw(FRAMES[cls])
    reference = msgpack_reference(frame)
    assert frame.encode() == reference
    assert cls.decode(reference) == frame and decode_any(reference) == frame


def test_a_typical_drive_feedback_on_the_wire() -> None:
    frame = DriveFeedback(
        123456, 1_700_000_000_000_000_000, 0x1013, DriveState.OPERATION_ENABLED, 0, 0, -123456, 1500, 1520
    )
    assert frame.encode() == msgpack.packb(
        [1, 1, 123456, 1_700_000_000_000_000_000, 0x1013, 8, 0, 0, -123456, 1500, 1520]
    )


def array16(*elements: Any) -> bytes:
    """A msgpack array with a 3-byte ``array16`` header: valid msgpack no encoder writes for short arrays."""
    return b"\xdc" + struct.pack(">H", len(elements)) + b"".join(msgpack.packb(e) for e in elements)


def outcome(data: bytes) -> object:
    try:
        return decode_any(data)
    except ProtocolError as exc:
        return str(exc)


@given(st.sampled_from(list(FrameType)), st.lists(ANY_SCALAR, max_size=12))
@settings(max_examples=400, deadline=None)
def test_typed_decoder_and_the_rules_agree(tag: int, fields: list[Any]) -> None:
    # A canonical message takes msgspec's typed decoder, the array16 form of the same message the rules:
    # the same frame or the same refusal either way.
    assert outcome(wire(tag, *fields)) == outcome(array16(SCHEMA_VERSION, int(tag), *fields))


@pytest.mark.parametrize("cls", list(FRAMES))
@given(data=st.data())
@settings(max_examples=30, deadline=None)
def test_unusually_encoded_valid_frames_decode(cls: type[Frame], data: st.DataObject) -> None:
    frame = data.draw(FRAMES[cls])
    elements = msgpack.unpackb(frame.encode())
    assert decode_any(array16(*elements)) == frame
    head = frame.encode()
    widened = bytes([head[0]]) + b"\xcc\x01" + head[2:]  # the version as uint8 instead of a fixint
    assert cls.decode(widened) == frame


@pytest.mark.parametrize("value", [math.nan, -math.nan, math.inf, -math.inf])
def test_a_finite_bound_refuses_nan_and_infinities_in_msgspec_itself(value: float) -> None:
    # protocols.frames relies on this (its float fields carry exactly this bound): msgspec tests
    # `not x >= ge`, so NaN fails a `ge` bound as the infinities fail one of the two.
    decoder = msgspec.msgpack.Decoder(
        Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
    )
    with pytest.raises(msgspec.ValidationError):
        decoder.decode(msgpack.packb(value))
    with pytest.raises(ProtocolError, match=r"Setpoint\.position_m: expected a finite float"):
        Setpoint.decode(msgpack.packb([1, 3, 0, value, 0.0, 0, True]))
    with pytest.raises(ProtocolError, match=r"HealthFrame\.figures\['f'\]: expected a finite float"):
        HealthFrame.decode(msgpack.packb([1, 6, "svc", 1, 2, "running", {}, {"f": value}]))


def test_frames_are_frozen_hashable_and_compare_by_value() -> None:
    frame = feedback()
    with pytest.raises(AttributeError):
        frame.seq = 8  # type: ignore[misc]
    assert frame == feedback() and hash(frame) == hash(feedback()) and frame != feedback(seq=8)
    assert msgspec.structs.replace(frame, seq=8) == feedback(seq=8)
    assert DriveCommand(1, 2, 3) == DriveCommand(
        seq=1, control_word=2, demand_current_ma=3, demand_position_counts=None
    )
    assert type(DriveFeedback.decode(frame.encode()).state) is int  # an enum field decodes as a plain int


@pytest.mark.parametrize("cls", list(FRAMES))
@given(data=st.data())
@settings(max_examples=40, deadline=None)
def test_encode_all_is_encode_of_each(cls: type[Frame], data: st.DataObject) -> None:
    frames = data.draw(st.lists(FRAMES[cls], min_size=1, max_size=8))
    assert encode_all(frames) == [frame.encode() for frame in frames]


def test_encode_all_of_mixed_or_numpy_frames_is_encode_of_each() -> None:
    mixed = [Setpoint(1, 0.5, 0.0, 0, True), DriveTiming(1, 2, False, 3), Setpoint(2, 0.6, 0.1, 0, False)]
    assert encode_all(mixed) == [frame.encode() for frame in mixed]
    numpy_values = [Setpoint(np.uint32(4), np.float32(0.5), 1, 0, True), Setpoint(5, 0.5, 1.0, 0, True)]  # type: ignore[arg-type]
    assert encode_all(numpy_values) == [frame.encode() for frame in numpy_values]
    assert encode_all([]) == []


def test_encode_all_names_the_frame_field_that_breaks_a_rule() -> None:
    frames = [Setpoint(1, 0.5, 0.0, 0, True), Setpoint(2, math.inf, 0.0, 0, True)]
    with pytest.raises(ProtocolError, match=r"Setpoint\.position_m: expected a finite float"):
        encode_all(frames)
    with pytest.raises(ProtocolError, match=r"DriveFeedback\.timestamp_ns: expected an integer in"):
        encode_all([feedback(), feedback(timestamp_ns=2**64)])
