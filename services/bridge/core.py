"""Bridge step object: protocols drive commands in, one endpoint demand per cycle out, feedback back.

Pure and deterministic (no clock, no I/O): the node calls, once per cycle k,

1. :meth:`BridgeCore.on_command` for every ``DriveCommand`` that arrived since the last cycle,
2. :meth:`BridgeCore.demand` -> the :class:`DriveDemand` to send to the drive,
3. :meth:`BridgeCore.on_reading` with the endpoint's answer (``None``: the drive did not answer) and the
   cycle's time stamp -> the ``DriveFeedback`` to publish, or ``None``;
4. :meth:`BridgeCore.skip` for cycles whose deadline passed without an exchange (the node overran).

The feedback ``seq`` is the cycle index k (deadline ``t0 + k·Ts``), answered or not: a cycle the drive
did not answer, or one the node skipped, leaves a gap in ``seq``. The trajectory takes ``seq`` as its
time base, and the plant behind the drive runs in real time, so ``seq`` must count time, not answers
(measured through the emulator's LinUDP face on the shared 2-core box: 15 % of cycles unanswered within
Ts; numbering answers slowed the trajectory by that much, irregularly, and kept RC from converging).

Safety (the bridge stands where a drive would be, so it behaves like one towards the controller):

* Command watchdog: ``command_timeout_samples`` cycles without a new command (once armed by the first
  one) latch ``ErrorCode.COMMAND_WATCHDOG``, as the emulated drive does.
* Drive lost: ``lost_after_samples`` consecutive cycles without an answer latch
  :data:`LINK_LOST_ERROR_CODE`. While the drive is silent no feedback is published (there is no
  measurement to publish), so the controller's own watchdog trips too.
* While a bridge fault is latched the drive gets the safe demand (switch-on cleared, zero current) and
  the feedback reports state ``ERROR``, the ``ERROR`` status bit and the bridge's error code. A rising
  edge of ``ERROR_ACKNOWLEDGE`` in the controller's control word clears it (and reaches the drive too).
"""

from __future__ import annotations

from dataclasses import dataclass

from protocols import ControlWord, DriveCommand, DriveFeedback, DriveState, ErrorCode, StatusWord
from services.bridge.endpoint import DriveControl, DriveDemand, DriveReading

LINK_LOST_ERROR_CODE = int(ErrorCode.DRIVE_LINK_LOST)
"""Error code the bridge reports after the drive stopped answering (not a LinMot or emulator code)."""

SAFE_CONTROL_WORD = int(ControlWord.VOLTAGE_ENABLE | ControlWord.QUICK_STOP_N | ControlWord.ABORT_N)
"""Switch-on cleared, so no current can flow; quick-stop/abort released so the drive may be re-enabled."""


@dataclass(frozen=True)
class BridgeConfig:
    """Watchdog lengths (in cycles) and the command mode.

    Parameters
    ----------
    mode : DriveControl
        Current mode forwards ``demand_current_ma``; position-stream mode forwards
        ``demand_position_counts`` (a command without one holds the last set-point).
    command_timeout_samples : int
        Cycles without a new command before the command watchdog latches.
    lost_after_samples : int
        Consecutive unanswered cycles before the drive counts as lost.
    """

    mode: DriveControl = DriveControl.CURRENT
    command_timeout_samples: int = 20
    lost_after_samples: int = 10

    def __post_init__(self) -> None:
        DriveControl(self.mode)
        for name in ("command_timeout_samples", "lost_after_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")


