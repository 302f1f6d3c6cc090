"""Wire frames of rc-hil: frozen dataclasses encoded as compact msgpack arrays.

Every frame is encoded as ``[SCHEMA_VERSION, FrameType, field1, field2, ...]`` with the fields in the order
of docs/architecture.md. Decoding checks the version, the type tag, the field count, every field's type and
range, and raises only :class:`ProtocolError`, whose message names the field.

The drive frames mirror the cyclic process data of a LinMot drive (control word / status word / state /
warn word / error code, position in encoder counts, currents in mA) so that a bridge to a real drive maps
them one to one. Set-points and trajectory frames carry SI units as float64.

Validation runs in ``__post_init__``, so a frame built in code is held to the same rules as a decoded one:
integers within their wire range, floats finite, ``None`` only where the field is Optional. Integer-like
values (``numpy.int64``) are accepted for int fields and real numbers (``int``, ``numpy.float32``) for
float fields and normalised to ``int`` / ``float``; ``bool`` is never accepted as a number.
"""

from __future__ import annotations

import math
import numbers
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from enum import IntEnum, IntFlag, StrEnum
from typing import Any, ClassVar, TypeVar

import msgpack

__all__ = [
    "MAX_BATCH_FRAMES",
    "MAX_FRAME_BYTES",
    "SCHEMA_VERSION",
    "ControlWord",
    "CycleFrame",
    "DriveCommand",
    "DriveFeedback",
    "DriveState",
    "ErrorCode",
    "Frame",
    "FrameBatch",
    "FrameType",
    "HealthFrame",
    "HealthStatus",
    "KnotFrame",
    "ProtocolError",
    "Setpoint",
    "StatusWord",
    "WarnWord",
    "decode_any",
    "decode_frames",
]

SCHEMA_VERSION = 1
"""Bumped on any incompatible change of a frame layout; decoders accept exactly this version."""

MAX_FRAME_BYTES = 65536
"""Largest payload a decoder looks at; every rc-hil frame is far smaller."""

_MAX_STR_LEN = 1024
_MAX_MAP_LEN = 256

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
# Field kinds. A field's kind lives in its dataclass metadata as (kind, lo, hi); __post_init__ walks them.
_INT, _OPT_INT, _FLOAT, _BOOL, _STR, _ENUM, _COUNTERS, _FIGURES, _BLOBS = range(9)
#: Most frames one FrameBatch carries (a publisher sends a batch well before this).
MAX_BATCH_FRAMES = 256

_DRIVE_STATES = frozenset(int(s) for s in DriveState)
_HEALTH_STATUSES = frozenset(s.value for s in HealthStatus)


def _int(lo: int, hi: int, enum: frozenset[int] | None = None) -> Any:
    return field(metadata={"kind": (_INT if enum is None else _ENUM, lo, hi, enum)})


def _u16() -> Any:
    return _int(0, U16_MAX)


def _u32() -> Any:
    return _int(0, U32_MAX)


def _u64() -> Any:
    return _int(0, U64_MAX)


def _i32() -> Any:
    return _int(I32_MIN, I32_MAX)


def _opt_i32() -> Any:
    return field(default=None, metadata={"kind": (_OPT_INT, I32_MIN, I32_MAX, None)})


def _f64() -> Any:
    return field(metadata={"kind": (_FLOAT, 0, 0, None)})


def _bool() -> Any:
    return field(metadata={"kind": (_BOOL, 0, 0, None)})


def _str(choices: frozenset[str] | None = None) -> Any:
    return field(metadata={"kind": (_STR, 0, _MAX_STR_LEN, choices)})


def _fail(frame: object, name: str, message: str, value: object) -> ProtocolError:
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return ProtocolError(f"{type(frame).__name__}.{name}: {message}, got {type(value).__name__} {text}")


def _as_int(frame: object, name: str, value: object) -> int:
    """Normalise an integer-like value (numpy integers); reject bool, float and everything else."""
    if isinstance(value, bool | float):
        raise _fail(frame, name, "expected an integer", value)
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise _fail(frame, name, "expected an integer", value) from None


