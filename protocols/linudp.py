"""LinMot LinUDP V2 codec: request and response datagrams, motion-command headers, parameter channel.

Pure functions and frozen dataclasses; no sockets, no clock. Every malformed datagram raises
:class:`LinUdpError` (and nothing else), naming what was wrong.

Byte layouts relied on (all little-endian, "low byte first")
-----------------------------------------------------------
Sources: [M] LinMot "LinUDP V2 Interface" user manual (E1250-LU-UC / C1250-LU-XC / E1450-LU-QN),
sections 4.3-4.4 and 7 (pages 6-8 and 12, public copies on manualshive.com and manualslib.com);
[MC] LinMot "Motion Control SW" user manual, section 4.1 "Motion Command Interface" (yumpu.com copy,
page 21); [OD] the open LinUDP driver in github.com/Oskar-AU/3D-Manipulator (facts only: status-word
bit names, state-var layout, streaming command IDs, 0.1 um and mA units).

* Ports [M 4.3]: the master sends from UDP port 41136 (0xA0B0), the drive listens on 49360 (0xC0D0).
* Request from the master [M 4.4.1]::

      +0  u32 request definition   bit 0 control word (2 B), bit 1 MC interface (32 B),
                                   bit 2 realtime configuration (8 B), bits 3-31 reserved
      +4  u32 response definition  which blocks the drive shall answer (see below)
      +8  the blocks whose request-definition bit is set, in bit order

* Response from the drive [M 4.4.2]::

      +0  u32 request definition (echo)   +4  u32 response definition (echo)
      +8  the blocks whose response-definition bit is set, in bit order:
          bit 0 status word u16 | bit 1 state var u16 | bit 2 actual position i32 (0.1 um) |
          bit 3 demand position i32 (0.1 um) | bit 4 current i16 (mA) | bit 5 warn word u16 |
          bit 6 error code u16 | bit 7 monitoring channels 4 x i32 | bit 8 realtime configuration 8 B
      The drive pads a response shorter than 64 bytes with zeros up to 64 bytes [M 4.4.2]; the
      realtime-configuration reply is present only when request bit 2 and response bit 8 are set.

* MC interface block (32 B) [MC 4.1]: one u16 header, then parameter words (here 15 words = 30 B,
  multi-word parameters packed little-endian one after the other [OD]). Header::

      bits 15-8 master ID (command group) | bits 7-4 sub ID | bits 3-0 command count

  "A new command will only be executed if the value of the command count has changed" [MC 4.1.1.3].
* Realtime-configuration (parameter channel) block, 4 words [M 7]::

      request:  word 1 = parameter command ID (bits 15-8) | reserved | command count (bits 3-0);
                words 2-4 arguments (meaning depends on the command ID)
      reply:    word 1 = parameter status (bits 15-8) | reserved | command count response (bits 3-0);
                words 2-4 arguments

* Control word bits 0-15 [OD, and LinMot control-word names]: switch on, voltage enable, /quick
  stop, enable operation, /abort, /freeze, go to position, error acknowledge, jog move +, jog move -,
  special mode, home, clearance check, go to initial position, linearizing, phase search. These are
  the bits of :class:`protocols.frames.ControlWord`, which has every one but bit 14 (linearizing):
  a word with bit 14 has no counterpart and :func:`control_word_from_linudp` refuses it.
* Status word bits 0-15 [OD, and LinMot status-word names]: operation enabled, switch on active,
  enable operation, error, voltage enable, /quick stop, switch on locked, warning, event handler
  active, special motion active, in target position, homed, fatal error, motion active, range
  indicator 1, range indicator 2: bit for bit :class:`protocols.frames.StatusWord`.
* State var [OD]: main state in the high byte, sub state in the low byte. Main states 0-21: not
  ready to switch on, switch on disabled, ready to switch on, setup error, error, HW tests, ready to
  operate, brake release delay, operation enabled, homing, clearance check, going to initial
  position, aborting, freezing, quick stop, going to position, jogging +, jogging -, linearizing,
  phase search, special mode, brake delay: the numbering of :class:`protocols.frames.DriveState`,
  which has every one but 7 (brake release delay, read as ready to operate); in main state 8
  (operation enabled) sub-state bits 3-0 echo the motion-command count, bit 4 event handler,
  bit 5 motion active, bit 6 in target position, bit 7 homed.
* Streaming command [OD]: master ID 0x03, sub ID 0x2 "P stream with slave generated time stamp and
  configured period time", one i32 parameter: demand position in 0.1 um.

Assumptions (not verified from a public source; override where a real drive disagrees)
-------------------------------------------------------------------------------------
* Control word bits 1-5 (voltage enable, /quick stop, enable operation, /abort, /freeze). The open
  driver [OD] confirms bit 0 switch on, bit 6 go to position, bit 7 error acknowledge, bits 8-15;
  the order of bits 1-5 follows the LinMot naming in the rc-hil issue and is not confirmed here.
* The current-command motion command: no public source for its master/sub ID and parameter layout
  was found. :data:`CURRENT_COMMAND_ID` and its single i16 mA parameter are placeholders that the
  emulator's LinUDP face understands; a real drive needs the ID from its MC-SW manual (the bridge
  takes it on the command line).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntFlag

from protocols.frames import ControlWord, DriveState
from protocols.units import EncoderScale

DRIVE_PORT = 49360
"""UDP port the drive listens on [M 4.3]."""
MASTER_PORT = 41136
"""UDP port the master sends from [M 4.3]."""
PADDED_RESPONSE_BYTES = 64
"""A drive pads shorter responses with zeros up to this length [M 4.4.2]."""
HEADER_BYTES = 8
MC_BLOCK_BYTES = 32
MC_PARAMETER_BYTES = MC_BLOCK_BYTES - 2
PARAMETER_BLOCK_BYTES = 8
MONITORING_CHANNELS = 4


class LinUdpError(ValueError):
    """A LinUDP datagram or field that cannot be encoded or decoded; the message says which part."""


class RequestBlock(IntFlag):
    """Bits of the request definition [M 4.4.1]."""

    CONTROL_WORD = 1 << 0
    MOTION_COMMAND = 1 << 1
    PARAMETER_CHANNEL = 1 << 2  # LinMot: "Realtime Configuration"


class ResponseBlock(IntFlag):
    """Bits of the response definition [M 4.4.1]."""

    STATUS_WORD = 1 << 0
    STATE_VAR = 1 << 1
    ACTUAL_POSITION = 1 << 2
    DEMAND_POSITION = 1 << 3
    CURRENT = 1 << 4
    WARN_WORD = 1 << 5
    ERROR_CODE = 1 << 6
    MONITORING_CHANNEL = 1 << 7
    PARAMETER_CHANNEL = 1 << 8  # LinMot: "Realtime Configuration"


REQUEST_BLOCK_BYTES: dict[RequestBlock, int] = {
    RequestBlock.CONTROL_WORD: 2,
    RequestBlock.MOTION_COMMAND: MC_BLOCK_BYTES,
    RequestBlock.PARAMETER_CHANNEL: PARAMETER_BLOCK_BYTES,
}
RESPONSE_BLOCK_BYTES: dict[ResponseBlock, int] = {
    ResponseBlock.STATUS_WORD: 2,
    ResponseBlock.STATE_VAR: 2,
    ResponseBlock.ACTUAL_POSITION: 4,
    ResponseBlock.DEMAND_POSITION: 4,
    ResponseBlock.CURRENT: 2,
    ResponseBlock.WARN_WORD: 2,
    ResponseBlock.ERROR_CODE: 2,
    ResponseBlock.MONITORING_CHANNEL: 4 * MONITORING_CHANNELS,
    ResponseBlock.PARAMETER_CHANNEL: PARAMETER_BLOCK_BYTES,
}
_ALL_REQUEST_BITS = int(
    RequestBlock.CONTROL_WORD | RequestBlock.MOTION_COMMAND | RequestBlock.PARAMETER_CHANNEL
)
_ALL_RESPONSE_BITS = (1 << 9) - 1
FEEDBACK_RESPONSE = (
    ResponseBlock.STATUS_WORD
    | ResponseBlock.STATE_VAR
    | ResponseBlock.ACTUAL_POSITION
    | ResponseBlock.DEMAND_POSITION
    | ResponseBlock.CURRENT
    | ResponseBlock.WARN_WORD
    | ResponseBlock.ERROR_CODE
    | ResponseBlock.MONITORING_CHANNEL
)
"""What the bridge asks for every cycle: everything but the parameter channel."""


def _check_uint(name: str, value: int, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise LinUdpError(f"{name} must be an int, got {type(value).__name__}")
    if not 0 <= value < (1 << bits):
        raise LinUdpError(f"{name}={value} is outside the {bits}-bit unsigned range")
    return value


def _check_int(name: str, value: int, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise LinUdpError(f"{name} must be an int, got {type(value).__name__}")
    limit = 1 << (bits - 1)
    if not -limit <= value < limit:
        raise LinUdpError(f"{name}={value} is outside the {bits}-bit signed range")
    return value


def next_count(count: int) -> int:
    """The next 4-bit command count (wraps 15 -> 1, never 0, so a fresh drive sees a change).

    Parameters
    ----------
    count : int
        The current count, 0..15.
    """
    _check_uint("count", count, 4)
    return 1 if count >= 15 else count + 1


@dataclass(frozen=True)
class McHeader:
    """Motion-command header [MC 4.1.1]: master ID (group), sub ID, 4-bit command count."""

    master_id: int
    sub_id: int
    count: int

    def __post_init__(self) -> None:
        _check_uint("master_id", self.master_id, 8)
        _check_uint("sub_id", self.sub_id, 4)
        _check_uint("count", self.count, 4)

    def encode(self) -> int:
        """The header word: ``master_id << 8 | sub_id << 4 | count``."""
        return (self.master_id << 8) | (self.sub_id << 4) | self.count

    @classmethod
    def decode(cls, word: int) -> McHeader:
        """Split a header word into its three parts."""
        _check_uint("motion command header", word, 16)
        return cls(master_id=word >> 8, sub_id=(word >> 4) & 0xF, count=word & 0xF)

    @property
    def command_id(self) -> tuple[int, int]:
        """``(master_id, sub_id)``: which command, regardless of the count."""
        return (self.master_id, self.sub_id)


NO_OPERATION_ID = (0x00, 0x0)
"""Motion command "no operation" (header 000xh) [OD]."""
POSITION_STREAM_ID = (0x03, 0x2)
"""P stream with slave generated time stamp and configured period time (032xh) [OD]."""
CURRENT_COMMAND_ID = (0x38, 0x0)
"""ASSUMPTION (no public source found): the current-command motion command, one i16 mA parameter."""


@dataclass(frozen=True)
class MotionCommand:
    """One MC-interface block: header plus up to 30 bytes of parameters, stored zero-padded to 30."""

    header: McHeader
    parameters: bytes = b""

    def __post_init__(self) -> None:
        if not isinstance(self.parameters, bytes):
            raise LinUdpError("motion command parameters must be bytes")
        if len(self.parameters) > MC_PARAMETER_BYTES:
            raise LinUdpError(
                f"motion command parameters are {len(self.parameters)} bytes, at most {MC_PARAMETER_BYTES}"
            )
        object.__setattr__(self, "parameters", self.parameters.ljust(MC_PARAMETER_BYTES, b"\0"))

    def encode(self) -> bytes:
        """The 32-byte MC-interface block."""
        return struct.pack("<H", self.header.encode()) + self.parameters

    @classmethod
    def decode(cls, block: bytes) -> MotionCommand:
        """Parse a 32-byte block; the parameters keep all 30 bytes (their meaning depends on the ID)."""
        if len(block) != MC_BLOCK_BYTES:
            raise LinUdpError(f"motion command block is {len(block)} bytes, expected {MC_BLOCK_BYTES}")
        (word,) = struct.unpack_from("<H", block)
        return cls(header=McHeader.decode(word), parameters=bytes(block[2:]))

    def int32_parameter(self, index: int = 0) -> int:
        """The ``index``-th little-endian i32 parameter."""
        if not 0 <= index < MC_PARAMETER_BYTES // 4:
            raise LinUdpError(f"int32 parameter index {index} out of range")
        return struct.unpack_from("<i", self.parameters, 4 * index)[0]

    def int16_parameter(self, index: int = 0) -> int:
        """The ``index``-th little-endian i16 parameter."""
        if not 0 <= index < MC_PARAMETER_BYTES // 2:
            raise LinUdpError(f"int16 parameter index {index} out of range")
        return struct.unpack_from("<h", self.parameters, 2 * index)[0]


def no_operation(count: int) -> MotionCommand:
    """Motion command "no operation" with the given count."""
    return MotionCommand(McHeader(*NO_OPERATION_ID, count))


def position_stream(count: int, demand_position_0p1um: int) -> MotionCommand:
    """Streaming position set-point (032xh): one i32 demand position in 0.1 um [OD]."""
    _check_int("demand_position_0p1um", demand_position_0p1um, 32)
    return MotionCommand(McHeader(*POSITION_STREAM_ID, count), struct.pack("<i", demand_position_0p1um))


def current_command(
    count: int, demand_current_ma: int, command_id: tuple[int, int] = CURRENT_COMMAND_ID
) -> MotionCommand:
    """Current set-point: one i16 demand current in mA (ID and layout: see the module's assumptions)."""
    _check_int("demand_current_ma", demand_current_ma, 16)
    return MotionCommand(McHeader(*command_id, count), struct.pack("<h", demand_current_ma))


@dataclass(frozen=True)
class ParameterChannel:
    """Realtime-configuration block [M 7]: request (command ID) or reply (status) plus 3 words.

    In a request ``code`` is the parameter command ID; in a reply it is the parameter status.
    """

    code: int = 0
    count: int = 0
    arguments: tuple[int, int, int] = (0, 0, 0)

    def __post_init__(self) -> None:
        _check_uint("parameter channel code", self.code, 8)
        _check_uint("parameter channel count", self.count, 4)
        if not isinstance(self.arguments, tuple) or len(self.arguments) != 3:
            raise LinUdpError("parameter channel arguments must be a tuple of 3 words")
        for i, word in enumerate(self.arguments):
            _check_uint(f"parameter channel argument {i}", word, 16)

    def encode(self) -> bytes:
        """The 8-byte block."""
        return struct.pack("<4H", (self.code << 8) | self.count, *self.arguments)

    @classmethod
    def decode(cls, block: bytes) -> ParameterChannel:
        """Parse an 8-byte block (reserved bits 7-4 of word 1 are ignored)."""
        if len(block) != PARAMETER_BLOCK_BYTES:
            raise LinUdpError(
                f"parameter channel block is {len(block)} bytes, expected {PARAMETER_BLOCK_BYTES}"
            )
        word, a0, a1, a2 = struct.unpack("<4H", block)
        return cls(code=word >> 8, count=word & 0xF, arguments=(a0, a1, a2))


def _read_header(what: str, data: bytes) -> tuple[int, int]:
    """The request and response masks of a ``what`` datagram's header, each checked for reserved bits."""
    if len(data) < HEADER_BYTES:
        raise LinUdpError(f"{what} is {len(data)} bytes, shorter than the {HEADER_BYTES}-byte header")
    request_mask, response_mask = struct.unpack_from("<II", data)
    _check_mask("request definition", request_mask, _ALL_REQUEST_BITS)
    _check_mask("response definition", response_mask, _ALL_RESPONSE_BITS)
    return request_mask, response_mask


def _check_mask(name: str, mask: int, allowed: int) -> None:
    _check_uint(name, mask, 32)
    if mask & ~allowed:
        raise LinUdpError(f"{name} 0x{mask:08x} sets reserved bits 0x{mask & ~allowed:08x}")


def _blocks_length(mask: int, sizes: dict) -> int:
    return sum(size for bit, size in sizes.items() if mask & bit)


def _check_length(what: str, data: bytes, expected: int, allow_padding: bool) -> None:
    if len(data) == expected:
        return
    if allow_padding and expected < PADDED_RESPONSE_BYTES and len(data) == PADDED_RESPONSE_BYTES:
        return
    raise LinUdpError(f"{what} is {len(data)} bytes, its definition masks need {expected}")


@dataclass(frozen=True)
class Request:
    """A master-to-drive datagram; the request definition follows from which blocks are present."""

    response_mask: ResponseBlock = FEEDBACK_RESPONSE
    control_word: int | None = None
    motion_command: MotionCommand | None = None
    parameter: ParameterChannel | None = None

    def __post_init__(self) -> None:
        _check_mask("response definition", int(self.response_mask), _ALL_RESPONSE_BITS)
        if self.control_word is not None:
            _check_uint("control_word", self.control_word, 16)
        if bool(self.response_mask & ResponseBlock.PARAMETER_CHANNEL) != (self.parameter is not None):
            raise LinUdpError(
                "the parameter-channel reply (response bit 8) needs a parameter request (bit 2)"
            )

    @property
    def request_mask(self) -> RequestBlock:
        """The request definition: one bit per block present."""
        mask = RequestBlock(0)
        if self.control_word is not None:
            mask |= RequestBlock.CONTROL_WORD
        if self.motion_command is not None:
            mask |= RequestBlock.MOTION_COMMAND
        if self.parameter is not None:
            mask |= RequestBlock.PARAMETER_CHANNEL
        return mask

    def encode(self) -> bytes:
        """The datagram: two definition words, then the blocks in bit order."""
        out = [struct.pack("<II", int(self.request_mask), int(self.response_mask))]
        if self.control_word is not None:
            out.append(struct.pack("<H", self.control_word))
        if self.motion_command is not None:
            out.append(self.motion_command.encode())
        if self.parameter is not None:
            out.append(self.parameter.encode())
        return b"".join(out)

    @classmethod
    def decode(cls, data: bytes) -> Request:
        """Parse a request datagram (exact length, or zero-padded to 64 bytes).

        Raises
        ------
        LinUdpError
            Short datagram, reserved mask bits, length not matching the masks, bad field.
        """
        data = bytes(data)
        request_mask, response_mask = _read_header("request", data)
        _check_length("request", data, HEADER_BYTES + _blocks_length(request_mask, REQUEST_BLOCK_BYTES), True)
        offset = HEADER_BYTES
        control_word = motion = parameter = None
        if request_mask & RequestBlock.CONTROL_WORD:
            (control_word,) = struct.unpack_from("<H", data, offset)
            offset += 2
        if request_mask & RequestBlock.MOTION_COMMAND:
            motion = MotionCommand.decode(data[offset : offset + MC_BLOCK_BYTES])
            offset += MC_BLOCK_BYTES
        if request_mask & RequestBlock.PARAMETER_CHANNEL:
            parameter = ParameterChannel.decode(data[offset : offset + PARAMETER_BLOCK_BYTES])
        return cls(
            response_mask=ResponseBlock(response_mask),
            control_word=control_word,
            motion_command=motion,
            parameter=parameter,
        )


@dataclass(frozen=True)
class Response:
    """A drive-to-master datagram; fields not in ``response_mask`` are ``None``."""

    request_mask: RequestBlock
    response_mask: ResponseBlock
    status_word: int | None = None
    state_var: int | None = None
    actual_position_0p1um: int | None = None
    demand_position_0p1um: int | None = None
    current_ma: int | None = None
    warn_word: int | None = None
    error_code: int | None = None
    monitoring: tuple[int, int, int, int] | None = None
    parameter: ParameterChannel | None = None

    def __post_init__(self) -> None:
        _check_mask("request definition", int(self.request_mask), _ALL_REQUEST_BITS)
        _check_mask("response definition", int(self.response_mask), _ALL_RESPONSE_BITS)
        for bit, name, check, bits in self._FIELDS:
            value = getattr(self, name)
            if bool(self.response_mask & bit) != (value is not None):
                raise LinUdpError(f"{name} must be given exactly when response bit {bit.name} is set")
            if value is not None and check is not None:
                check(name, value, bits)
        if self.monitoring is not None:
            if not isinstance(self.monitoring, tuple) or len(self.monitoring) != MONITORING_CHANNELS:
                raise LinUdpError("monitoring must be a tuple of 4 ints")
            for i, value in enumerate(self.monitoring):
                _check_int(f"monitoring channel {i + 1}", value, 32)

    _FIELDS = (
        (ResponseBlock.STATUS_WORD, "status_word", _check_uint, 16),
        (ResponseBlock.STATE_VAR, "state_var", _check_uint, 16),
        (ResponseBlock.ACTUAL_POSITION, "actual_position_0p1um", _check_int, 32),
        (ResponseBlock.DEMAND_POSITION, "demand_position_0p1um", _check_int, 32),
        (ResponseBlock.CURRENT, "current_ma", _check_int, 16),
        (ResponseBlock.WARN_WORD, "warn_word", _check_uint, 16),
        (ResponseBlock.ERROR_CODE, "error_code", _check_uint, 16),
        (ResponseBlock.MONITORING_CHANNEL, "monitoring", None, 0),
        (ResponseBlock.PARAMETER_CHANNEL, "parameter", None, 0),
    )
    _FORMATS = ("<H", "<H", "<i", "<i", "<h", "<H", "<H")

    @property
    def main_state(self) -> DriveState | int | None:
        """Main state (high byte of the state var), as a :class:`DriveState` when it has a member."""
        if self.state_var is None:
            return None
        raw = self.state_var >> 8
        return DriveState(raw) if raw in DriveState._value2member_map_ else raw

    @property
    def echoed_count(self) -> int | None:
        """The motion-command count echoed in sub-state bits 3-0 (only meaningful in operation enabled)."""
        if self.state_var is None or (self.state_var >> 8) != DriveState.OPERATION_ENABLED:
            return None
        return self.state_var & 0xF

    def encode(self, pad: bool = True) -> bytes:
        """The datagram; ``pad`` fills it with zeros to 64 bytes as a drive does [M 4.4.2]."""
        out = [struct.pack("<II", int(self.request_mask), int(self.response_mask))]
        for (_bit, name, _check, _bits), fmt in zip(self._FIELDS, self._FORMATS, strict=False):
            value = getattr(self, name)
            if value is not None:
                out.append(struct.pack(fmt, value))
        if self.monitoring is not None:
            out.append(struct.pack("<4i", *self.monitoring))
        if self.parameter is not None:
            out.append(self.parameter.encode())
        data = b"".join(out)
        return data.ljust(PADDED_RESPONSE_BYTES, b"\0") if pad else data

    @classmethod
    def decode(cls, data: bytes, expect: Request | None = None) -> Response:
        """Parse a response datagram (exact length, or padded to 64 bytes).

        Parameters
        ----------
        data : bytes
            The datagram.
        expect : Request, optional
            The request it answers: its two definition words must be echoed.

        Raises
        ------
        LinUdpError
            Short datagram, reserved mask bits, masks not echoing ``expect``, length not matching.
        """
        data = bytes(data)
        request_mask, response_mask = _read_header("response", data)
        if expect is not None and (request_mask, response_mask) != (
            int(expect.request_mask),
            int(expect.response_mask),
        ):
            raise LinUdpError(
                f"response echoes masks 0x{request_mask:x}/0x{response_mask:x}, "
                f"the request sent 0x{int(expect.request_mask):x}/0x{int(expect.response_mask):x}"
            )
        if (response_mask & ResponseBlock.PARAMETER_CHANNEL) and not (
            request_mask & RequestBlock.PARAMETER_CHANNEL
        ):
            raise LinUdpError("response carries a parameter-channel reply the request did not ask for")
        _check_length(
            "response", data, HEADER_BYTES + _blocks_length(response_mask, RESPONSE_BLOCK_BYTES), True
        )
        offset = HEADER_BYTES
        values: dict[str, object] = {}
        for (bit, name, _check, _bits), fmt in zip(cls._FIELDS, cls._FORMATS, strict=False):
            if response_mask & bit:
                (values[name],) = struct.unpack_from(fmt, data, offset)
                offset += struct.calcsize(fmt)
        if response_mask & ResponseBlock.MONITORING_CHANNEL:
            values["monitoring"] = struct.unpack_from("<4i", data, offset)
            offset += 4 * MONITORING_CHANNELS
        if response_mask & ResponseBlock.PARAMETER_CHANNEL:
            values["parameter"] = ParameterChannel.decode(data[offset : offset + PARAMETER_BLOCK_BYTES])
        return cls(
            request_mask=RequestBlock(request_mask), response_mask=ResponseBlock(response_mask), **values
        )


# --- LinUDP process data <-> protocols frames ------------------------------------------------------
# The frames' words and states are LinMot's own (bit for bit, see the module docstring), so the only
# translation left is what one side lacks: control-word bit 14, main state 7, and position units.

LINUDP_POSITION_M = 1e-7
"""One LinUDP position unit: 0.1 um [M 4.4.2]."""

CONTROL_WORD_MASK = int(sum(ControlWord))
"""The control-word bits :class:`ControlWord` names: all of LinMot's but bit 14 (linearizing)."""

BRAKE_RELEASE_DELAY = 7
"""LinMot main state with no :class:`DriveState` member, read as :attr:`DriveState.READY_TO_OPERATE`."""


def control_word_from_linudp(control_word: int) -> ControlWord:
    """A LinMot control word as a :class:`ControlWord` (the emulator's LinUDP face).

    Raises
    ------
    LinUdpError
        A bit :class:`ControlWord` does not name (bit 14, linearizing, or above bit 15).
    """
    return _known_control_bits(control_word, "LinUDP control word")


def control_word_to_linudp(control_word: int) -> int:
    """A :class:`ControlWord` as a LinMot control word; raises :class:`LinUdpError` on unnamed bits."""
    return int(_known_control_bits(control_word, "control word"))


def _known_control_bits(control_word: int, what: str) -> ControlWord:
    if control_word & ~CONTROL_WORD_MASK:
        unknown = control_word & ~CONTROL_WORD_MASK
        raise LinUdpError(f"{what} 0x{control_word:04x} has bits 0x{unknown:04x} with no counterpart")
    return ControlWord(control_word)


def state_from_linudp(state_var: int) -> DriveState:
    """Main state (high byte of the LinMot state var) as a :class:`DriveState`."""
    main = state_var >> 8
    if main == BRAKE_RELEASE_DELAY:
        return DriveState.READY_TO_OPERATE
    try:
        return DriveState(main)
    except ValueError:
        raise LinUdpError(f"state var 0x{state_var:04x}: unknown main state {main}") from None


def state_var_to_linudp(state: int, sub_state: int = 0) -> int:
    """A :class:`DriveState` and a sub state (0..255) as a LinMot state var."""
    if not 0 <= sub_state <= 0xFF:
        raise LinUdpError(f"sub_state={sub_state} is outside 0..255")
    return (int(DriveState(state)) << 8) | sub_state


class PositionScale:
    """Encoder counts <-> LinUDP 0.1 um units, through the axis's :class:`protocols.EncoderScale`.

    Parameters
    ----------
    encoder : EncoderScale
        Metres per count of the axis (``1e-6`` on the paper's bench, §4).

    Notes
    -----
    .. math:: c = \\operatorname{round}(10^{-7} u / s), \\qquad u = \\operatorname{round}(c s / 10^{-7})

    with :math:`u` the LinUDP value and :math:`s` metres per count.
    """

    def __init__(self, encoder: EncoderScale) -> None:
        self.encoder = encoder
        self._units_per_count = encoder.metres_per_count / LINUDP_POSITION_M

    def counts_from_linudp(self, position_0p1um: int) -> int:
        """LinUDP position -> nearest encoder count."""
        return round(position_0p1um / self._units_per_count)

    def counts_to_linudp(self, position_counts: int) -> int:
        """Encoder counts -> LinUDP position (i32), raising if out of range."""
        units = round(position_counts * self._units_per_count)
        if not -(2**31) <= units < 2**31 or not math.isfinite(units):
            raise LinUdpError(f"position_counts={position_counts} is outside the LinUDP i32 range")
        return units
