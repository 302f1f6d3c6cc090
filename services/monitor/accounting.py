"""Frame accounting of the monitor: per-key counts of accepted frames, sequence gaps and refusals.

``received`` counts accepted frames; ``gaps`` counts the sequence numbers that never arrived, using the
numbering each stream carries: feedback and command ``seq``, set-point ``sample``, knot
``(cycle, knot)``, cycle ``cycle`` (health frames carry none). Every refused frame is counted under
its key with a :class:`RejectReason`. A byte-identical repeat of one of the key's last 4 accepted
frames is a retransmission (lockstep re-publishes a sample until it is answered): counted as
``duplicates``, neither recorded again nor refused; a repeated number with other content is refused.
The control streams arrive as :class:`~protocols.frames.RecordColumns` batches on their record keys
(``hil/{rig}/record/...``), and what their publisher could not put in columns (bytes that are not a
frame) as a :class:`~protocols.frames.FrameBatch`: each row or frame of a batch is accounted under
the control key as if it had arrived there; a payload that is not a valid batch of the key's frames
is refused, as one frame, under the record key. A batch whose sequence numbers all step forward
within the window (the normal case) is accounted at once from its columns
(:meth:`FrameAccounting.accept_run`: gaps from the diffs); one with a repeat, a step back or a jump is
taken row by row, as frames are, so either way the counts are the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

__all__ = [
    "CYCLE_MAX_JUMP",
    "DEFAULT_MAX_JUMP",
    "KNOT_MAX_JUMP",
    "FrameAccounting",
    "RejectReason",
    "SequenceVerdict",
    "StreamStats",
]

# Keys that fail to parse are counted one by one up to this many, then under one overflow name, so a
# fuzzer spraying random keys cannot grow the monitor's memory without bound.
_MAX_UNKNOWN_KEYS = 256
_OVERFLOW_KEY = "<other keys>"
# A sample-indexed stream may jump this far ahead (a real outage) and still be believed.
DEFAULT_MAX_JUMP = 1_000_000
# A jump beyond the window is believed once the next frame continues it within this distance.
_RESYNC_SPAN = 16
# Knot and cycle streams advance a few times a second: their windows are correspondingly narrower.
KNOT_MAX_JUMP = 10_000
CYCLE_MAX_JUMP = 1_000


class RejectReason(StrEnum):
    """Why the monitor refused a frame (the key of ``StreamStats.rejected``)."""

    UNKNOWN_KEY = "unknown_key"
    """The key is not an rc-hil key of this rig."""
    MALFORMED = "malformed"
    """:func:`protocols.decode_any` raised :class:`protocols.ProtocolError`."""
    WRONG_FRAME_TYPE = "wrong_frame_type"
    """A valid frame of another type than the key carries."""
    SERVICE_MISMATCH = "service_mismatch"
    """A health frame whose ``service`` is not the service named by its key."""
    REPEATED_SEQUENCE = "repeated_sequence"
    """The same sequence number as the last accepted frame of the key."""
    STALE_SEQUENCE = "stale_sequence"
    """A sequence number behind the last accepted frame of the key."""
    SEQUENCE_JUMP = "sequence_jump"
    """A sequence number implausibly far from the last accepted one (and not confirmed by the next)."""


class SequenceVerdict(StrEnum):
    """Outcome of checking one sequence number."""

    ACCEPTED = "accepted"
    RESYNCED = "resynced"
    REPEATED = "repeated"
    STALE = "stale"
    JUMP = "jump"


@dataclass
class StreamStats:
    """Counters of one key: accepted frames, missing sequence numbers, refused frames by reason."""

    received: int = 0
    gaps: int = 0
    gap_events: int = 0
    resyncs: int = 0
    duplicates: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    @property
    def rejected_total(self) -> int:
        """Refused frames of this key, all reasons."""
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        """The ``streams`` entry of ``summary.json`` for this key."""
        out: dict[str, Any] = {"received": self.received, "gaps": self.gaps}
        if self.gap_events:
            out["gap_events"] = self.gap_events
        if self.resyncs:
            out["resyncs"] = self.resyncs
        if self.duplicates:
            out["duplicates"] = self.duplicates
        if self.rejected:
            out["rejected"] = dict(sorted(self.rejected.items()))
            out["last_error"] = self.last_error
        return out


class _Sequence:
    """Sequence tracker of one key: accepts, finds gaps, refuses repeated, stale and wild numbers.

    Positions are plain ints, or ``(major, minor)`` pairs (cycle, knot) whose minor count per major is
    learned as the largest minor seen plus one.
    """

    __slots__ = ("candidate", "last", "max_jump", "minor_count", "pairs")

    def __init__(self, max_jump: int, pairs: bool, minor_count: int | None = None) -> None:
        self.last: Any = None
        self.candidate: Any = None
        self.max_jump = max_jump
        self.pairs = pairs
        self.minor_count = minor_count or 1

    def _distance(self, new: Any, old: Any) -> int:
        if self.pairs:
            return (new[0] - old[0]) * self.minor_count + (new[1] - old[1])
        return new - old

    def _take(self, position: Any) -> None:
        self.last = position
        self.candidate = None
        # Learn the minor count only from accepted positions, so a wild knot index cannot distort it.
        if self.pairs and position[1] + 1 > self.minor_count:
            self.minor_count = position[1] + 1

    def check(self, position: Any) -> tuple[SequenceVerdict, int]:
        """Classify ``position``; returns the verdict and the number of positions skipped before it."""
        last = self.last
        if last is None:
            self._take(position)
            return SequenceVerdict.ACCEPTED, 0
        step = self._distance(position, last)
        if 0 < step <= self.max_jump:
            self._take(position)
            return SequenceVerdict.ACCEPTED, step - 1
        if step == 0:
            return SequenceVerdict.REPEATED, 0
        if -self.max_jump <= step < 0:
            return SequenceVerdict.STALE, 0
        # Far off: believe it only when the next frame continues from it (a restarted producer), so one
        # wild number from a fuzzer cannot make every later genuine frame look stale.
        candidate = self.candidate
        if candidate is not None and 0 < self._distance(position, candidate) <= _RESYNC_SPAN:
            self._take(position)
            return SequenceVerdict.RESYNCED, 0
        self.candidate = position
        return SequenceVerdict.JUMP, 0


_VERDICT_REASON = {
    SequenceVerdict.REPEATED: RejectReason.REPEATED_SEQUENCE,
    SequenceVerdict.STALE: RejectReason.STALE_SEQUENCE,
    SequenceVerdict.JUMP: RejectReason.SEQUENCE_JUMP,
}


class FrameAccounting:
    """Per-key counts of accepted frames, sequence gaps and refused frames.

    Parameters
    ----------
    max_jump
        Largest forward or backward step of a sequence number that is taken at face value (default
        1,000,000 samples, about 8 min at Ts = 500 µs). Farther steps are refused until the next frame
        confirms them (a restarted producer).
    """

    def __init__(self, max_jump: int = DEFAULT_MAX_JUMP) -> None:
        if isinstance(max_jump, bool) or not isinstance(max_jump, int) or max_jump < 1:
            raise ValueError(f"max_jump must be an integer >= 1, got {max_jump!r}")
        self._max_jump = max_jump
        self._stats: dict[str, StreamStats] = {}
        self._sequences: dict[str, _Sequence] = {}
        self._unknown_keys = 0

    def stats(self, key: str) -> StreamStats:
        """Counters of ``key`` (created empty on first use)."""
        stats = self._stats.get(key)
        if stats is None:
            stats = self._stats[key] = StreamStats()
        return stats

    def accept(
        self,
        key: str,
        position: int | tuple[int, int] | None = None,
        max_jump: int | None = None,
        minor_count: int | None = None,
    ) -> RejectReason | None:
        """Account one decoded frame of ``key`` at sequence ``position``.

        Parameters
        ----------
        key
            The key the frame arrived on.
        position
            Its sequence number (int), ``(cycle, knot)`` for knot frames, or ``None`` for unnumbered
            streams (health).
        max_jump
            Window of this key when it is first seen (default: the accounting's ``max_jump``).
        minor_count
            For ``(major, minor)`` positions: minors per major (knots per cycle) when known; otherwise it
            is learned from the frames, and a gap at the very end of the first cycle is undercounted.

        Returns
        -------
        RejectReason or None
            ``None`` if the frame is accepted (then ``received`` grew and any skipped numbers were added to
            ``gaps``), else the reason it was refused (already counted).
        """
        stats = self._stats.get(key) or self.stats(key)
        if position is not None:
            sequence = self._sequences.get(key)
            if sequence is None:
                sequence = self._sequences[key] = _Sequence(
                    max_jump or self._max_jump, isinstance(position, tuple), minor_count
                )
            verdict, skipped = sequence.check(position)
            if verdict is SequenceVerdict.RESYNCED:
                stats.resyncs += 1
            elif verdict is not SequenceVerdict.ACCEPTED:
                reason = _VERDICT_REASON[verdict]
                stats.rejected[reason] = stats.rejected.get(reason, 0) + 1
                stats.last_error = f"{reason}: {position!r} after {sequence.last!r}"
                return reason
            elif skipped:
                stats.gaps += skipped
                stats.gap_events += 1
        stats.received += 1
        return None

    def accept_run(self, key: str, positions: np.ndarray) -> bool:
        """Account the frames of ``key`` at ``positions`` (``(n,)`` int64, arrival order) at once.

        The run is taken only if :meth:`accept` would accept every frame of it: each step (from the key's
        last position to the first, then frame to frame) in ``1..max_jump``; then ``received`` grows by
        ``n`` and ``gaps`` by the numbers skipped, as frame by frame. Otherwise nothing changes and
        ``False`` is returned: some frame is a repeat, stale or a jump, and the caller takes the frames one
        by one.
        """
        if not len(positions):
            return True
        sequence = self._sequences.get(key)
        max_jump = self._max_jump if sequence is None else sequence.max_jump
        steps = np.diff(positions)
        if steps.size and (steps.min() < 1 or steps.max() > max_jump):
            return False
        skipped_first = 0
        if sequence is not None and sequence.last is not None:
            if sequence.pairs:
                return False
            first = int(positions[0]) - sequence.last
            if not 1 <= first <= max_jump:
                return False
            skipped_first = first - 1
        if sequence is None:
            sequence = self._sequences[key] = _Sequence(max_jump, False)
        sequence._take(int(positions[-1]))
        stats = self._stats.get(key) or self.stats(key)
        stats.received += len(positions)
        gaps = int(steps.sum()) - (len(steps)) + skipped_first
        if gaps:
            stats.gaps += gaps
            stats.gap_events += int(np.count_nonzero(steps > 1)) + (skipped_first > 0)
        return True

    def reject(self, key: str, reason: RejectReason, message: str = "") -> None:
        """Count one refused frame of ``key``; ``message`` is kept as the key's last error."""
        if key not in self._stats and reason is RejectReason.UNKNOWN_KEY:
            self._unknown_keys += 1
            if self._unknown_keys > _MAX_UNKNOWN_KEYS:
                key = _OVERFLOW_KEY
        stats = self.stats(key)
        stats.rejected[reason] = stats.rejected.get(reason, 0) + 1
        stats.last_error = message or str(reason)

    @property
    def streams(self) -> dict[str, StreamStats]:
        """Counters of every key seen, by key."""
        return dict(self._stats)

    @property
    def received_total(self) -> int:
        """Accepted frames over all keys."""
        return sum(s.received for s in self._stats.values())

    @property
    def gaps_total(self) -> int:
        """Missing sequence numbers over all keys."""
        return sum(s.gaps for s in self._stats.values())

    @property
    def rejected_total(self) -> int:
        """Refused frames over all keys."""
        return sum(s.rejected_total for s in self._stats.values())
