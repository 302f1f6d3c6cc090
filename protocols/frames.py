"""Wire frames of rc-hil: frozen msgspec structs encoded as compact msgpack arrays.

Every frame is encoded as ``[SCHEMA_VERSION, FrameType, field1, field2, ...]`` with the fields in the order
of docs/architecture.md. Decoding checks the version, the type tag, the field count, every field's type and
range, and raises only :class:`ProtocolError`, whose message names the field.

The drive frames mirror the cyclic process data of a LinMot drive (control word / status word / state /
warn word / error code, position in encoder counts, currents in mA) so that a bridge to a real drive maps
them one to one. Set-points and trajectory frames carry SI units as float64.

How the rules are held
    Each field's type says everything about it at once (``_U32 = Annotated[int, msgspec.Meta(ge=0, le=...),
    _Rule(...)]``): msgspec's constraint, checked in C by one typed decoder per frame class (created once);
    and a :class:`_Rule`, which Python applies only where msgspec cannot or should not: to word the message
    of a refused frame (the first field that breaks its rule, by name), to normalise values that
    msgspec does not take (``numpy`` scalars), and to give a record column its dtype
    (:class:`RecordColumns`).
    ``msgspec.Meta(ge=-max, le=max)`` on a float refuses NaN as well as the infinities (msgspec tests
    ``not x >= ge``; a test holds it to that).

Decoding
    msgspec writes an array-like struct's tag first; the wire has the schema version before it. The fast
    path therefore takes a canonically encoded frame (fixarray header of the class's length, version byte
    ``0x01``), swaps the header for msgspec's (the version dropped: one small copy) and decodes it in C.
    Anything else (a refused frame, or a valid one encoded unusually, say with an ``array16`` header or the
    version as ``uint8``) takes the slow path: msgspec's untyped decoder, then the rules in order, which
    either name the field or build the frame.

Frames built in code
    ``__init__`` of a msgspec struct is generated in C and checks nothing, and msgspec calls a
    ``__post_init__`` after every *decode* as well, so a check there would put per-field Python back on the
    decoding path this module moved into C. A frame is therefore checked when it is encoded: ``encode()``
    runs ``msgspec.convert`` (C) over its values, which refuses what the decoder refuses and normalises an
    ``int`` in a float field to ``float`` (so the bytes are those of the float, as before); on a refusal
    (or ``numpy`` scalars, which msgspec does not take) the rules normalise (``numpy.int64`` -> ``int``,
    ``numpy.float32`` -> ``float``; ``bool`` never counts as a number) or raise :class:`ProtocolError`
    naming the field. So no invalid frame reaches the wire, and what reaches it is byte for byte what the
    same values always encoded to. A frame that never leaves its process (the in-process runner) is not
    checked: its values stay as the step object built them.
"""

from __future__ import annotations

import math
import numbers
import operator
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag, StrEnum
from itertools import groupby
from typing import Annotated, Any, ClassVar, Literal, TypeVar, get_type_hints

import msgspec
import numpy as np
from msgspec.structs import astuple

__all__ = [
    "MAX_BATCH_FRAMES",
    "MAX_DOCUMENT_LEN",
    "MAX_FRAME_BYTES",
    "MAX_TEXT_LEN",
    "SCHEMA_VERSION",
    "CommandEvent",
    "ControlReply",
    "ControlRequest",
    "ControlWord",
    "CycleFrame",
    "DriveCommand",
    "DriveFeedback",
    "DriveState",
    "DriveTiming",
    "ErrorCode",
    "Frame",
    "FrameBatch",
    "FrameType",
    "HealthFrame",
    "HealthStatus",
    "KnotFrame",
    "ProtocolError",
    "RecordColumns",
    "RecordTable",
    "Setpoint",
    "StatusWord",
    "WarnWord",
    "checked_record_payload",
    "decode_any",
    "decode_frames",
    "decode_record",
    "decode_record_table",
    "drive_state_name",
    "encode_all",
    "record_payloads",
]

SCHEMA_VERSION = 1
"""Bumped on any incompatible change of a frame layout; decoders accept exactly this version."""

MAX_FRAME_BYTES = 65536
"""Largest payload a decoder looks at; every rc-hil frame is far smaller."""

MAX_BATCH_FRAMES = 256
"""Most frames one :class:`FrameBatch`, and most rows one :class:`RecordColumns`, carries (a publisher
sends a batch well before this)."""

_MAX_STR_LEN = 1024
MAX_TEXT_LEN = _MAX_STR_LEN
"""Longest text field of a frame (a message, a name)."""
_MAX_MAP_LEN = 256
_MAX_KEY_LEN = 128
_MAX_DOCUMENT_LEN = 32768  # a JSON document in a control frame (a service's configuration)
MAX_DOCUMENT_LEN = _MAX_DOCUMENT_LEN
"""Longest JSON document field of a control frame."""
_MAX_COLUMNS = 32

U16_MAX = 0xFFFF
U32_MAX = 0xFFFF_FFFF
U64_MAX = 0xFFFF_FFFF_FFFF_FFFF
I32_MIN = -(2**31)
I32_MAX = 2**31 - 1


class ProtocolError(ValueError):
    """A frame that cannot be encoded or decoded; the message names the offending field."""


class FrameType(IntEnum):
    """Frame type tag, the second element of every encoded frame."""

    DRIVE_FEEDBACK = 1
    DRIVE_COMMAND = 2
    SETPOINT = 3
    KNOT = 4
    CYCLE = 5
    HEALTH = 6
    FRAME_BATCH = 7
    RECORD_COLUMNS = 8
    DRIVE_TIMING = 9
    CONTROL_REQUEST = 10
    CONTROL_REPLY = 11
    COMMAND_EVENT = 12


class ControlWord(IntFlag):
    """Bits of the drive control word (LinMot MC control word layout, bit 0 first).

    ``QUICK_STOP_N``, ``ABORT_N`` and ``FREEZE_N`` are active low: the bit must be *set* for normal
    operation, clearing it requests the quick stop / abort / freeze.
    """

    SWITCH_ON = 1 << 0
    VOLTAGE_ENABLE = 1 << 1
    QUICK_STOP_N = 1 << 2
    ENABLE_OPERATION = 1 << 3
    ABORT_N = 1 << 4
    FREEZE_N = 1 << 5
    GO_TO_POSITION = 1 << 6
    ERROR_ACKNOWLEDGE = 1 << 7
    JOG_MOVE_POSITIVE = 1 << 8
    JOG_MOVE_NEGATIVE = 1 << 9
    SPECIAL_MODE = 1 << 10
    HOME = 1 << 11
    CLEARANCE_CHECK = 1 << 12
    GO_TO_INITIAL_POSITION = 1 << 13
    PHASE_SEARCH = 1 << 15

    @classmethod
    def operate(cls) -> ControlWord:
        """The word a controller sends in normal operation: switched on, enabled, no stop requested."""
        return (
            cls.SWITCH_ON
            | cls.VOLTAGE_ENABLE
            | cls.QUICK_STOP_N
            | cls.ENABLE_OPERATION
            | cls.ABORT_N
            | cls.FREEZE_N
        )