class BridgeCore:
    """One axis's bridge logic (see the module docstring for the cycle and the safety rules)."""

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self._seq = 0  # cycle index of the next on_reading, i.e. seq of the next feedback
        self._published = -1  # seq of the last feedback published
        self._held: DriveCommand | None = None
        self._sent_seq = -1  # seq of the command last sent as new
        self._since_new = 0
        self._armed = False
        self._previous_cw = 0
        self._misses = 0
        self._fault: int | None = None
        self._lost = False
        self._counters = dict.fromkeys(
            (
                "commands",
                "rejected",
                "late",
                "duplicates",
                "missed_replies",
                "drive_lost",
                "command_timeouts",
                "feedback",
                "acknowledged",
                "skipped",
            ),
            0,
        )

    # -- inputs --------------------------------------------------------------------------------------
    def on_command(self, command: DriveCommand) -> None:
        """Take a command from the bus; the newest valid one is held (zero-order hold)."""
        newest_sent = self._published
        if command.seq > newest_sent:
            self._counters["rejected"] += 1  # answers feedback that was never published
            return
        if self._held is not None and command.seq <= self._held.seq:
            self._counters["duplicates"] += 1
            return
        if command.seq < newest_sent:
            self._counters["late"] += 1
        self._counters["commands"] += 1
        rising = command.control_word & ~self._previous_cw
        self._previous_cw = command.control_word
        if self._fault is not None and rising & ControlWord.ERROR_ACKNOWLEDGE and not self._lost:
            self._fault = None
            self._counters["acknowledged"] += 1
        self._held = command
        self._armed = True

    def demand(self) -> DriveDemand:
        """What the endpoint sends this cycle."""
        held = self._held
        if held is not None and held.seq != self._sent_seq:
            self._since_new = 0
        elif self._armed:
            self._since_new += 1
            if self._since_new >= self.config.command_timeout_samples and self._fault is None:
                self._fault = int(ErrorCode.COMMAND_WATCHDOG)
                self._counters["command_timeouts"] += 1
        if held is None or self._fault is not None:
            # Pass an acknowledgement through so a drive-side fault can be cleared in the same edge.
            ack = held.control_word & ControlWord.ERROR_ACKNOWLEDGE if held is not None else 0
            return DriveDemand(SAFE_CONTROL_WORD | ack, 0, None, new=False)
        new = held.seq != self._sent_seq
        self._sent_seq = held.seq
        position = held.demand_position_counts if self.config.mode is DriveControl.POSITION_STREAM else None
        return DriveDemand(held.control_word, held.demand_current_ma, position, new=new)

    def on_reading(self, reading: DriveReading | None, t_ns: int) -> DriveFeedback | None:
        """The drive's answer for this cycle -> feedback ``seq = k`` (``None`` if it did not answer)."""
        if reading is None:
            self._seq += 1
            self._misses += 1
            self._counters["missed_replies"] += 1
            if self._misses >= self.config.lost_after_samples and not self._lost:
                self._lost = True
                self._fault = LINK_LOST_ERROR_CODE
                self._counters["drive_lost"] += 1
            return None
        self._misses = 0
        self._lost = False  # answering again; the latched fault still needs an acknowledgement
        status, state, error = reading.status_word, reading.state, reading.error_code
        if self._fault is not None:
            status = (status | StatusWord.ERROR) & ~StatusWord.OPERATION_ENABLED
            state, error = int(DriveState.ERROR), self._fault
        feedback = DriveFeedback(
            seq=self._seq,
            timestamp_ns=t_ns,
            status_word=int(status),
            state=int(state),
            warn_word=reading.warn_word,
            error_code=int(error),
            position_counts=reading.position_counts,
            current_ma=reading.current_ma,
            demand_current_ma=reading.demand_current_ma,
        )
        self._published = self._seq
        self._seq += 1
        self._counters["feedback"] += 1
        return feedback

    def skip(self, cycles: int) -> None:
        """``cycles`` deadlines passed without an exchange: their ``seq`` values are not used."""
        if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 0:
            raise ValueError(f"cycles must be an int >= 0, got {cycles!r}")
        self._seq += cycles
        self._counters["skipped"] += cycles

    # -- reporting -----------------------------------------------------------------------------------
    @property
    def fault(self) -> int | None:
        """The latched bridge error code, ``None`` when clear."""
        return self._fault

    @property
    def drive_lost(self) -> bool:
        """Whether the drive is currently not answering (past ``lost_after_samples``)."""
        return self._lost

    def counters(self) -> dict[str, int]:
        """Event counters for the health frame."""
        return dict(self._counters)
