"""The one place where LinUDP process data meets the frames of ``protocols``.

``protocols`` frames mirror a LinMot drive's cyclic data, so most of this is a checked one-to-one
relabelling; the tables below say so bit by bit, so that a change on either side shows up here and in
``tests/test_bridge_mapping.py`` rather than as a silently wrong bit on a real drive.

Units: LinUDP positions are i32 in 0.1 um [M 4.4.2]; ``DriveFeedback.position_counts`` are encoder
counts of :class:`protocols.EncoderScale` (1 um per count on the paper's bench, §4). Currents are mA on
both sides (LinUDP i16, frames i32).
"""

from __future__ import annotations

import math

from protocols import ControlWord, DriveState, EncoderScale, StatusWord
from services.bridge.linudp import LinMotControlWord, LinMotMainState, LinMotStatusWord, LinUdpError

LINUDP_POSITION_M = 1e-7
"""One LinUDP position unit: 0.1 um."""

CONTROL_WORD_BITS: tuple[tuple[ControlWord, LinMotControlWord], ...] = (
    (ControlWord.SWITCH_ON, LinMotControlWord.SWITCH_ON),
    (ControlWord.VOLTAGE_ENABLE, LinMotControlWord.VOLTAGE_ENABLE),
    (ControlWord.QUICK_STOP_N, LinMotControlWord.QUICK_STOP_N),
    (ControlWord.ENABLE_OPERATION, LinMotControlWord.ENABLE_OPERATION),
    (ControlWord.ABORT_N, LinMotControlWord.ABORT_N),
    (ControlWord.FREEZE_N, LinMotControlWord.FREEZE_N),
    (ControlWord.GO_TO_POSITION, LinMotControlWord.GO_TO_POSITION),
    (ControlWord.ERROR_ACKNOWLEDGE, LinMotControlWord.ERROR_ACKNOWLEDGE),
    (ControlWord.JOG_MOVE_POSITIVE, LinMotControlWord.JOG_MOVE_PLUS),
    (ControlWord.JOG_MOVE_NEGATIVE, LinMotControlWord.JOG_MOVE_MINUS),
    (ControlWord.SPECIAL_MODE, LinMotControlWord.SPECIAL_MODE),
    (ControlWord.HOME, LinMotControlWord.HOME),
    (ControlWord.CLEARANCE_CHECK, LinMotControlWord.CLEARANCE_CHECK),
    (ControlWord.GO_TO_INITIAL_POSITION, LinMotControlWord.GO_TO_INITIAL_POSITION),
    (ControlWord.PHASE_SEARCH, LinMotControlWord.PHASE_SEARCH),
)
STATUS_WORD_BITS: tuple[tuple[StatusWord, LinMotStatusWord], ...] = (
    (StatusWord.OPERATION_ENABLED, LinMotStatusWord.OPERATION_ENABLED),
    (StatusWord.SWITCH_ON_ACTIVE, LinMotStatusWord.SWITCH_ON_ACTIVE),
    (StatusWord.ENABLE_OPERATION, LinMotStatusWord.ENABLE_OPERATION),
    (StatusWord.ERROR, LinMotStatusWord.ERROR),
    (StatusWord.VOLTAGE_ENABLED, LinMotStatusWord.VOLTAGE_ENABLE),
    (StatusWord.QUICK_STOP_N, LinMotStatusWord.QUICK_STOP_N),
    (StatusWord.SWITCH_ON_LOCKED, LinMotStatusWord.SWITCH_ON_LOCKED),
    (StatusWord.WARNING, LinMotStatusWord.WARNING),
    (StatusWord.EVENT_HANDLER_ACTIVE, LinMotStatusWord.EVENT_HANDLER_ACTIVE),
    (StatusWord.SPECIAL_MOTION_ACTIVE, LinMotStatusWord.SPECIAL_MOTION_ACTIVE),
    (StatusWord.IN_TARGET_POSITION, LinMotStatusWord.IN_TARGET_POSITION),
    (StatusWord.HOMED, LinMotStatusWord.HOMED),
    (StatusWord.FATAL_ERROR, LinMotStatusWord.FATAL_ERROR),
    (StatusWord.MOTION_ACTIVE, LinMotStatusWord.MOTION_ACTIVE),
    (StatusWord.RANGE_INDICATOR_1, LinMotStatusWord.RANGE_INDICATOR_1),
    (StatusWord.RANGE_INDICATOR_2, LinMotStatusWord.RANGE_INDICATOR_2),
)

# LinMot main states without a DriveState member, mapped to the nearest one.
_STATE_FALLBACK: dict[int, DriveState] = {
    LinMotMainState.BRAKE_RELEASE_DELAY: DriveState.READY_TO_OPERATE,
}


def _translate(value: int, pairs: tuple[tuple[int, int], ...], what: str) -> int:
    """Map every set bit of ``value`` through ``(from_bit, to_bit)`` pairs; unmapped bits raise."""
    out = 0
    known = 0
    for from_bit, to_bit in pairs:
        known |= int(from_bit)
        if value & from_bit:
            out |= int(to_bit)
    if value & ~known:
        raise LinUdpError(f"{what} 0x{value:04x} has bits 0x{value & ~known:04x} with no counterpart")
    return out


def _reverse(pairs: tuple[tuple[int, int], ...]) -> tuple[tuple[int, int], ...]:
    return tuple((b, a) for a, b in pairs)


def control_word_to_linudp(control_word: int) -> int:
    """``protocols.ControlWord`` bits -> LinMot control word bits."""
    return _translate(control_word, CONTROL_WORD_BITS, "control word")


def control_word_from_linudp(control_word: int) -> int:
    """LinMot control word bits -> ``protocols.ControlWord`` bits (the emulator's LinUDP face)."""
    return _translate(control_word, _reverse(CONTROL_WORD_BITS), "LinUDP control word")


def status_word_from_linudp(status_word: int) -> int:
    """LinMot status word -> ``protocols.StatusWord``."""
    return _translate(status_word, _reverse(STATUS_WORD_BITS), "LinUDP status word")


def status_word_to_linudp(status_word: int) -> int:
    """``protocols.StatusWord`` -> LinMot status word (the emulator's LinUDP face)."""
    return _translate(status_word, STATUS_WORD_BITS, "status word")


def state_from_linudp(state_var: int) -> DriveState:
    """Main state (high byte of the LinMot state var) -> ``protocols.DriveState``."""
    main = state_var >> 8
    if main in _STATE_FALLBACK:
        return _STATE_FALLBACK[main]
    try:
        return DriveState(main)
    except ValueError:
        raise LinUdpError(f"state var 0x{state_var:04x}: unknown main state {main}") from None


def state_var_to_linudp(state: int, sub_state: int = 0) -> int:
    """``protocols.DriveState`` and a sub state (0..255) -> LinMot state var."""
    if not 0 <= sub_state <= 0xFF:
        raise LinUdpError(f"sub_state={sub_state} is outside 0..255")
    return (int(DriveState(state)) << 8) | sub_state


class PositionScale:
    """Encoder counts <-> LinUDP 0.1 um units, through the axis's :class:`protocols.EncoderScale`.

    Parameters
    ----------
    encoder : EncoderScale
        Metres per count of the axis (``1e-6`` on the paper's bench).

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