class StatusWord(IntFlag):
    """Bits of the drive status word (LinMot status word layout, bit 0 first)."""

    OPERATION_ENABLED = 1 << 0
    SWITCH_ON_ACTIVE = 1 << 1
    ENABLE_OPERATION = 1 << 2
    ERROR = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP_N = 1 << 5
    SWITCH_ON_LOCKED = 1 << 6
    WARNING = 1 << 7
    EVENT_HANDLER_ACTIVE = 1 << 8
    SPECIAL_MOTION_ACTIVE = 1 << 9
    IN_TARGET_POSITION = 1 << 10
    HOMED = 1 << 11
    FATAL_ERROR = 1 << 12
    MOTION_ACTIVE = 1 << 13
    RANGE_INDICATOR_1 = 1 << 14
    RANGE_INDICATOR_2 = 1 << 15


class DriveState(IntEnum):
    """Main state of the drive state machine (LinMot state-var high byte numbering)."""

    NOT_READY = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SETUP_ERROR = 3
    ERROR = 4
    HW_TESTS = 5
    READY_TO_OPERATE = 6
    OPERATION_ENABLED = 8
    HOMING = 9
    CLEARANCE_CHECK = 10
    GOING_TO_INITIAL_POSITION = 11
    ABORTING = 12
    FREEZING = 13
    QUICK_STOP = 14
    GOING_TO_POSITION = 15
    JOG_POSITIVE = 16
    JOG_NEGATIVE = 17
    LINEARIZING = 18
    PHASE_SEARCH = 19
    SPECIAL_MODE = 20
    BRAKE_DELAY = 21


def drive_state_name(state: int) -> str:
    """The :class:`DriveState` name of ``state``, or its number when it is none (for messages)."""
    try:
        return DriveState(state).name
    except ValueError:
        return str(state)


class ErrorCode(IntEnum):
    """Error codes the emulator (and ``DRIVE_LINK_LOST``: the drive bridge) raises.

    A real drive reports many more codes; the wire field is any u16 and a bridge passes the drive's code
    through, so decoders do not restrict ``error_code`` to these members.
    """

    NONE = 0x0000
    COMMAND_WATCHDOG = 0x0001
    POSITION_OUT_OF_STROKE = 0x0002
    OVER_CURRENT_I2T = 0x0003
    POSITION_LAG = 0x0004
    SUPPLY_UNDERVOLTAGE = 0x0005
    INVALID_COMMAND = 0x0006
    DRIVE_LINK_LOST = 0xB001
    """Raised by a drive bridge, not a drive: the drive stopped answering on its field bus."""


class WarnWord(IntFlag):
    """Bits of the drive warn word (LinMot warn word layout, bit 0 first)."""

    MOTOR_HOT_SENSOR = 1 << 0
    I2T_WARNING = 1 << 1
    SUPPLY_VOLTAGE_LOW = 1 << 2
    SUPPLY_VOLTAGE_HIGH = 1 << 3
    POSITION_LAG = 1 << 4
    DRIVE_HOT = 1 << 6
    NOT_HOMED = 1 << 7
    COMMAND_WATCHDOG = 1 << 8


class HealthStatus(StrEnum):
    """Values of :attr:`HealthFrame.status`."""

    STARTING = "starting"
    RUNNING = "running"
    UNSTABLE = "unstable"
    FAULTED = "faulted"
    STOPPING = "stopping"


# ---------------------------------------------------------------------------------------------------------
# Field rules. Each wire type below is an Annotated alias: msgspec's constraint (checked in C) and a _Rule
# (the Python wording of the same rule, numpy normalisation, the record column dtype).
_INT, _OPT_INT, _FLOAT, _BOOL, _STR, _ENUM, _COUNTERS, _FIGURES, _BLOBS = range(9)


@dataclass(frozen=True, slots=True)
class _Rule:
    """One field's rule as Python applies it; ``dtype`` is its column in a :class:`RecordColumns`."""

    kind: int
    lo: int = 0
    hi: int = 0
    choices: frozenset[Any] | None = None
    dtype: str | None = None
    noun: str = "frames"


_FINITE = msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)  # also refuses NaN (not NaN >= ge)
_DRIVE_STATES = frozenset(int(s) for s in DriveState)
_HEALTH_STATUSES = frozenset(s.value for s in HealthStatus)

_U16 = Annotated[int, msgspec.Meta(ge=0, le=U16_MAX), _Rule(_INT, 0, U16_MAX, dtype="<u2")]
_U32 = Annotated[int, msgspec.Meta(ge=0, le=U32_MAX), _Rule(_INT, 0, U32_MAX, dtype="<u4")]
# msgspec's integer bounds must fit an int64; msgpack has no integer above U64_MAX, so ge=0 is the whole rule.
_U64 = Annotated[int, msgspec.Meta(ge=0), _Rule(_INT, 0, U64_MAX, dtype="<u8")]
_I32 = Annotated[int, msgspec.Meta(ge=I32_MIN, le=I32_MAX), _Rule(_INT, I32_MIN, I32_MAX, dtype="<i4")]
_OPT_I32 = Annotated[
    Annotated[int, msgspec.Meta(ge=I32_MIN, le=I32_MAX)] | None,
    _Rule(_OPT_INT, I32_MIN, I32_MAX, dtype="<i4"),
]
_INDEX_OR_NONE = Annotated[int, msgspec.Meta(ge=-1, le=I32_MAX), _Rule(_INT, -1, I32_MAX, dtype="<i4")]
_F64 = Annotated[float, _FINITE, _Rule(_FLOAT, dtype="<f8")]
_BOOL_FIELD = Annotated[bool, _Rule(_BOOL, dtype="|u1")]
_TEXT = Annotated[str, msgspec.Meta(max_length=_MAX_STR_LEN), _Rule(_STR, 0, _MAX_STR_LEN)]
_DOCUMENT = Annotated[str, msgspec.Meta(max_length=_MAX_DOCUMENT_LEN), _Rule(_STR, 0, _MAX_DOCUMENT_LEN)]
_STATE = Annotated[
    Literal[tuple(sorted(_DRIVE_STATES))],  # type: ignore[valid-type]
    _Rule(_ENUM, 0, U16_MAX, _DRIVE_STATES, dtype="<u2"),
]
_STATUS = Annotated[
    Literal[tuple(s.value for s in HealthStatus)],  # type: ignore[valid-type]
    _Rule(_STR, 0, _MAX_STR_LEN, _HEALTH_STATUSES),
]
_KEY = Annotated[str, msgspec.Meta(min_length=1, max_length=_MAX_KEY_LEN)]
_COUNTER_MAP = Annotated[
    dict[_KEY, Annotated[int, msgspec.Meta(ge=0)]],
    msgspec.Meta(max_length=_MAX_MAP_LEN),
    _Rule(_COUNTERS, 0, U64_MAX),
]
_FIGURE_MAP = Annotated[
    dict[_KEY, Annotated[float, _FINITE]], msgspec.Meta(max_length=_MAX_MAP_LEN), _Rule(_FIGURES)
]
_BLOBS_FIELD = Annotated[
    tuple[bytes, ...],
    msgspec.Meta(min_length=1, max_length=MAX_BATCH_FRAMES),
    _Rule(_BLOBS, 1, MAX_BATCH_FRAMES),
]
_ROW_TYPE = Annotated[int, msgspec.Meta(ge=0, le=0x7F), _Rule(_INT, 0, 0x7F)]
_ROWS = Annotated[int, msgspec.Meta(ge=1, le=MAX_BATCH_FRAMES), _Rule(_INT, 1, MAX_BATCH_FRAMES)]
_COLUMN_BLOBS = Annotated[
    tuple[bytes, ...],
    msgspec.Meta(min_length=1, max_length=_MAX_COLUMNS),
    _Rule(_BLOBS, 1, _MAX_COLUMNS, noun="columns"),
]


