"""LinMot-style servo drive: state machine, protections and command watchdog (pure, deterministic).

The drive is driven once per sample by the control word of the latest valid :class:`DriveCommand`
(zero-order hold) and reports its state in the status word, state, warn word and error code of
:class:`DriveFeedback`. Current flows only in ``OPERATION_ENABLED``.

State machine (several transitions may follow each other within one sample)::

    SWITCH_ON_DISABLED --VOLTAGE_ENABLE & QUICK_STOP_N & ABORT_N & not SWITCH_ON--> READY_TO_SWITCH_ON
    READY_TO_SWITCH_ON --SWITCH_ON--> READY_TO_OPERATE --ENABLE_OPERATION--> OPERATION_ENABLED
    OPERATION_ENABLED  --not ENABLE_OPERATION--> READY_TO_OPERATE --not SWITCH_ON--> READY_TO_SWITCH_ON
    OPERATION_ENABLED  --not QUICK_STOP_N or not ABORT_N--> QUICK_STOP --both set again--> SWITCH_ON_DISABLED
    any enabled state  --not VOLTAGE_ENABLE--> SWITCH_ON_DISABLED
    any state          --fault--> ERROR --rising edge of ERROR_ACKNOWLEDGE--> SWITCH_ON_DISABLED

``SWITCH_ON_DISABLED`` is the switch-on lock: the drive leaves it only after it has seen ``SWITCH_ON``
low, so neither power-up nor an error acknowledgement can start the motor by itself.

Faults latch until acknowledged, each with its :class:`ErrorCode`:

- ``COMMAND_WATCHDOG``: ``watchdog_samples`` consecutive samples without a valid command (armed by the
  first valid command). A rejected command counts as missing. ``WarnWord.COMMAND_WATCHDOG`` is raised
  from the first missing sample on.
- ``POSITION_OUT_OF_STROKE``: in ``OPERATION_ENABLED``, the encoder position is outside the permitted
  range and moving further out (so a drive acknowledged outside the range can still be driven back in).
- ``OVER_CURRENT_I2T``: the filtered squared current exceeds the continuous rating; ``WarnWord.I2T_WARNING``
  from ``i2t_warning_fraction`` of that limit; the acknowledgement is refused until the filtered value
  is back below the limit. Demands above the peak current are saturated by the
  current loop, never passed through.

A quick stop zeroes the current demand (this emulated drive runs in current mode, so it has no internal
position controller to brake with).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

from protocols.frames import ControlWord, DriveCommand, DriveState, ErrorCode, StatusWord, WarnWord
from protocols.units import EncoderScale

from .config import DriveConfig

# Plain ints: IntFlag arithmetic costs microseconds per operation, and this runs every sample.
_CW_SWITCH_ON = int(ControlWord.SWITCH_ON)
_CW_VOLTAGE = int(ControlWord.VOLTAGE_ENABLE)
_CW_ENABLE = int(ControlWord.ENABLE_OPERATION)
_CW_ACK = int(ControlWord.ERROR_ACKNOWLEDGE)
_STOP_BITS = int(ControlWord.QUICK_STOP_N | ControlWord.ABORT_N)
_RUN_BITS = _CW_VOLTAGE | _STOP_BITS
_SW_OPERATION_ENABLED = int(StatusWord.OPERATION_ENABLED)
_SW_MOTION_ACTIVE = int(StatusWord.MOTION_ACTIVE)
_SW_SWITCH_ON_ACTIVE = int(StatusWord.SWITCH_ON_ACTIVE)
_SW_ENABLE_OPERATION = int(StatusWord.ENABLE_OPERATION)
_SW_ERROR = int(StatusWord.ERROR)
_SW_VOLTAGE_ENABLED = int(StatusWord.VOLTAGE_ENABLED)
_SW_QUICK_STOP_N = int(StatusWord.QUICK_STOP_N)
_SW_SWITCH_ON_LOCKED = int(StatusWord.SWITCH_ON_LOCKED)
_SW_WARNING = int(StatusWord.WARNING)
_WW_I2T = int(WarnWord.I2T_WARNING)
_WW_WATCHDOG = int(WarnWord.COMMAND_WATCHDOG)
_STATE_COUNT = len(DriveState)  # bound of the transition walk (len() of an enum is slow per sample)
# Enum members as module globals: reading DriveState.ERROR costs ~130 ns on Python 3.11, a global ~20 ns,
# and the state machine compares a dozen of them per sample. Same objects, so the types are unchanged.
_ERROR = DriveState.ERROR
_QUICK_STOP = DriveState.QUICK_STOP
_SWITCH_ON_DISABLED = DriveState.SWITCH_ON_DISABLED
_READY_TO_SWITCH_ON = DriveState.READY_TO_SWITCH_ON
_READY_TO_OPERATE = DriveState.READY_TO_OPERATE
_OPERATION_ENABLED = DriveState.OPERATION_ENABLED
_NO_ERROR = ErrorCode.NONE
_I2T = ErrorCode.OVER_CURRENT_I2T


class DemandLaw(Protocol):
    """How a drive turns a valid command into a current demand (the command-mode seam).

    Current mode (:class:`CurrentDemand`) passes the commanded current through; a position-stream mode
    (a drive-internal position controller fed ``demand_position_counts``) implements the same protocol.
    """

    def accepts(self, command: DriveCommand) -> bool:
        """Whether ``command`` is well-formed for this mode (otherwise it counts as missing)."""
        ...

    def demand_current_ma(self, command: DriveCommand, position_counts: int) -> int:
        """Current demand in mA for the held ``command`` at the measured ``position_counts``."""
        ...


class CurrentDemand:
    """Current mode: the command's ``demand_current_ma`` is the demand; a position demand is malformed."""

    def accepts(self, command: DriveCommand) -> bool:
        """A current-mode command carries no position demand."""
        return command.demand_position_counts is None

    def demand_current_ma(self, command: DriveCommand, position_counts: int) -> int:
        """The commanded current, unchanged (saturation happens in the current loop)."""
        return command.demand_current_ma