def _as_float(frame: object, name: str, value: object) -> float:
    """Normalise a real number (int, numpy floats) to float; reject bool and everything else."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _fail(frame, name, "expected a float", value)
    return float(value)


def _check_key(frame: object, name: str, key: object) -> None:
    if type(key) is not str or not key or len(key) > 128:
        raise _fail(frame, name, "map keys must be non-empty strings of at most 128 characters", key)


def _check_field(frame: object, name: str, kind: int, lo: int, hi: int, choices: Any, value: object) -> Any:
    """The complete rule for one field: return ``value`` normalised, or raise ProtocolError naming it.

    The per-class validators compiled by :func:`_compile_validator` only call this when their inline
    fast check (exact type, in range) fails, so every message and coercion rule lives here.
    """
    if kind in (_INT, _ENUM) or (kind == _OPT_INT and value is not None):
        if type(value) is not int:
            value = _as_int(frame, name, value)
        if value < lo or value > hi:  # type: ignore[operator]
            raise _fail(frame, name, f"expected an integer in [{lo}, {hi}]", value)
        if kind == _ENUM and value not in choices:
            raise _fail(frame, name, "not a known value", value)
        return value
    if kind == _FLOAT:
        if type(value) is not float:
            value = _as_float(frame, name, value)
        if not math.isfinite(value):  # type: ignore[arg-type]
            raise _fail(frame, name, "expected a finite float", value)
        return value
    if kind == _BOOL:
        if type(value) is not bool:
            raise _fail(frame, name, "expected a bool", value)
        return value
    if kind == _STR:
        if type(value) is not str:
            if not isinstance(value, str):
                raise _fail(frame, name, "expected a string", value)
            value = str(value.value) if isinstance(value, StrEnum) else str.__str__(value)
        if len(value) > hi:
            raise _fail(frame, name, f"expected at most {hi} characters", len(value))
        if choices is not None and value not in choices:
            raise _fail(frame, name, f"expected one of {sorted(choices)}", value)
        return value
    if kind in (_COUNTERS, _FIGURES):
        if not isinstance(value, Mapping):
            raise _fail(frame, name, "expected a map", value)
        if len(value) > _MAX_MAP_LEN:
            raise _fail(frame, name, f"expected at most {_MAX_MAP_LEN} entries", len(value))
        clean: dict[str, int | float] = {}
        for key, item in value.items():
            _check_key(frame, name, key)
            entry = f"{name}[{key!r}]"
            if kind == _COUNTERS:
                clean[key] = _check_field(frame, entry, _INT, lo, hi, None, item)
            else:
                clean[key] = _check_field(frame, entry, _FLOAT, 0, 0, None, item)
        return clean
    if kind == _BLOBS:
        if not isinstance(value, list | tuple):
            raise _fail(frame, name, "expected an array of frames", value)
        if not lo <= len(value) <= hi:
            raise _fail(frame, name, f"expected {lo} to {hi} frames", len(value))
        for i, item in enumerate(value):
            if type(item) is not bytes:
                raise _fail(frame, f"{name}[{i}]", "expected bytes", item)
        return tuple(value)
    return value  # _OPT_INT holding None: the marked "absent" value


def _compile_validator(specs: tuple[tuple[str, int, int, int, Any], ...]) -> Callable[[Any], None]:
    """Build a ``__post_init__`` with one straight-line fast check per field (no loop, no getattr).

    Decoding is on every control sample's path, so the common case (exact type, in range) costs a type
    test and two compares per field; anything else goes to :func:`_check_field`, which normalises or
    raises. Frames are frozen, hence ``object.__setattr__`` for a normalised value.
    """
    lines = ["def __post_init__(self):"]
    namespace: dict[str, Any] = {"_set": object.__setattr__, "_check": _check_field}
    for i, (name, kind, lo, hi, choices) in enumerate(specs):
        namespace[f"spec{i}"] = (name, kind, lo, hi, choices)
        namespace[f"choices{i}"] = choices
        fix = f"_set(self, {name!r}, _check(self, *spec{i}, v))"
        lines.append(f"    v = self.{name}")
        if kind == _INT:
            lines.append(f"    if type(v) is not int or v < {lo} or v > {hi}: {fix}")
        elif kind == _ENUM:
            lines.append(f"    if type(v) is not int or v not in choices{i}: {fix}")
        elif kind == _OPT_INT:
            lines.append(f"    if v is not None and (type(v) is not int or v < {lo} or v > {hi}): {fix}")
        elif kind == _FLOAT:
            lines.append(f"    if type(v) is not float or v - v != 0.0: {fix}")  # v - v is nan for nan/inf
        elif kind == _BOOL:
            lines.append(f"    if type(v) is not bool: {fix}")
        else:
            lines.append(f"    {fix}")
    exec("\n".join(lines), namespace)  # source built only from field names and int literals above
    return namespace["__post_init__"]  # type: ignore[no-any-return]


F = TypeVar("F", bound="Frame")

_PACK = msgpack.packb
# msgpack's unpackb bounds every length by len(data) already (capped at MAX_FRAME_BYTES before the call),
# and passing keyword arguments costs more than the whole unpack of a feedback frame, so none are passed:
# defaults are raw=False (str), strict_map_key=True, arrays as lists.
_UNPACK = msgpack.unpackb


def _unpack(data: object) -> list[Any]:
    """msgpack bytes -> the field tuple, checking size, array shape, schema version and leaving the tag."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"frame: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_FRAME_BYTES:
        raise ProtocolError(f"frame: {len(data)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
    try:
        obj = _UNPACK(data)
    except Exception as exc:  # msgpack raises a zoo of types on corrupt input; all mean the same here
        raise ProtocolError(f"frame: not a valid msgpack message ({type(exc).__name__}: {exc})") from None
    if type(obj) is not list:
        raise ProtocolError(f"frame: expected a msgpack array, got {type(obj).__name__}")
    if len(obj) < 2:
        raise ProtocolError("frame: expected [schema_version, frame_type, ...], got fewer than 2 elements")
    version = obj[0]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise ProtocolError(f"schema_version: expected {SCHEMA_VERSION}, got {version!r}")
    return obj


class Frame:
    """Base of every frame: msgpack encoding, decoding and validation driven by the field metadata."""

    __slots__ = ()
    frame_type: ClassVar[FrameType]
    _SPEC: ClassVar[tuple[tuple[str, int, int, int, Any], ...]]
    _NAMES: ClassVar[tuple[str, ...]]
    _GET: ClassVar[Callable[[Any], tuple[Any, ...]]]
    _HEADER: ClassVar[tuple[int, int]]

    def __post_init__(self) -> None:  # replaced per class by _compile_validator
        raise NotImplementedError

    def encode(self) -> bytes:
        """Encode as ``[SCHEMA_VERSION, frame_type, *fields]`` in msgpack."""
        return _PACK(self._HEADER + self._GET(self))

    @classmethod
    def decode(cls: type[F], data: bytes) -> F:
        """Decode bytes produced by :meth:`encode`.

        Raises
        ------
        ProtocolError
            On any malformed input: not msgpack, wrong version or tag, missing or extra fields, a field of
            the wrong type, out of range, or not finite. Never any other exception.
        """
        obj = _unpack(data)
        tag = obj[1]
        if tag != cls.frame_type or type(tag) is not int:
            raise ProtocolError(f"frame_type: expected {int(cls.frame_type)} ({cls.__name__}), got {tag!r}")
        return cls._from_values(obj)

    @classmethod
    def _from_values(cls: type[F], obj: list[Any]) -> F:
        names = cls._NAMES
        if len(obj) != len(names) + 2:
            got = len(obj) - 2
            if got < len(names):
                raise ProtocolError(
                    f"{cls.__name__}.{names[got]}: missing field ({got} of {len(names)} fields present)"
                )
            raise ProtocolError(f"{cls.__name__}: {got - len(names)} unexpected extra field(s)")
        return cls(*obj[2:])


def _frame(frame_type: FrameType) -> Callable[[type[F]], type[F]]:
    """Class decorator: attach the tag, field spec and fast getter of a frame dataclass."""

    def attach(cls: type[F]) -> type[F]:
        specs = tuple((f.name, *f.metadata["kind"]) for f in fields(cls))  # type: ignore[arg-type]
        cls.frame_type = frame_type
        cls._SPEC = specs
        cls.__post_init__ = _compile_validator(specs)  # type: ignore[method-assign]
        cls._NAMES = tuple(s[0] for s in specs)
        getter = operator.attrgetter(*cls._NAMES)
        # attrgetter of one name returns the bare value, not a 1-tuple
        cls._GET = getter if len(cls._NAMES) > 1 else staticmethod(lambda frame: (getter(frame),))
        cls._HEADER = (SCHEMA_VERSION, int(frame_type))
        _BY_TAG[int(frame_type)] = cls
        return cls

    return attach


_BY_TAG: dict[int, type[Frame]] = {}


@_frame(FrameType.DRIVE_FEEDBACK)
@dataclass(frozen=True, slots=True)
class DriveFeedback(Frame):
    """Cyclic drive -> controller process data of one sample (one per axis per Ts).

    ``seq`` is the sample index k; ``timestamp_ns`` the drive's sample time stamp; ``position_counts`` the
    actual position in encoder counts (convert with :class:`protocols.EncoderScale`).
    """

    seq: int = _u32()
    timestamp_ns: int = _u64()
    status_word: int = _u16()
    state: int = _int(0, U16_MAX, _DRIVE_STATES)
    warn_word: int = _u16()
    error_code: int = _u16()
    position_counts: int = _i32()
    current_ma: int = _i32()
    demand_current_ma: int = _i32()


@_frame(FrameType.DRIVE_COMMAND)
@dataclass(frozen=True, slots=True)
class DriveCommand(Frame):
    """Cyclic controller -> drive process data answering feedback ``seq``.

    ``demand_position_counts`` is ``None`` except in position-stream mode.
    """

    seq: int = _u32()
    control_word: int = _u16()
    demand_current_ma: int = _i32()
    demand_position_counts: int | None = _opt_i32()


@_frame(FrameType.SETPOINT)
@dataclass(frozen=True, slots=True)
class Setpoint(Frame):
    """Trajectory set-point for sample ``sample`` (published at least one sample ahead, alone or in a
    :class:`FrameBatch`)."""

    sample: int = _u32()
    position_m: float = _f64()
    velocity_m_s: float = _f64()
    cycle: int = _u32()
    rc_active: bool = _bool()


@_frame(FrameType.KNOT)
@dataclass(frozen=True, slots=True)
class KnotFrame(Frame):
    """One frame per knot: via-point ``knot`` of ``cycle`` reached at ``sample``, and the RC update.

    ``updated_index`` is the control point updated at this knot (-1 if none).
    """

    cycle: int = _u32()
    knot: int = _u32()
    sample: int = _u32()
    target_m: float = _f64()
    measured_m: float = _f64()
    error_m: float = _f64()
    updated_index: int = _int(-1, I32_MAX)
    control_point_before_m: float = _f64()
    control_point_after_m: float = _f64()
    rc_active: bool = _bool()


@_frame(FrameType.CYCLE)
@dataclass(frozen=True, slots=True)
class CycleFrame(Frame):
    """One frame per trajectory period: via-point and inter-sample errors; ``reason`` is "" when stable."""

    cycle: int = _u32()
    via_error_max_m: float = _f64()
    via_error_rms_m: float = _f64()
    intersample_error_max_m: float = _f64()
    rc_active: bool = _bool()
    stable: bool = _bool()
    reason: str = _str()


@_frame(FrameType.HEALTH)
@dataclass(frozen=True, slots=True)
class HealthFrame(Frame):
    """Periodic status of one service: counters (non-negative ints) and figures (finite floats)."""

    service: str = _str()
    pid: int = _u32()
    timestamp_ns: int = _u64()
    status: str = _str(_HEALTH_STATUSES)
    counters: dict[str, int] = field(metadata={"kind": (_COUNTERS, 0, U64_MAX, None)})
    figures: dict[str, float] = field(metadata={"kind": (_FIGURES, 0, 0, None)})


@_frame(FrameType.FRAME_BATCH)
@dataclass(frozen=True, slots=True)
class FrameBatch(Frame):
    """Frames of one key sent together, in order, each as it was encoded.

    Two uses: a record key (:meth:`protocols.keys.RigKeys.record`) carries the frames a publisher sent on
    its control key, for the monitor, which accounts each inner frame as if it had arrived on the control
    key (a malformed inner frame is that key's refusal, not the batch's); and the set-point key carries
    the trajectory's set-points, computed ahead, a batch at a time (:func:`decode_frames`).
    The inner frames are not decoded here.
    """

    frames: tuple[bytes, ...] = field(metadata={"kind": (_BLOBS, 1, MAX_BATCH_FRAMES, None)})


def decode_frames(cls: type[F], data: bytes) -> list[F]:
    """Decode one ``cls`` frame, or a :class:`FrameBatch` of them, as a list.

    Raises
    ------
    ProtocolError
        If ``data`` is neither, or any frame of the batch is not a valid ``cls`` frame (the message
        names its index): the batch is refused as a whole, as one bad frame.
    """
    obj = _unpack(data)
    tag = obj[1]
    if tag == cls.frame_type and type(tag) is int:
        return [cls._from_values(obj)]
    if tag != FrameType.FRAME_BATCH or type(tag) is not int:
        raise ProtocolError(
            f"frame_type: expected {int(cls.frame_type)} ({cls.__name__}) or a FrameBatch of them, "
            f"got {tag!r}"
        )
    frames = FrameBatch._from_values(obj).frames
    out: list[F] = []
    for i, inner in enumerate(frames):
        try:
            out.append(cls.decode(inner))
        except ProtocolError as exc:
            raise ProtocolError(f"FrameBatch.frames[{i}]: {exc}") from None
    return out


def decode_any(data: bytes) -> Frame:
    """Decode any rc-hil frame, dispatching on its type tag.

    Raises
    ------
    ProtocolError
        On malformed input or an unknown tag.
    """
    obj = _unpack(data)
    tag = obj[1]
    cls = _BY_TAG.get(tag) if type(tag) is int else None
    if cls is None:
        raise ProtocolError(f"frame_type: unknown frame type tag {tag!r}")
    return cls._from_values(obj)