def _fail(cls_name: str, name: str, message: str, value: object) -> ProtocolError:
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return ProtocolError(f"{cls_name}.{name}: {message}, got {type(value).__name__} {text}")


def _as_int(cls_name: str, name: str, value: object) -> int:
    """Normalise an integer-like value (numpy integers); reject bool, float and everything else."""
    if isinstance(value, bool | float):
        raise _fail(cls_name, name, "expected an integer", value)
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise _fail(cls_name, name, "expected an integer", value) from None


def _as_float(cls_name: str, name: str, value: object) -> float:
    """Normalise a real number (int, numpy floats) to float; reject bool and everything else."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _fail(cls_name, name, "expected a float", value)
    return float(value)


def _check_field(cls_name: str, name: str, rule: _Rule, value: object) -> Any:
    """The complete rule for one field: return ``value`` normalised, or raise ProtocolError naming it."""
    kind, lo, hi, choices = rule.kind, rule.lo, rule.hi, rule.choices
    if kind in (_INT, _ENUM) or (kind == _OPT_INT and value is not None):
        if type(value) is not int:
            value = _as_int(cls_name, name, value)
        if value < lo or value > hi:  # type: ignore[operator]
            raise _fail(cls_name, name, f"expected an integer in [{lo}, {hi}]", value)
        if kind == _ENUM and value not in choices:  # type: ignore[operator]
            raise _fail(cls_name, name, "not a known value", value)
        return value
    if kind == _FLOAT:
        if type(value) is not float:
            value = _as_float(cls_name, name, value)
        if not math.isfinite(value):  # type: ignore[arg-type]
            raise _fail(cls_name, name, "expected a finite float", value)
        return value
    if kind == _BOOL:
        if type(value) is not bool:
            raise _fail(cls_name, name, "expected a bool", value)
        return value
    if kind == _STR:
        if type(value) is not str:
            if not isinstance(value, str):
                raise _fail(cls_name, name, "expected a string", value)
            value = str(value.value) if isinstance(value, StrEnum) else str.__str__(value)
        if len(value) > hi:
            raise _fail(cls_name, name, f"expected at most {hi} characters", len(value))
        if choices is not None and value not in choices:
            raise _fail(cls_name, name, f"expected one of {sorted(choices)}", value)
        return value
    if kind in (_COUNTERS, _FIGURES):
        if not isinstance(value, Mapping):
            raise _fail(cls_name, name, "expected a map", value)
        if len(value) > _MAX_MAP_LEN:
            raise _fail(cls_name, name, f"expected at most {_MAX_MAP_LEN} entries", len(value))
        clean: dict[str, int | float] = {}
        entry_rule = _Rule(_INT, lo, hi) if kind == _COUNTERS else _Rule(_FLOAT)
        for key, item in value.items():
            if type(key) is not str or not key or len(key) > _MAX_KEY_LEN:
                raise _fail(
                    cls_name,
                    name,
                    f"map keys must be non-empty strings of at most {_MAX_KEY_LEN} characters",
                    key,
                )
            clean[key] = _check_field(cls_name, f"{name}[{key!r}]", entry_rule, item)
        return clean
    if kind == _BLOBS:
        if not isinstance(value, list | tuple):
            raise _fail(cls_name, name, f"expected an array of {rule.noun}", value)
        if not lo <= len(value) <= hi:
            raise _fail(cls_name, name, f"expected {lo} to {hi} {rule.noun}", len(value))
        for i, item in enumerate(value):
            if type(item) is not bytes:
                raise _fail(cls_name, f"{name}[{i}]", "expected bytes", item)
        return tuple(value)
    return value  # _OPT_INT holding None: the marked "absent" value


# ---------------------------------------------------------------------------------------------------------
# The codec.
F = TypeVar("F", bound="Frame")

_ENCODE = msgspec.msgpack.Encoder().encode
_UNTYPED = msgspec.msgpack.Decoder()
_FIXARRAY = 0x90
_CONVERT_ERRORS = (msgspec.ValidationError, TypeError, OverflowError)


class Frame(msgspec.Struct, array_like=True, frozen=True, forbid_unknown_fields=True, gc=False):
    """Base of every frame: msgpack encoding, typed decoding, the rules of its fields.

    ``gc=False``: frames hold numbers, strings, bytes and (health) maps of them, never a reference back to
    an object that could hold the frame, so the cyclic garbage collector need not track them.
    """

    frame_type: ClassVar[FrameType]
    _rules: ClassVar[tuple[tuple[str, _Rule], ...]]
    _tag: ClassVar[int]
    _wire_head: ClassVar[int]  # first byte of a canonical encoding: fixarray of 2 + field count
    _encode_head: ClassVar[bytes]  # that byte and the version byte, in front of msgspec's [tag, fields]
    _body_head: ClassVar[bytes]  # msgspec's own fixarray header of [tag, fields]
    _fast: ClassVar[Callable[[bytes], Any]]  # msgspec's typed decode of [tag, fields] (+ a record's check)

    def encode(self) -> bytes:
        """Check, normalise and encode as ``[SCHEMA_VERSION, frame_type, *fields]`` in msgpack.

        Raises
        ------
        ProtocolError
            If a field breaks its rule (the message names it): out of range, not finite, wrong type.
        """
        return _wire(_normalised(self))

    def encode_checked(self) -> bytes:
        """:meth:`encode` of a frame its builder kept within its fields' rules by construction (ints in
        range, clamped currents): the same bytes, without checking each field again (~0.9 of 1.2 us).

        For the control path's own frames only (the emulator's feedback, a core's command). The reader's
        :meth:`decode` still checks every field, so a frame that broke a rule is refused there.
        """
        return _wire(self)

    @classmethod
    def decode(cls: type[F], data: bytes) -> F:
        """Decode bytes produced by :meth:`encode`.

        Raises
        ------
        ProtocolError
            On any malformed input: not msgpack, wrong version or tag, missing or extra fields, a field of
            the wrong type, out of range, or not finite. Never any other exception.
        """
        if (
            type(data) is bytes
            and 2 < len(data) <= MAX_FRAME_BYTES
            and data[0] == cls._wire_head
            and data[1] == SCHEMA_VERSION
        ):
            try:
                return cls._fast(cls._body_head + data[2:])  # type: ignore[no-any-return]
            except Exception:  # refused (msgspec's errors, a record's column check): named below
                pass
        return _decode_slowly(data, cls)


def _normalised(frame: F) -> F:
    """``frame`` with every field checked and normalised (a new struct), or ProtocolError naming the field."""
    cls = type(frame)
    values = astuple(frame)
    try:
        return msgspec.convert((cls._tag, *values), cls)
    except _CONVERT_ERRORS:  # numpy scalars, or a broken rule: the rules normalise or name it
        return _build(cls, _check_values(cls, values))


def _wire(frame: Frame) -> bytes:
    """The wire bytes of a checked frame: our header and version, then msgspec's ``[tag, *fields]``."""
    cls = type(frame)
    try:
        body = _ENCODE(frame)
    except OverflowError:  # an integer above U64_MAX (msgspec's u64 bound is only ge=0): name the field
        _check_values(cls, astuple(frame))
        raise
    return cls._encode_head + body[1:]