class DriveOutput(NamedTuple):
    """What the drive applies to its motor over the next sample.

    A named tuple, not a frozen dataclass: two are made every sample, and a frozen dataclass's
    ``__init__`` (``object.__setattr__`` per field) cost ~4x a tuple's construction.

    Parameters
    ----------
    powered
        Power stage on (only in ``OPERATION_ENABLED``).
    demand_current_ma
        Current demand after gating and saturation at the peak current (0 when not powered).
    """

    powered: bool
    demand_current_ma: int


_UNPOWERED = DriveOutput(False, 0)
_new_tuple = tuple.__new__

Reported = tuple[int, int, int, int, int, int, int]
"""A drive's feedback fields after seq and time stamp (:meth:`LinMotDrive.report`)."""


class LinMotDrive:
    """One emulated E2010-style drive.

    Parameters
    ----------
    config
        Current ratings, watchdog length and permitted position range.
    scale
        Encoder scale, to express the position range in counts.
    period_s
        Sample period Ts (the I²t filter is discretised exactly at Ts).
    law
        Command-mode seam; :class:`CurrentDemand` by default.

    Notes
    -----
    Call :meth:`apply` once per sample with the command for that sample (``None`` when none valid
    arrived), then :meth:`observe` with the encoder position and actual current at the end of the sample.
    """

    def __init__(
        self,
        config: DriveConfig,
        scale: EncoderScale,
        period_s: float,
        law: DemandLaw | None = None,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s: must be finite and > 0, got {period_s!r}")
        self.config = config
        self._law: DemandLaw = law if law is not None else CurrentDemand()
        # The default law's two one-line methods are inlined in apply() (two calls a drive and sample).
        self._current_law = type(self._law) is CurrentDemand
        self._watchdog_samples = config.watchdog_samples
        self._peak_ma = config.peak_current_ma
        self._limit_min_counts = scale.to_counts(config.position_limit_min_m)
        self._limit_max_counts = scale.to_counts(config.position_limit_max_m)
        self._i2t_alpha = -math.expm1(-period_s / config.i2t_time_constant_s)
        self._i2t_limit_a2 = (config.continuous_current_ma * 1e-3) ** 2
        self._i2t_warn_a2 = config.i2t_warning_fraction * self._i2t_limit_a2
        self._state = DriveState.SWITCH_ON_DISABLED
        self._error = ErrorCode.NONE
        self._held: DriveCommand | None = None
        self._control_word = 0
        # The (state, control word) pair the last transition walk ended in: a fixed point (see apply).
        self._settled_state: DriveState | None = None
        self._settled_word = -1
        self._armed = False
        self._missing_run = 0
        self._i2t_a2 = 0.0
        self._position_counts: int | None = None
        self._demand_ma = 0
        self.rejected = 0
        self.faults = 0
        # report()'s memo: the inputs of the words it last computed, and those words.
        self._reported_key: tuple[object, ...] | None = None
        self._reported_words = (0, 0, 0, 0)

    # -- state reported in feedback -----------------------------------------------------------------
    @property
    def state(self) -> DriveState:
        """Main state of the state machine."""
        return self._state

    @property
    def error_code(self) -> ErrorCode:
        """Latched error code (``NONE`` unless in ``ERROR``)."""
        return self._error

    @property
    def warn_word(self) -> int:
        """Active warnings (:class:`WarnWord` bits)."""
        warn = 0
        if self._i2t_a2 >= self._i2t_warn_a2:
            warn |= _WW_I2T
        if self._armed and self._missing_run > 0:
            warn |= _WW_WATCHDOG
        return warn

    @property
    def status_word(self) -> int:
        """Status word (:class:`StatusWord` bits) from the state, the held control word and the warnings."""
        return self.status_and_warn_words()[0]

    def status_and_warn_words(self) -> tuple[int, int]:
        """:attr:`status_word` and :attr:`warn_word` at once (the warnings are part of the status word)."""
        warn = self.warn_word
        state = self._state
        cw = self._control_word
        word = 0
        if state == _OPERATION_ENABLED:
            word |= _SW_OPERATION_ENABLED | _SW_SWITCH_ON_ACTIVE
            if self._demand_ma != 0:
                word |= _SW_MOTION_ACTIVE
        elif state == _READY_TO_OPERATE:
            word |= _SW_SWITCH_ON_ACTIVE
        elif state == _ERROR:
            word |= _SW_ERROR
        elif state == _SWITCH_ON_DISABLED:
            word |= _SW_SWITCH_ON_LOCKED
        if cw & _CW_ENABLE:
            word |= _SW_ENABLE_OPERATION
        if cw & _CW_VOLTAGE:
            word |= _SW_VOLTAGE_ENABLED
        if state != _QUICK_STOP:
            word |= _SW_QUICK_STOP_N
        if warn:
            word |= _SW_WARNING
        return word, warn

    @property
    def i2t_fraction(self) -> float:
        """Filtered squared current as a fraction of the I²t limit (1.0 faults)."""
        return self._i2t_a2 / self._i2t_limit_a2

    @property
    def last_demand_ma(self) -> int:
        """Current demand (mA, after gating and saturation) applied over the last sample."""
        return self._demand_ma

    @property
    def held_command(self) -> DriveCommand | None:
        """The latest valid command (zero-order hold)."""
        return self._held

    # -- per-sample update ----------------------------------------------------------------------------
    def apply(self, command: DriveCommand | None) -> DriveOutput:
        """Take this sample's command (``None``: none valid arrived), run the state machine, give the demand.

        A command the demand law does not accept is counted in :attr:`rejected` and treated as missing.
        """
        if command is not None and not (
            command.demand_position_counts is None if self._current_law else self._law.accepts(command)
        ):
            self.rejected += 1
            command = None
        if command is None:
            if self._armed:
                self._missing_run += 1
                if self._missing_run >= self._watchdog_samples:
                    self._fault(ErrorCode.COMMAND_WATCHDOG)
        else:
            previous = self._control_word
            self._held = command
            self._armed = True
            self._missing_run = 0
            self._control_word = command.control_word
            rising = self._control_word & ~previous
            # An I²t fault cannot be acknowledged before the motor has cooled below the limit.
            cooled = self._error != _I2T or self._i2t_a2 < self._i2t_limit_a2
            if self._state == _ERROR and rising & _CW_ACK and cooled:
                self._state = _SWITCH_ON_DISABLED
                self._error = _NO_ERROR
        if self._state is not self._settled_state or self._control_word != self._settled_word:
            self._run_transitions()
        if self._state == _OPERATION_ENABLED and self._held is not None:
            if self._current_law:
                demand = self._held.demand_current_ma
            else:
                position = self._position_counts if self._position_counts is not None else 0
                demand = self._law.demand_current_ma(self._held, position)
            peak = self._peak_ma
            self._demand_ma = demand = min(max(demand, -peak), peak)
            # tuple.__new__ builds the named tuple without its Python-level __new__ (a frame a drive
            # and sample): the same object DriveOutput(True, demand) gives.
            return _new_tuple(DriveOutput, (True, demand))
        self._demand_ma = 0
        return _UNPOWERED

    def report(self, position_counts: int, actual_current_ma: float) -> Reported:
        """:meth:`observe`, then the feedback fields after seq and time stamp: status word, state, warn
        word, error code, position counts, actual current (mA, rounded) and demand current (mA).

        One call per drive and sample (the emulator's hot path) instead of :meth:`observe`,
        :meth:`status_and_warn_words` and four property reads.
        """
        self.observe(position_counts, actual_current_ma)
        # The words change only with their inputs, which hold still over most samples: recompute them
        # (and the enums' ints) only when one moved. ``status_and_warn_words`` stays the definition.
        warn = self.warn_word
        key = (self._state, self._error, self._control_word, self._demand_ma != 0, warn)
        if key != self._reported_key:
            status_word, _ = self.status_and_warn_words()
            self._reported_key = key
            self._reported_words = (status_word, int(self._state), warn, int(self._error))
        status_word, state, warn_word, error = self._reported_words
        return (
            status_word,
            state,
            warn_word,
            error,
            position_counts,
            round(actual_current_ma),
            self._demand_ma,
        )

    def observe(self, position_counts: int, actual_current_ma: float) -> None:
        """Take the encoder position and actual current at the end of a sample; check the protections."""
        previous = self._position_counts
        self._position_counts = position_counts
        current_a = actual_current_ma * 1e-3
        self._i2t_a2 += self._i2t_alpha * (current_a * current_a - self._i2t_a2)
        if self._i2t_a2 >= self._i2t_limit_a2:
            self._fault(_I2T)
        if self._state == _OPERATION_ENABLED and previous is not None:
            above = position_counts > self._limit_max_counts and position_counts > previous
            below = position_counts < self._limit_min_counts and position_counts < previous
            if above or below:
                self._fault(ErrorCode.POSITION_OUT_OF_STROKE)

    def _fault(self, code: ErrorCode) -> None:
        if self._state != _ERROR:
            self._state = _ERROR
            self._error = code
            self._demand_ma = 0
            self.faults += 1

    def _run_transitions(self) -> None:
        # Follow transitions until the state is stable; the graph has no cycle under one control word.
        # The stable pair is kept: the same state under the same word has no transition (the common
        # sample), so apply() skips the walk until the word or the state (a fault) changes.
        for _ in range(_STATE_COUNT):
            following = self._next_state()
            if following == self._state:
                break
            self._state = following
        self._settled_state = self._state
        self._settled_word = self._control_word

    def _next_state(self) -> DriveState:
        state = self._state
        cw = self._control_word
        run = (cw & _RUN_BITS) == _RUN_BITS
        if state == _ERROR:
            return state
        if state == _QUICK_STOP:
            return _SWITCH_ON_DISABLED if (cw & _STOP_BITS) == _STOP_BITS else state
        if state == _SWITCH_ON_DISABLED:
            return _READY_TO_SWITCH_ON if run and not cw & _CW_SWITCH_ON else state
        if not cw & _CW_VOLTAGE:
            return _SWITCH_ON_DISABLED
        if (cw & _STOP_BITS) != _STOP_BITS:
            if state == _OPERATION_ENABLED:
                return _QUICK_STOP
            return _SWITCH_ON_DISABLED
        switch_on = bool(cw & _CW_SWITCH_ON)
        enable = bool(cw & _CW_ENABLE)
        if state == _READY_TO_SWITCH_ON:
            return _READY_TO_OPERATE if switch_on else state
        if state == _READY_TO_OPERATE:
            if not switch_on:
                return _READY_TO_SWITCH_ON
            return _OPERATION_ENABLED if enable else state
        if state == _OPERATION_ENABLED:
            if not switch_on:
                return _READY_TO_SWITCH_ON
            return state if enable else _READY_TO_OPERATE
        return state