def encode_all(frames: Sequence[Frame]) -> list[bytes]:
    """:meth:`Frame.encode` of each frame, the same bytes, with the rules of frames of one type checked
    by one msgspec conversion of them all (a batch of set-points: one C call, not two Python calls a frame).

    Raises
    ------
    ProtocolError
        As :meth:`Frame.encode` of the first frame that breaks a rule (any refusal of the whole goes
        through it frame by frame, which names the field).
    """
    if not frames:
        return []
    cls = type(frames[0])
    if len(set(map(type, frames))) != 1:  # one conversion needs one type
        return [frame.encode() for frame in frames]
    target = _LIST_TYPES.get(cls)
    if target is None:
        target = _LIST_TYPES[cls] = list[cls]  # type: ignore[valid-type]
    tag = cls._tag
    try:
        checked = msgspec.convert([(tag, *astuple(frame)) for frame in frames], target)
    except _CONVERT_ERRORS:  # numpy scalars, or a broken rule: encode() normalises or names it
        return [frame.encode() for frame in frames]
    head = cls._encode_head
    try:
        return [head + _ENCODE(frame)[1:] for frame in checked]
    except OverflowError:  # an integer above U64_MAX: encode() names the field
        return [frame.encode() for frame in frames]


_LIST_TYPES: dict[type[Frame], Any] = {}


def _check_values(cls: type[Frame], values: Sequence[Any]) -> tuple[Any, ...]:
    name = cls.__name__
    return tuple(
        _check_field(name, field, rule, v) for (field, rule), v in zip(cls._rules, values, strict=True)
    )


def _build(cls: type[F], values: tuple[Any, ...]) -> F:
    """The frame of values that passed the rules (msgspec converts them once more, as the decoder would)."""
    try:
        frame = msgspec.convert((cls._tag, *values), cls)
    except msgspec.ValidationError as exc:  # the rules and msgspec's constraints disagree: say where
        raise ProtocolError(f"{cls.__name__}: {_where(cls, str(exc))}") from None
    if cls is RecordColumns:
        frame.table()  # type: ignore[attr-defined]
    return frame


def _where(cls: type[Frame], message: str) -> str:
    """msgspec's message with its ``$[i]`` path (i = 0 is the tag) replaced by the field name."""
    marker = "`$["
    start = message.find(marker)
    if start >= 0:
        end = message.find("]", start)
        index = message[start + len(marker) : end]
        if index.isdigit() and 0 < int(index) <= len(cls._rules):
            return f"{cls._rules[int(index) - 1][0]}: {message}"
    return message


def _unpack(data: object) -> list[Any]:
    """msgpack bytes -> the element list, checking size, array shape and schema version."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"frame: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_FRAME_BYTES:
        raise ProtocolError(f"frame: {len(data)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
    try:
        obj = _UNTYPED.decode(data)
    except Exception as exc:  # corrupt input: truncated, invalid bytes, nested too deep; all mean the same
        raise ProtocolError(f"frame: not a valid msgpack message ({type(exc).__name__}: {exc})") from None
    if type(obj) is not list:
        raise ProtocolError(f"frame: expected a msgpack array, got {type(obj).__name__}")
    if len(obj) < 2:
        raise ProtocolError("frame: expected [schema_version, frame_type, ...], got fewer than 2 elements")
    version = obj[0]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise ProtocolError(f"schema_version: expected {SCHEMA_VERSION}, got {version!r}")
    return obj


def _decode_slowly(data: object, expected: type[F] | None) -> F:
    """Decode without the fast path: the refusal names what is wrong, a valid frame is built."""
    obj = _unpack(data)
    tag = obj[1]
    if expected is not None:
        if type(tag) is not int or tag != expected._tag:
            raise ProtocolError(f"frame_type: expected {expected._tag} ({expected.__name__}), got {tag!r}")
        cls: type[Frame] = expected
    else:
        found = _BY_TAG.get(tag) if type(tag) is int else None
        if found is None:
            raise ProtocolError(f"frame_type: unknown frame type tag {tag!r}")
        cls = found
    rules = cls._rules
    got = len(obj) - 2
    if got < len(rules):
        raise ProtocolError(
            f"{cls.__name__}.{rules[got][0]}: missing field ({got} of {len(rules)} fields present)"
        )
    if got > len(rules):
        raise ProtocolError(f"{cls.__name__}: {got - len(rules)} unexpected extra field(s)")
    return _build(cls, _check_values(cls, obj[2:]))  # type: ignore[return-value]


def _peek_tag(data: object) -> tuple[int | None, object]:
    """The type tag of a frame (``None`` if it is not an integer) and the tag as found, for messages."""
    if (
        type(data) is bytes
        and 2 < len(data) <= MAX_FRAME_BYTES
        and _FIXARRAY + 2 <= data[0] <= _FIXARRAY + 15
        and data[1] == SCHEMA_VERSION
        and data[2] < 0x80
    ):
        return data[2], data[2]
    tag = _unpack(data)[1]
    return (tag if type(tag) is int else None), tag


_BY_TAG: dict[int, type[Frame]] = {}


def _frame(frame_type: FrameType) -> Callable[[type[F]], type[F]]:
    """Class decorator: attach the tag, the rules, the header bytes and the typed decoder of a frame."""

    def attach(cls: type[F]) -> type[F]:
        tag = int(frame_type)
        if cls.__struct_config__.tag != tag:
            raise TypeError(f"{cls.__name__}: msgspec tag {cls.__struct_config__.tag!r} is not {tag}")
        hints = get_type_hints(cls, include_extras=True)
        rules = []
        for name in cls.__struct_fields__:
            found = [m for m in getattr(hints[name], "__metadata__", ()) if isinstance(m, _Rule)]
            if not found:
                raise TypeError(f"{cls.__name__}.{name}: its type carries no _Rule")
            rules.append((name, found[-1]))
        fields = len(rules)
        if fields + 2 > 15:
            raise TypeError(f"{cls.__name__}: more than 13 fields do not fit a fixarray header")
        cls.frame_type = frame_type
        cls._rules = tuple(rules)
        cls._tag = tag
        cls._wire_head = _FIXARRAY + fields + 2
        cls._encode_head = bytes((_FIXARRAY + fields + 2, SCHEMA_VERSION))
        cls._body_head = bytes((_FIXARRAY + fields + 1,))
        cls._fast = staticmethod(msgspec.msgpack.Decoder(cls).decode)
        _BY_TAG[tag] = cls
        return cls

    return attach


@_frame(FrameType.DRIVE_FEEDBACK)
class DriveFeedback(Frame, tag=int(FrameType.DRIVE_FEEDBACK)):
    """Cyclic drive -> controller process data of one sample (one per axis per Ts).

    ``seq`` is the sample index k; ``timestamp_ns`` the drive's sample time stamp; ``position_counts`` the
    actual position in encoder counts (convert with :class:`protocols.EncoderScale`).
    """

    seq: _U32
    timestamp_ns: _U64
    status_word: _U16
    state: _STATE
    warn_word: _U16
    error_code: _U16
    position_counts: _I32
    current_ma: _I32
    demand_current_ma: _I32


@_frame(FrameType.DRIVE_COMMAND)
class DriveCommand(Frame, tag=int(FrameType.DRIVE_COMMAND)):
    """Cyclic controller -> drive process data answering feedback ``seq``.

    ``demand_position_counts`` is ``None`` except in position-stream mode.
    """

    seq: _U32
    control_word: _U16
    demand_current_ma: _I32
    demand_position_counts: _OPT_I32 = None


@_frame(FrameType.SETPOINT)
class Setpoint(Frame, tag=int(FrameType.SETPOINT)):
    """Trajectory set-point for sample ``sample`` (published at least one sample ahead, alone or in a
    :class:`FrameBatch`)."""

    sample: _U32
    position_m: _F64
    velocity_m_s: _F64
    cycle: _U32
    rc_active: _BOOL_FIELD


@_frame(FrameType.KNOT)
class KnotFrame(Frame, tag=int(FrameType.KNOT)):
    """One frame per knot: via-point ``knot`` of ``cycle`` reached at ``sample``, and the RC update.

    ``updated_index`` is the control point updated at this knot (-1 if none).
    """

    cycle: _U32
    knot: _U32
    sample: _U32
    target_m: _F64
    measured_m: _F64
    error_m: _F64
    updated_index: _INDEX_OR_NONE
    control_point_before_m: _F64
    control_point_after_m: _F64
    rc_active: _BOOL_FIELD


@_frame(FrameType.CYCLE)
class CycleFrame(Frame, tag=int(FrameType.CYCLE)):
    """One frame per trajectory period: via-point and inter-sample errors; ``reason`` is "" when stable."""

    cycle: _U32
    via_error_max_m: _F64
    via_error_rms_m: _F64
    intersample_error_max_m: _F64
    rc_active: _BOOL_FIELD
    stable: _BOOL_FIELD
    reason: _TEXT


@_frame(FrameType.HEALTH)
class HealthFrame(Frame, tag=int(FrameType.HEALTH)):
    """Periodic status of one service: counters (non-negative ints) and figures (finite floats)."""

    service: _TEXT
    pid: _U32
    timestamp_ns: _U64
    status: _STATUS
    counters: _COUNTER_MAP
    figures: _FIGURE_MAP


@_frame(FrameType.DRIVE_TIMING)
class DriveTiming(Frame, tag=int(FrameType.DRIVE_TIMING)):
    """One cycle of a drive's schedule, for the recording (``hil/{rig}/record/drive/{axis}/timing``).

    Sample ``seq`` started ``lateness_ns`` after its deadline (the wake-up lateness: a stall shows as a
    run of large values); ``missed``: no command answering sample ``seq - 1`` was there at the cycle
    boundary; ``late``: commands that came in this cycle for an earlier sample (they missed their slot).
    """

    seq: _U32
    lateness_ns: _U32
    missed: _BOOL_FIELD
    late: _U16


@_frame(FrameType.CONTROL_REQUEST)
class ControlRequest(Frame, tag=int(FrameType.CONTROL_REQUEST)):
    """A live command to one service: the payload of a Zenoh query on ``hil/{rig}/service/{name}/control``.

    ``args_json`` is a JSON object of the command's arguments (``"{}"`` for none): the service that owns
    the command checks them (:mod:`protocols.control`). ``operator`` says who sent it (user, host, pid).
    """

    command: _TEXT
    args_json: _DOCUMENT
    operator: _TEXT


@_frame(FrameType.CONTROL_REPLY)
class ControlReply(Frame, tag=int(FrameType.CONTROL_REPLY)):
    """A service's answer to a :class:`ControlRequest`.

    ``taken``: whether the command was accepted; ``message`` says what it does or what is wrong.
    ``effective_cycle`` / ``effective_sample``: the trajectory period or feedback sample at which it takes
    (or took) effect, -1 where that does not apply. ``data_json``: a JSON object of what was asked for
    (configuration, counters), ``"{}"`` otherwise.
    """

    service: _TEXT
    command: _TEXT
    taken: _BOOL_FIELD
    message: _TEXT
    effective_cycle: _INDEX_OR_NONE
    effective_sample: _INDEX_OR_NONE
    data_json: _DOCUMENT


@_frame(FrameType.COMMAND_EVENT)
class CommandEvent(Frame, tag=int(FrameType.COMMAND_EVENT)):
    """An accepted live command, published by the service that took it (``hil/{rig}/service/{name}/event``)
    for the recording: what, from whom, and the cycle / sample at which it takes effect (-1: at once)."""

    service: _TEXT
    command: _TEXT
    args_json: _DOCUMENT
    operator: _TEXT
    effective_cycle: _INDEX_OR_NONE
    effective_sample: _INDEX_OR_NONE
    message: _TEXT


@_frame(FrameType.FRAME_BATCH)
class FrameBatch(Frame, tag=int(FrameType.FRAME_BATCH)):
    """Frames of one key sent together, in order, each as it was encoded.

    Two uses: the set-point key carries the trajectory's set-points, computed ahead, a batch at a time
    (:func:`decode_frames`); and a record key (:meth:`protocols.keys.RigKeys.record`) carries, in a
    FrameBatch instead of a :class:`RecordColumns`, payloads its publisher sent that are not frames of a
    columnar type (a bad payload is recorded as it was sent, so the monitor refuses it on the control key).
    The inner frames are not decoded here.
    """

    frames: _BLOBS_FIELD


# ---------------------------------------------------------------------------------------------------------
# Record batches as columns.


@dataclass(frozen=True, slots=True)
class _Column:
    """One column of a row type: the field it holds, its dtype, and whether it is an Optional's mask."""

    name: str
    index: int
    rule: _Rule
    dtype: np.dtype[Any]
    mask: bool
    members: np.ndarray | None  # enums: bool table indexed by value, True for a member
    in_range: bool  # integers: the dtype holds exactly the wire range, nothing to check


def _layout(cls: type[Frame]) -> tuple[_Column, ...] | None:
    """The columns of ``cls`` rows in a RecordColumns (field order; an Optional adds its mask after its
    values), or None if a field has no column dtype (strings, maps, blobs)."""
    columns = []
    for index, (name, rule) in enumerate(cls._rules):
        if rule.dtype is None:
            return None
        dtype = np.dtype(rule.dtype)
        members = None
        in_range = False
        if rule.kind == _ENUM:
            if dtype.itemsize > 2:  # a table by value only for u8 / u16 enums (the drive state)
                raise TypeError(f"{cls.__name__}.{name}: an enum column wider than 16 bits")
            members = np.zeros(np.iinfo(dtype).max + 1, dtype=bool)
            members[sorted(rule.choices or ())] = True
        elif rule.kind in (_INT, _OPT_INT):
            in_range = (rule.lo, rule.hi) == (np.iinfo(dtype).min, np.iinfo(dtype).max)
        columns.append(_Column(name, index, rule, dtype, False, members, in_range))
        if rule.kind == _OPT_INT:
            flag = _Rule(_BOOL, dtype="|u1")
            columns.append(_Column(f"{name}_present", index, flag, np.dtype("|u1"), True, None, False))
    return tuple(columns)


_isfinite, _min, _max, _all = np.isfinite, np.minimum.reduce, np.maximum.reduce, np.logical_and.reduce


def _check_column(column: _Column, blob: object, rows: int) -> np.ndarray:
    """The column ``blob`` as a read-only array of ``rows`` values, checked against the field's rule."""
    where = f"RecordColumns.columns[{column.name}]"
    if type(blob) is not bytes:
        raise ProtocolError(f"{where}: expected bytes, got {type(blob).__name__}")
    size = rows * column.dtype.itemsize
    if len(blob) != size:
        raise ProtocolError(
            f"{where}: expected {size} bytes ({rows} rows of {column.dtype.str}), got {len(blob)}"
        )
    values = np.frombuffer(blob, dtype=column.dtype)
    rule = column.rule
    # A good column passes with one or two reductions in C (a batch's columns are checked on every read
    # of it); a bad one takes the element-wise check that names its row.
    kind = rule.kind
    if kind == _FLOAT:
        if _all(_isfinite(values)):
            return values
        bad = ~np.isfinite(values)
        message = "expected a finite float"
    elif kind == _BOOL:
        if _max(values) <= 1:
            return values.view(np.bool_)
        bad = values > 1
        message = "expected 0 or 1"
    elif kind == _ENUM:
        if _all(column.members[values]):  # type: ignore[index]
            return values
        bad = ~column.members[values]  # type: ignore[index]
        message = "not a known value"
    elif not column.in_range:
        if rule.lo <= _min(values) and _max(values) <= rule.hi:
            return values
        bad = (values < rule.lo) | (values > rule.hi)
        message = f"expected an integer in [{rule.lo}, {rule.hi}]"
    else:
        return values  # the dtype is the wire range exactly
    row = int(np.flatnonzero(bad)[0])  # the quick check failed: a bad row exists
    raise ProtocolError(f"{where}: row {row}: {message}, got {values[row].item()!r}")


@dataclass(frozen=True, slots=True, eq=False)
class RecordTable:
    """A :class:`RecordColumns` as checked numpy columns (read-only views of the payload).

    Attributes
    ----------
    frame_type
        The frame class of the rows.
    rows
        Row count.
    columns
        Field name -> ``(rows,)`` array of the field's wire dtype (``<u4``, ``<f8``, ...; bool fields as
        ``bool``). An Optional field gives two: its values (0 where absent) and ``{name}_present`` (bool).
    """

    frame_type: type[Frame]
    rows: int
    columns: dict[str, np.ndarray]

    def frames(self, start: int = 0) -> list[Frame]:
        """Rows ``start:`` as frames, with Python values (the slow path of a reader)."""
        values: list[list[Any]] = []
        for name, rule in self.frame_type._rules:
            column = self.columns[name][start:].tolist()
            if rule.kind == _OPT_INT:
                present = self.columns[f"{name}_present"][start:].tolist()
                column = [v if p else None for v, p in zip(column, present, strict=True)]
            values.append(column)
        return [self.frame_type(*row) for row in zip(*values, strict=True)]


@_frame(FrameType.RECORD_COLUMNS)
class RecordColumns(Frame, tag=int(FrameType.RECORD_COLUMNS)):
    """Frames one publisher sent on a control key, as columns: the record copy on its record key.

    ``row_type`` is the :class:`FrameType` of the rows (a frame whose fields all have a column: feedback,
    command, set-point, knot), ``rows`` their count (1..``MAX_BATCH_FRAMES``), and ``columns`` one msgpack
    bin per column, in the row type's field order: the packed little-endian array of that field, of dtype
    ``<u2`` (u16), ``<u4`` (u32), ``<u8`` (u64), ``<i4`` (i32), ``<f8`` (f64) or ``|u1`` (bool, 0 or 1).
    An Optional field (``DriveCommand.demand_position_counts``) is two columns: its values (``<i4``, 0
    where absent) and then ``{name}_present`` (``|u1``, 0 or 1).

    Decoding checks what the frames' own rules say, with a few numpy calls per column: the byte length is
    ``rows`` x the itemsize, integers within their range where the dtype is wider than it, floats finite,
    enums members, flags 0 or 1, values 0 where absent. A refusal names the column (and the first bad row).
    """

    row_type: _ROW_TYPE
    rows: _ROWS
    columns: _COLUMN_BLOBS

    @staticmethod
    def holds(frame_type: type[Frame]) -> bool:
        """Whether frames of ``frame_type`` can be the rows (every field has a column)."""
        return frame_type in _LAYOUTS

    @classmethod
    def from_rows(cls, frame_type: type[Frame], rows: Sequence[tuple[Any, ...]]) -> RecordColumns:
        """The columns of ``rows``: field values of ``frame_type`` frames in field order (``astuple``).

        The values are converted to the column dtypes as they are: give values a frame's ``encode()`` or
        ``decode()`` accepted (``numpy`` scalars are fine). :meth:`encode` checks the columns.

        Raises
        ------
        ProtocolError
            If ``frame_type`` has no column layout, ``rows`` is empty or too long, a row has the wrong
            length, or a value does not fit its column (the message names the column).
        """
        layout = _LAYOUTS.get(frame_type)
        if layout is None:
            raise ProtocolError(f"RecordColumns.row_type: {frame_type.__name__} frames have no column layout")
        if not 1 <= len(rows) <= MAX_BATCH_FRAMES:
            raise ProtocolError(f"RecordColumns.rows: expected 1 to {MAX_BATCH_FRAMES} rows, got {len(rows)}")
        width = len(frame_type._rules)
        if any(len(row) != width for row in rows):
            raise ProtocolError(
                f"RecordColumns.rows: every row of a {frame_type.__name__} has {width} values"
            )
        fields = list(zip(*rows, strict=True))
        blobs = []
        for column in layout:
            values: Sequence[Any] = fields[column.index]
            if column.mask:
                values = [v is not None for v in values]
            elif column.rule.kind == _OPT_INT:
                values = [0 if v is None else v for v in values]
            try:
                blobs.append(np.array(values, dtype=column.dtype).tobytes())
            except (TypeError, ValueError, OverflowError) as exc:
                raise ProtocolError(f"RecordColumns.columns[{column.name}]: {exc}") from None
        return cls(frame_type._tag, len(rows), tuple(blobs))

    @classmethod
    def from_frames(cls, frames: Sequence[Frame]) -> RecordColumns:
        """The columns of ``frames`` (all of one type), each checked as :meth:`Frame.encode` checks it."""
        if not frames:
            raise ProtocolError(f"RecordColumns.rows: expected 1 to {MAX_BATCH_FRAMES} rows, got 0")
        frame_type = type(frames[0])
        if any(type(f) is not frame_type for f in frames):
            raise ProtocolError("RecordColumns.row_type: frames of one type only")
        return cls.from_rows(frame_type, [astuple(_normalised(f)) for f in frames])

    def table(self) -> RecordTable:
        """The columns as checked numpy arrays.

        Raises
        ------
        ProtocolError
            If the row type has no layout, a column is missing, extra or of the wrong length, or a value
            breaks its field's rule (the message names the column).
        """
        row_type, rows, blobs = self.row_type, self.rows, self.columns
        cls = _BY_TAG.get(row_type) if type(row_type) is int else None
        layout = None if cls is None else _LAYOUTS.get(cls)
        if cls is None or layout is None:
            raise ProtocolError(
                f"RecordColumns.row_type: expected one of {sorted(c._tag for c in _LAYOUTS)} "
                f"(frames with a column layout), got {row_type!r}"
            )
        if type(rows) is not int or not 1 <= rows <= MAX_BATCH_FRAMES:
            raise ProtocolError(f"RecordColumns.rows: expected 1 to {MAX_BATCH_FRAMES}, got {rows!r}")
        if not isinstance(blobs, tuple) or len(blobs) != len(layout):
            names = ", ".join(c.name for c in layout)
            got = len(blobs) if isinstance(blobs, tuple) else blobs
            raise ProtocolError(f"RecordColumns.columns: expected {len(layout)} ({names}), got {got!r}")
        columns = {c.name: _check_column(c, blob, rows) for c, blob in zip(layout, blobs, strict=True)}
        for column in layout:
            if column.mask and not _all(columns[column.name]):  # all present: nothing to check
                name = column.name.removesuffix("_present")
                values, absent = columns[name], ~columns[column.name]
                if values[absent].any():
                    row = int(np.flatnonzero(absent & (values != 0))[0])
                    raise ProtocolError(
                        f"RecordColumns.columns[{name}]: row {row}: expected 0 where {column.name} is 0, "
                        f"got {values[row].item()!r}"
                    )
        return RecordTable(cls, rows, columns)

    def encode(self) -> bytes:
        """Check (fields, then every column) and encode; see :meth:`Frame.encode`."""
        frame = _normalised(self)
        frame.table()
        return _wire(frame)


def _decode_record_columns(body: bytes) -> RecordColumns:
    frame: RecordColumns = _RECORD_DECODER(body)
    frame.table()
    return frame


_RECORD_DECODER = RecordColumns._fast
RecordColumns._fast = staticmethod(_decode_record_columns)  # type: ignore[method-assign,assignment]
_LAYOUTS: dict[type[Frame], tuple[_Column, ...]] = {
    cls: layout for cls in _BY_TAG.values() if (layout := _layout(cls)) is not None
}
_FAST_DTYPES: dict[type[Frame], tuple[np.dtype[Any], Callable[[Frame], tuple[Any, ...]]]] = {}


# ---------------------------------------------------------------------------------------------------------
# Decoding helpers for readers of several frame types.


def decode_any(data: bytes) -> Frame:
    """Decode any rc-hil frame, dispatching on its type tag.

    Raises
    ------
    ProtocolError
        On malformed input or an unknown tag.
    """
    if type(data) is bytes and 2 < len(data) <= MAX_FRAME_BYTES and data[1] == SCHEMA_VERSION:
        cls = _BY_TAG.get(data[2])  # a tag below 0x80 is its own (fixint) byte
        if cls is not None and data[0] == cls._wire_head:
            try:
                return cls._fast(cls._body_head + data[2:])  # type: ignore[no-any-return]
            except Exception:  # refused: the slow path names the field
                pass
    return _decode_slowly(data, None)


def decode_frames(cls: type[F], data: bytes) -> list[F]:
    """Decode one ``cls`` frame, or a :class:`FrameBatch` of them, as a list.

    Raises
    ------
    ProtocolError
        If ``data`` is neither, or any frame of the batch is not a valid ``cls`` frame (the message
        names its index): the batch is refused as a whole, as one bad frame.
    """
    tag, found = _peek_tag(data)
    if tag == cls._tag:
        return [cls.decode(data)]
    if tag != FrameType.FRAME_BATCH:
        raise ProtocolError(
            f"frame_type: expected {cls._tag} ({cls.__name__}) or a FrameBatch of them, got {found!r}"
        )
    out: list[F] = []
    for i, inner in enumerate(FrameBatch.decode(data).frames):
        try:
            out.append(cls.decode(inner))
        except ProtocolError as exc:
            raise ProtocolError(f"FrameBatch.frames[{i}]: {exc}") from None
    return out


def decode_record_table(data: bytes) -> RecordTable:
    """Decode a :class:`RecordColumns` and return its checked columns (one check, not two).

    Raises
    ------
    ProtocolError
        If ``data`` is not a valid RecordColumns.
    """
    if (
        type(data) is bytes
        and 2 < len(data) <= MAX_FRAME_BYTES
        and data[0] == RecordColumns._wire_head
        and data[1] == SCHEMA_VERSION
    ):
        try:
            frame: RecordColumns = _RECORD_DECODER(RecordColumns._body_head + data[2:])
        except Exception:  # refused: the slow path names the field
            pass
        else:
            return frame.table()
    return _decode_slowly(data, RecordColumns).table()


def decode_record(cls: type[F], data: bytes) -> list[F]:
    """The ``cls`` frames of a record payload: a :class:`RecordColumns` of ``cls`` rows, or a
    :class:`FrameBatch` of encoded ``cls`` frames (refused as a whole if any of them is not one).

    Raises
    ------
    ProtocolError
        If ``data`` is neither, or holds frames of another type.
    """
    tag, found = _peek_tag(data)
    if tag == FrameType.FRAME_BATCH:
        return decode_frames(cls, data)
    if tag != FrameType.RECORD_COLUMNS:
        raise ProtocolError(
            f"frame_type: expected a RecordColumns or FrameBatch of {cls.__name__}, got {found!r}"
        )
    table = decode_record_table(data)
    if table.frame_type is not cls:
        raise ProtocolError(
            f"RecordColumns.row_type: expected {cls._tag} ({cls.__name__}), got {table.frame_type._tag} "
            f"({table.frame_type.__name__})"
        )
    return table.frames()  # type: ignore[return-value]


def _fast_layout(cls: type[Frame]) -> np.dtype[Any] | None:
    """One structured dtype for the rows of ``cls`` (an Optional's mask column right after its values)."""
    layout = _LAYOUTS.get(cls)
    if layout is None:
        return None
    return np.dtype([(c.name, c.dtype) for c in layout])


def _row_values(cls: type[Frame]) -> Callable[[Frame], tuple[Any, ...]]:
    """A frame's values in its column order: an Optional's value (0 where absent), then its mask."""
    optional = [i for i, (_, rule) in enumerate(cls._rules) if rule.kind == _OPT_INT]
    if not optional:
        return astuple
    only = optional[0] if len(optional) == 1 and optional[0] == len(cls._rules) - 1 else None

    def values(frame: Frame) -> tuple[Any, ...]:
        row = astuple(frame)
        if only is not None:  # the common shape: one Optional, last (DriveCommand)
            last = row[only]
            return (*row[:only], 0 if last is None else last, last is not None)
        out: list[Any] = []
        for i, value in enumerate(row):
            if i in optional:
                out += (0 if value is None else value, value is not None)
            else:
                out.append(value)
        return tuple(out)

    return values


def checked_record_payload(frames: Sequence[Frame]) -> bytes | None:
    """The :class:`RecordColumns` of frames that each passed :meth:`Frame.encode` (a publisher's
    ``put_frame``): all columns from one structured-array conversion and no second check of them (the
    reader checks every column on decode). None where the frames' type has no such layout, or the frames
    are not all of one type.

    At 2 kHz a publisher builds a batch every few milliseconds on its loop thread, right after a put:
    the checked path (a conversion per column, then the whole check again) took ~100-300 us there and,
    run at the emulator's real-time priority, kept the answering services off both cores for it.
    """
    cls = type(frames[0])
    fast = _FAST_DTYPES.get(cls)
    if fast is None or not 1 <= len(frames) <= MAX_BATCH_FRAMES:
        return None
    if any(type(frame) is not cls for frame in frames):
        return None  # frames of several types on one key: record_payloads cuts them into runs
    dtype, values = fast
    rows = np.array([values(frame) for frame in frames], dtype=dtype)
    blobs = tuple(rows[name].tobytes() for name in dtype.names)  # type: ignore[union-attr]
    return _wire(RecordColumns(cls._tag, len(frames), blobs))


def record_payloads(held: Sequence[Frame | bytes]) -> list[bytes]:
    """The record payloads of what a publisher held, in order: each run of frames of one columnar type as
    :class:`RecordColumns`, each run of anything else (bytes that are not such a frame) as a
    :class:`FrameBatch` of those bytes; at most ``MAX_BATCH_FRAMES`` rows or frames each.

    Frames are turned into columns as they are (:meth:`RecordColumns.from_rows`): hold frames that
    encoded.
    """
    out = []
    for kind, run in groupby(held, key=lambda item: type(item) if type(item) in _LAYOUTS else bytes):
        items = list(run)
        for start in range(0, len(items), MAX_BATCH_FRAMES):
            chunk = items[start : start + MAX_BATCH_FRAMES]
            if kind is bytes:
                blobs = tuple(item if type(item) is bytes else item.encode() for item in chunk)  # type: ignore[union-attr]
                out.append(FrameBatch(blobs).encode())
            else:
                out.append(RecordColumns.from_rows(kind, [astuple(frame) for frame in chunk]).encode())  # type: ignore[arg-type]
    return out


_FAST_DTYPES.update(
    {cls: (dtype, _row_values(cls)) for cls in _LAYOUTS if (dtype := _fast_layout(cls)) is not None}
)
