"""Monitor core: per-key frame accounting, batching of frames into columns, and the run summary.

Pure and deterministic: frames (or their bytes) and the time ``t_ns`` go in, :class:`ColumnBlock` objects
come out. No clock, no Rerun, no Zenoh; :mod:`services.monitor.rerun_sink` writes the blocks and
:mod:`services.monitor.node` owns the bus.

Accounting (per key)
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

Batching
    Each accepted frame becomes one row in the buffer of its series group (several entities that share a
    time index); the rows of a record batch taken at once go in as one array, built from its columns (the
    change-only series from where the column changes). A group is turned into numpy columns when it holds
    ``block_rows`` rows (a block is cut there, however its rows came), when
    ``flush_interval_ns`` has passed since the last time flush (so nothing waits longer than that), or on
    :meth:`MonitorCore.close`.

Rows are indexed by the sample index k (the ``sample`` timeline of the recording, ``time = k * Ts``);
knot, control-point and cycle rows also carry the ``cycle`` timeline. Frames without a sample index of
their own (cycle, health) are placed at the newest sample seen so far.
"""

from __future__ import annotations

import math
import re
from array import array
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from protocols import (
    Axis,
    CycleFrame,
    DriveCommand,
    DriveFeedback,
    DriveState,
    DriveTiming,
    EncoderScale,
    ErrorCode,
    Frame,
    HealthFrame,
    HealthStatus,
    KeyKind,
    KnotFrame,
    ParsedKey,
    ProtocolError,
    Setpoint,
    decode_any,
    parse_key,
)
from protocols.control import event_record
from protocols.frames import CommandEvent, FrameBatch, RecordColumns, RecordTable, decode_record_table

__all__ = [
    "LIVE_NAME",
    "TIMING_COUNTERS",
    "TIMING_FIGURES",
    "BlockKind",
    "ColumnBatcher",
    "ColumnBlock",
    "FrameAccounting",
    "MonitorConfig",
    "MonitorCore",
    "RejectReason",
    "SequenceVerdict",
    "SeriesGroup",
    "StreamStats",
    "build_summary",
]

# HealthFrame names the summary's ``timing`` section is read from (the emulator's health frame). A
# total counter (``late_commands``) wins; otherwise the per-drive counters (``late_a`` + ``late_b``) add up.
TIMING_COUNTERS = {"samples": "samples", "late_commands": "late", "missed_commands": "missed"}
TIMING_FIGURES = {"p50": "latency_p50_us", "p99": "latency_p99_us", "max": "latency_max_us"}

#: The monitor's note in the run directory of where to watch the run (``live_stream``, ``web_viewer``,
#: ``recording``), written by its node before it goes alive; ``rc-hil up`` prints it.
LIVE_NAME = "live.json"

# Keys that fail to parse are counted one by one up to this many, then under one overflow name, so a
# fuzzer spraying random keys cannot grow the monitor's memory without bound.
_MAX_UNKNOWN_KEYS = 256
_OVERFLOW_KEY = "<other keys>"
# A sample-indexed stream may jump this far ahead (a real outage) and still be believed.
_DEFAULT_MAX_JUMP = 1_000_000
# A jump beyond the window is believed once the next frame continues it within this distance.
_RESYNC_SPAN = 16
# Knot and cycle streams advance a few times a second: their windows are correspondingly narrower.
_KNOT_MAX_JUMP = 10_000
_CYCLE_MAX_JUMP = 1_000
# Per-index series (knot errors, control points) and health series are created on first sight; these caps
# keep a stream of valid but absurd frames from creating an unbounded number of entities.
_MAX_INDEXED_SERIES = 256
_MAX_HEALTH_SERIES = 64
_MAX_SERVICES = 64
_MAX_COMMANDS = 10_000  # live commands kept for summary.json (an operator sends a few)
# Ring slots (samples) of the tracking-error join: a sample's set-point and feedback come in record batches
# of different publishers, the set-point up to the trajectory's lookahead (0.1 s: 200 samples at 2 kHz)
# plus a batch age earlier; either half waits until the sample this many later takes its slot.
_JOIN_WINDOW = 1024
# Accepted frames per key remembered for recognising retransmissions.
_RECENT_FRAMES = 4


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


class BlockKind(StrEnum):
    """What a :class:`ColumnBlock` holds."""

    SCALARS = "scalars"
    TEXT = "text"


@dataclass(frozen=True, slots=True, eq=False)
class ColumnBlock:
    """One block of rows of one entity, ready for ``rr.send_columns``.

    Attributes
    ----------
    entity
        Rerun entity path, e.g. ``"axis_A/feedback/position_m"``.
    kind
        :class:`BlockKind`.
    sample
        ``(rows,)`` int64 sample index k of every row.
    values
        ``(rows,)`` float64 for scalars, ``(rows, width)`` for a vector series (one entity whose rows
        hold ``width`` scalars, each a series of its own: the control points); ``(rows,)`` object array
        of ``str`` for text.
    cycle
        ``(rows,)`` int64 trajectory cycle of every row, or ``None`` for series without a cycle timeline.
    levels
        ``(rows,)`` object array of log levels (``"INFO"``, ``"WARN"``) for text, else ``None``.
    """

    entity: str
    kind: BlockKind
    sample: np.ndarray
    values: np.ndarray
    cycle: np.ndarray | None = None
    levels: np.ndarray | None = None

    @property
    def rows(self) -> int:
        """Number of rows in the block."""
        return int(self.sample.shape[0])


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

    def __init__(self, max_jump: int = _DEFAULT_MAX_JUMP) -> None:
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


class SeriesGroup:
    """Row buffer of entities that share one time index; full buffers go to the batcher's ready list.

    Rows of a scalar group are ``(sample, [cycle,] value_0, value_1, ...)``, one value per entity; rows of
    a text group are ``(sample, text, level)``. A *vector* group has one entity and every value of a row
    goes to it (``(rows, width)`` values: one series per column). A scalar group also takes rows a block
    at a time (:meth:`extend`: an ``(n, width)`` float64 array of such rows, from a record batch's
    columns); rows keep their order either way and a block is cut at ``block_rows`` rows as it is row by
    row.
    """

    __slots__ = (
        "_batcher",
        "_chunk_rows",
        "chunks",
        "cycle",
        "entities",
        "kind",
        "limit",
        "rows",
        "slow",
        "vector",
    )

    def __init__(
        self,
        batcher: ColumnBatcher,
        entities: tuple[str, ...],
        cycle: bool,
        kind: BlockKind,
        slow: bool = False,
        vector: bool = False,
    ) -> None:
        self._batcher = batcher
        self.entities = entities
        self.cycle = cycle
        self.kind = kind
        self.slow = slow
        self.vector = vector
        self.rows: list[tuple[Any, ...]] = []
        self.chunks: list[np.ndarray] = []  # held before ``rows``, in order
        self._chunk_rows = 0
        self.limit = batcher.block_rows  # rows the list may reach before the group is a block

    @property
    def held(self) -> int:
        """Rows held (appended and extended), not yet emitted."""
        return len(self.rows) + self._chunk_rows

    def append(self, row: tuple[Any, ...]) -> None:
        """Add one row; a full group is turned into blocks at once."""
        rows = self.rows
        rows.append(row)
        if len(rows) >= self.limit:
            self._batcher._emit(self)

    def extend(self, table: np.ndarray) -> None:
        """Add the rows of ``table`` (``(n, width)`` float64, laid out as :meth:`append` rows)."""
        block_rows = self._batcher.block_rows
        while len(table):
            if self.rows:  # rows appended earlier go first
                self.chunks.append(np.array(self.rows, dtype=np.float64))
                self._chunk_rows += len(self.rows)
                self.rows = []
            part, table = table[: block_rows - self._chunk_rows], table[block_rows - self._chunk_rows :]
            self.chunks.append(part)
            self._chunk_rows += len(part)
            if self._chunk_rows >= block_rows:
                self._batcher._emit(self)
        self.limit = block_rows - self._chunk_rows

    def take(self) -> list[ColumnBlock]:
        """The held rows as one block per entity (empties the group)."""
        rows, self.rows = self.rows, []
        chunks, self.chunks = self.chunks, []
        self._chunk_rows = 0
        self.limit = self._batcher.block_rows
        if self.kind is BlockKind.TEXT:
            sample = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            text = np.array([r[1] for r in rows], dtype=object)
            levels = np.array([r[2] for r in rows], dtype=object)
            return [ColumnBlock(self.entities[0], BlockKind.TEXT, sample, text, levels=levels)]
        if chunks:
            if rows:
                chunks.append(np.array(rows, dtype=np.float64))
            table = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
        else:
            table = np.array(rows, dtype=np.float64)
        sample = table[:, 0].astype(np.int64)
        first = 1
        cycle = None
        if self.cycle:
            cycle = table[:, 1].astype(np.int64)
            first = 2
        if self.vector:
            values = np.ascontiguousarray(table[:, first:])
            return [ColumnBlock(self.entities[0], BlockKind.SCALARS, sample, values, cycle)]
        return [
            ColumnBlock(entity, BlockKind.SCALARS, sample, np.ascontiguousarray(table[:, first + i]), cycle)
            for i, entity in enumerate(self.entities)
        ]


def _stack(*columns: Any) -> np.ndarray:
    """Equal-length columns as the ``(n, len(columns))`` float64 rows :meth:`SeriesGroup.extend` takes."""
    out = np.empty((len(columns[0]), len(columns)))
    for i, column in enumerate(columns):
        out[:, i] = column
    return out


#: A slow group is flushed by time every this many flush intervals (3 s at the default 0.75 s).
SLOW_FLUSHES = 4


class ColumnBatcher:
    """Collects rows per series group and hands them out as :class:`ColumnBlock` columns.

    Parameters
    ----------
    block_rows
        A group becomes blocks as soon as it holds this many rows (default 2,048); :meth:`poll` hands
        them out.
    flush_interval_ns
        :meth:`poll` also emits every non-empty group when this long has passed since its last time
        flush (default 0.75 s), so no row waits longer than that before it reaches the sink; a *slow*
        group (a few rows a second, e.g. health counters) only every :data:`SLOW_FLUSHES` of those.
        Rerun's cost is per ``send_columns`` call: ~120 health series flushed at 2 Hz with a row or
        two each were most of the monitor's Rerun work.
    """

    def __init__(self, block_rows: int = 2048, flush_interval_ns: int = 750_000_000) -> None:
        if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
            raise ValueError(f"block_rows must be an integer >= 1, got {block_rows!r}")
        if (
            isinstance(flush_interval_ns, bool)
            or not isinstance(flush_interval_ns, int)
            or flush_interval_ns < 1
        ):
            raise ValueError(f"flush_interval_ns must be an integer >= 1, got {flush_interval_ns!r}")
        self.block_rows = block_rows
        self.flush_interval_ns = flush_interval_ns
        self._groups: dict[str, SeriesGroup] = {}
        self._ready: list[ColumnBlock] = []
        self._next_flush_ns: int | None = None
        self._flushes = 0
        self.rows_out = 0

    def group(
        self,
        name: str,
        entities: Sequence[str],
        *,
        cycle: bool = False,
        kind: BlockKind = BlockKind.SCALARS,
        slow: bool = False,
        vector: bool = False,
    ) -> SeriesGroup:
        """Declare (once) a group of entities sharing a time index; returns it (the same one again).

        ``slow``: flushed by time only every :data:`SLOW_FLUSHES` intervals (still at once when full).
        ``vector``: one entity whose rows are vectors (see :class:`SeriesGroup`).
        """
        existing = self._groups.get(name)
        entities = tuple(entities)
        if existing is not None:
            if existing.entities != entities or existing.cycle != cycle or existing.kind is not kind:
                raise ValueError(f"group {name!r} is already declared with other entities or options")
            return existing
        if not entities:
            raise ValueError(f"group {name!r}: entities must not be empty")
        if (kind is BlockKind.TEXT or vector) and len(entities) != 1:
            raise ValueError(f"group {name!r}: a text or vector group has one entity, got {len(entities)}")
        group = self._groups[name] = SeriesGroup(self, entities, cycle, kind, slow, vector)
        return group

    def append(self, name: str, row: tuple[Any, ...]) -> None:
        """Add one row to the declared group ``name`` (see :class:`SeriesGroup`)."""
        self._groups[name].append(row)

    def _emit(self, group: SeriesGroup) -> None:
        self.rows_out += group.held
        self._ready.extend(group.take())

    def poll(self, t_ns: int) -> list[ColumnBlock]:
        """Blocks of full groups, plus every non-empty group once ``flush_interval_ns`` has passed."""
        next_flush = self._next_flush_ns
        if next_flush is None:
            self._next_flush_ns = t_ns + self.flush_interval_ns
        elif t_ns >= next_flush:
            self._next_flush_ns = t_ns + self.flush_interval_ns
            self._flushes += 1
            if self._flushes % SLOW_FLUSHES == 0:
                return self.drain()
            for group in self._groups.values():
                if group.held and not group.slow:
                    self._emit(group)
        if not self._ready:
            return []
        ready, self._ready = self._ready, []
        return ready

    def drain(self) -> list[ColumnBlock]:
        """Every row held, as blocks, now."""
        for group in self._groups.values():
            if group.held:
                self._emit(group)
        ready, self._ready = self._ready, []
        return ready

    @property
    def rows_in(self) -> int:
        """Rows appended so far."""
        return self.rows_out + self.pending_rows

    @property
    def pending_rows(self) -> int:
        """Rows held and not yet emitted (blocks ready but not yet handed out count as emitted)."""
        return sum(g.held for g in self._groups.values())


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of the monitor core.

    Parameters
    ----------
    rig
        Rig name; frames on keys of another rig are refused as unknown keys.
    period_ns
        Sample period Ts (only reported; the sink turns sample indices into ``time``).
    metres_per_count
        Encoder scale of the drive feedback (1 µm per count on the paper's bench, §4).
    block_rows, flush_interval_ns
        See :class:`ColumnBatcher`. Every block is one Rerun chunk of the live stream, and the viewer's
        cost (and ``send_columns``'s) is per chunk: 0.75 s of rows (1,500 at 2 kHz) in one block keeps a
        live view well within a second of the loop; 2,048 rows only bounds a burst. The file gets
        larger chunks still (:class:`~services.monitor.rerun_sink.RerunSink` merges blocks for it).
    max_jump
        See :class:`FrameAccounting`.
    timing_service
        Service whose health frame supplies the summary's ``timing`` section (the emulator).
    knots_per_cycle
        Via-points n per trajectory period, if known: exact knot gap counting from the first cycle on.
    trace_axis
        Axis whose set-point, position and knot errors are kept for :meth:`MonitorCore.trace_arrays`
        (``None``: no trace).
    trace_max_samples
        Samples kept in the trace at most (24 bytes each; the default is 20 min at 2 kHz), so memory stays
        bounded on a long soak; the recording always has everything.
    """

    rig: str = "bench"
    period_ns: int = 500_000
    metres_per_count: float = 1e-6
    block_rows: int = 2048
    flush_interval_ns: int = 750_000_000
    max_jump: int = _DEFAULT_MAX_JUMP
    timing_service: str = "emulator"
    knots_per_cycle: int | None = None
    trace_axis: str | None = "A"
    trace_max_samples: int = 2_400_000

    def __post_init__(self) -> None:
        if isinstance(self.period_ns, bool) or not isinstance(self.period_ns, int) or self.period_ns <= 0:
            raise ValueError(f"period_ns must be an integer > 0, got {self.period_ns!r}")
        EncoderScale(self.metres_per_count)  # raises ValueError naming metres_per_count
        n = self.knots_per_cycle
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"knots_per_cycle must be an integer >= 1 or None, got {n!r}")
        if self.trace_axis is not None:
            Axis(self.trace_axis)  # ValueError names the bad value
        if isinstance(self.trace_max_samples, bool) or self.trace_max_samples < 0:
            raise ValueError(f"trace_max_samples must be >= 0, got {self.trace_max_samples!r}")

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for ``--check-config`` and ``summary.json``."""
        return {
            "rig": self.rig,
            "period_ns": self.period_ns,
            "metres_per_count": self.metres_per_count,
            "block_rows": self.block_rows,
            "flush_interval_ns": self.flush_interval_ns,
            "max_jump": self.max_jump,
            "timing_service": self.timing_service,
            "knots_per_cycle": self.knots_per_cycle,
            "trace_axis": self.trace_axis,
            "trace_max_samples": self.trace_max_samples,
        }


class _Route:
    """One valid key: its handler, its series groups and the per-key state, set up on its first frame."""

    __slots__ = (
        "axis",
        "frame_type",
        "groups",
        "handler",
        "kind",
        "last",
        "p_star",
        "parsed",
        "point_change",
        "prefix",
        "recent",
        "recent_table",
        "rows_handler",
        "source",
        "stats",
        "values",
    )

    def __init__(
        self, parsed: ParsedKey, frame_type: type[Frame], handler: Callable[..., None], stats: StreamStats
    ) -> None:
        self.parsed = parsed
        self.stats = stats
        self.values: dict[str, float] = {}  # health: the last value written per series
        # The last few accepted frames (bytes, or the frames themselves in process): an identical repeat
        # is a retransmission, not a bad frame. Lockstep re-publishes feedback k until it is answered and
        # the trajectory then answers with set-points k and k+1 again, so "the last one" is not enough.
        self.recent: deque[object] = deque(maxlen=_RECENT_FRAMES)
        # A record batch taken at once leaves its last rows here; they become bytes in ``recent`` only
        # when a frame has to be checked against them (MonitorCore._settle_recent).
        self.recent_table: RecordTable | None = None
        self.rows_handler: Callable[..., bool] | None = None  # a record batch's rows at once
        self.kind = parsed.kind
        self.axis = parsed.axis
        self.frame_type = frame_type
        self.handler = handler
        self.prefix = f"axis_{parsed.axis.value}" if parsed.axis is not None else f"timing/{parsed.service}"
        self.groups: dict[str, SeriesGroup] = {}
        self.last: Any = None  # last change-only value (drive words, control word, rc_active)
        self.p_star: dict[int, float] = {}  # knots: each control point before its first update seen
        self.point_change: list[float] = []  # knots: p^r_j - p*_j of every control point j so far
        self.source: str | None = None  # a record key's control key


class _Join:
    """Set-point and measured position of each sample of one axis, held until both arrived.

    One ring of ``_JOIN_WINDOW`` slots per side, by sample index: a sample waits for its other half
    until a sample ``_JOIN_WINDOW`` later takes its slot. A sample is joined (and its slots freed) when
    the second half arrives; the tracking error is set-point minus position.
    """

    __slots__ = ("samples", "values")

    SETPOINT = 0
    POSITION = 1

    def __init__(self) -> None:
        self.samples = np.full((2, _JOIN_WINDOW), -1, dtype=np.int64)
        self.values = np.zeros((2, _JOIN_WINDOW))

    def one(self, side: int, sample: int, value: float) -> tuple[float, float] | None:
        """Hold ``value`` of ``sample``; ``(set-point, position)`` if the other half was already held."""
        slot = sample % _JOIN_WINDOW
        other = 1 - side
        if self.samples[other, slot] == sample:
            self.samples[other, slot] = -1
            held = float(self.values[other, slot])
            return (value, held) if side == self.SETPOINT else (held, value)
        self.samples[side, slot] = sample
        self.values[side, slot] = value
        return None

    def many(
        self, side: int, samples: np.ndarray, values: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`one` for ``(n,)`` increasing samples spanning less than the window: the joined
        ``(samples, set-points, positions)``, in arrival order."""
        slots = samples % _JOIN_WINDOW
        other = 1 - side
        hit = self.samples[other, slots] == samples
        joined, joined_slots = samples[hit], slots[hit]
        held = self.values[other, joined_slots]
        self.samples[other, joined_slots] = -1
        waiting = ~hit
        self.samples[side, slots[waiting]] = samples[waiting]
        self.values[side, slots[waiting]] = values[waiting]
        if side == self.SETPOINT:
            return joined, values[hit], held
        return joined, held, values[hit]


_EVENTS = "events"
# Health counter names that become an entity path part as they are (others are not plotted).
_ENTITY_PART = re.compile(r"[A-Za-z0-9_.-]{1,70}")
_SELF_REPORT_NS = 1_000_000_000
_OK_STATUSES = frozenset({HealthStatus.STARTING, HealthStatus.RUNNING, HealthStatus.STOPPING})


class MonitorCore:
    """The monitor's step object: bytes or frames of any rc-hil key in, Rerun-ready column blocks out.

    Parameters
    ----------
    config
        :class:`MonitorConfig`.

    Notes
    -----
    Series written per axis ``X`` (entity paths):

    - ``axis_X/setpoint/{position_m, velocity_m_s}``, ``axis_X/feedback/{position_m, current_ma,
      demand_current_ma}``, ``axis_X/command/demand_current_ma``: one row per sample.
    - ``axis_X/tracking_error_m``: set-point of sample k minus the measured position of sample k.
    - ``axis_X/drive/{state, status_word, warn_word, error_code}``, ``axis_X/command/control_word``,
      ``axis_X/setpoint/rc_active``: a row only when the value changes.
    - ``axis_X/knot/{error_m, target_m, measured_m}`` (one row per knot: the interpolation error
      q̃_i = q*_i − q_i at the via-point instants, paper Fig. 8, and the via-point q*_i with the position
      measured there, Fig. 6), ``axis_X/control_points/change_m`` (one row per RC update, a vector:
      p^r_j − p*_j of every control point j, eq. 8; p*_j is the value before its first update seen).
    - ``axis_X/markers/{rc_on, rc_off, fault}``: a row at 0 where the set-points' RC flag switched on or
      off and where a drive reported an error code (the fault's onset).
    - ``axis_X/timing/lateness_us`` (the drive's wake-up lateness, every sample), ``axis_X/timing/{missed,
      late}`` (only samples whose command slot was missed or that brought late commands).
    - ``axis_X/cycle/{via_error_max_m, via_error_rms_m, intersample_error_max_m, rc_active, stable}``.
    - ``timing/{service}/{counter}_per_s`` (a counter's increase per second between two health frames of
      the service), ``timing/{service}/{figure}`` (figures as reported), ``monitor/{received, gaps,
      rejected}_per_s`` (the monitor's own counts, per second).
    - ``events``: text log of drive state changes, health status changes and instability reasons.
    """

    def __init__(self, config: MonitorConfig | None = None) -> None:
        self.config = config or MonitorConfig()
        self.accounting = FrameAccounting(self.config.max_jump)
        self.batcher = ColumnBatcher(self.config.block_rows, self.config.flush_interval_ns)
        self._scale = self.config.metres_per_count
        self._routes: dict[str, _Route] = {}
        self._handlers: dict[KeyKind, tuple[type[Frame], Callable[..., None]]] = {
            KeyKind.FEEDBACK: (DriveFeedback, self._on_feedback),
            KeyKind.COMMAND: (DriveCommand, self._on_command),
            KeyKind.SETPOINT: (Setpoint, self._on_setpoint),
            KeyKind.KNOT: (KnotFrame, self._on_knot),
            KeyKind.CYCLE: (CycleFrame, self._on_cycle),
            KeyKind.HEALTH: (HealthFrame, self._on_health),
            KeyKind.TIMING: (DriveTiming, self._on_timing),
            KeyKind.EVENT: (CommandEvent, self._on_command_event),
        }
        self.latest_sample = 0
        self.last_feedback_seq: int | None = None
        self.health: dict[str, HealthFrame] = {}
        self.cycles: list[CycleFrame] = []
        self.cycle_axes: list[str] = []
        self.commands: list[CommandEvent] = []  # live commands the services took (protocols.control)
        self.commands_dropped = 0
        # Tracking-error join per axis prefix: set-point and measured position by sample index.
        self._joins: dict[str, _Join] = {}
        self._tracking: dict[str, SeriesGroup] = {}
        self._rows_handlers: dict[KeyKind, Callable[..., bool]] = {
            KeyKind.FEEDBACK: self._feedback_rows,
            KeyKind.COMMAND: self._command_rows,
            KeyKind.SETPOINT: self._setpoint_rows,
            KeyKind.TIMING: self._timing_rows,
        }
        axis = self.config.trace_axis
        self._trace_prefix = None if axis is None else f"axis_{Axis(axis).value}"
        self._trace_sample = array("q")
        self._trace_setpoint = array("d")
        self._trace_position = array("d")
        self._trace_knot = (array("q"), array("q"), array("d"))
        self.trace_truncated = False
        self._next_self_report_ns: int | None = None
        self._events = self.batcher.group(_EVENTS, (_EVENTS,), kind=BlockKind.TEXT)
        self._monitor = self.batcher.group(
            "monitor", ("monitor/received_per_s", "monitor/gaps_per_s", "monitor/rejected_per_s")
        )
        self._last_report: tuple[int, int, int, int] | None = None

    # ----------------------------------------------------------------------------------------- input
    def step(self, key: str, payload: bytes, t_ns: int) -> list[ColumnBlock]:
        """Decode and account one message of ``key``; returns the blocks that became ready.

        Parameters
        ----------
        key
            The concrete key the message arrived on.
        payload
            The encoded frame.
        t_ns
            Monotonic time of arrival (drives the time-based flush only).
        """
        route = self._routes.get(key) or self._route(key)
        if route is not None:
            if route.source is None:
                self._take(key, route, payload)
            else:
                self._take_batch(key, route.source, payload)
        return self.poll(t_ns)

    def _take(self, key: str, route: _Route, payload: bytes) -> None:
        if route.recent_table is not None:
            self._settle_recent(route)
        if payload in route.recent:
            route.stats.duplicates += 1
            return
        try:
            frame = decode_any(payload)
        except ProtocolError as exc:
            self.accounting.reject(key, RejectReason.MALFORMED, str(exc))
        else:
            self._dispatch(key, route, frame, payload)

    def _take_batch(self, key: str, source: str, payload: bytes) -> None:
        """A record key's batch: each row or frame is accounted as if it had arrived on the control key."""
        try:
            table = decode_record_table(payload)
        except ProtocolError:
            self._take_frame_batch(key, source, payload)
            return
        route = self._routes.get(source) or self._route(source)
        if route is None:
            return
        if table.frame_type is not route.frame_type:
            self.accounting.reject(
                key,
                RejectReason.WRONG_FRAME_TYPE,
                f"RecordColumns of {table.frame_type.__name__} on the record key of a {route.kind.value} key "
                f"(expects {route.frame_type.__name__})",
            )
            return
        rows_handler = route.rows_handler
        if rows_handler is not None and rows_handler(source, route, table.columns):
            # Taken at once; its last rows are the key's most recent frames (a batch shorter than that
            # keeps the ones before it).
            if route.recent_table is not None and table.rows < _RECENT_FRAMES:
                self._settle_recent(route)
            route.recent_table = table
            return
        self._settle_recent(route)
        for frame in table.frames():
            self._take_row(source, route, frame)

    def _take_frame_batch(self, key: str, source: str, payload: bytes) -> None:
        """A record key's FrameBatch (payloads its publisher could not put in columns), or a refusal."""
        try:
            batch = FrameBatch.decode(payload)
        except ProtocolError:
            try:
                frame = decode_any(payload)
            except ProtocolError as exc:
                self.accounting.reject(key, RejectReason.MALFORMED, str(exc))
            else:
                self.accounting.reject(
                    key,
                    RejectReason.WRONG_FRAME_TYPE,
                    f"{type(frame).__name__} on a record key (expects RecordColumns or FrameBatch)",
                )
            return
        route = self._routes.get(source) or self._route(source)
        if route is None:
            return
        for frame in batch.frames:
            self._take(source, route, frame)

    @staticmethod
    def _settle_recent(route: _Route) -> None:
        """The last rows of the batch taken at once, as bytes in ``route.recent`` (for the next check)."""
        table, route.recent_table = route.recent_table, None
        if table is not None:
            route.recent.extend(frame.encode() for frame in table.frames(max(0, table.rows - _RECENT_FRAMES)))

    def _take_row(self, key: str, route: _Route, frame: Frame) -> None:
        """One row of a record batch, as :meth:`_take` takes the frame's bytes (the same duplicate check)."""
        payload = frame.encode()
        if payload in route.recent:
            route.stats.duplicates += 1
            return
        self._dispatch(key, route, frame, payload)

    def step_frame(self, key: str, frame: Frame, t_ns: int) -> list[ColumnBlock]:
        """Same as :meth:`step` for an already decoded frame (the in-process transport)."""
        route = self._routes.get(key) or self._route(key)
        if route is not None:
            if route.recent_table is not None:
                self._settle_recent(route)
            if frame in route.recent:
                route.stats.duplicates += 1
            else:
                self._dispatch(key, route, frame, frame)
        return self.poll(t_ns)

    def poll(self, t_ns: int) -> list[ColumnBlock]:
        """Blocks that are ready: full ones, all held rows every ``flush_interval_ns``, and once a second
        the monitor's own counters."""
        due = self._next_self_report_ns
        if due is None or t_ns >= due:
            self._next_self_report_ns = t_ns + _SELF_REPORT_NS
            self._self_report(t_ns)
        return self.batcher.poll(t_ns)

    def close(self) -> list[ColumnBlock]:
        """Every row still held, as blocks (call once at the end of the run)."""
        return self.batcher.drain()

    # ----------------------------------------------------------------------------------------- routing
    def _route(self, key: str) -> _Route | None:
        try:
            parsed = parse_key(key)
        except ValueError as exc:
            self.accounting.reject(key, RejectReason.UNKNOWN_KEY, str(exc))
            return None
        if parsed.rig != self.config.rig:
            self.accounting.reject(
                key, RejectReason.UNKNOWN_KEY, f"key {key!r} is not of rig {self.config.rig!r}"
            )
            return None
        if parsed.kind not in self._handlers:  # e.g. a control key: queried, never published
            self.accounting.reject(
                key, RejectReason.UNKNOWN_KEY, f"nothing is recorded on {parsed.kind.value} keys"
            )
            return None
        frame_type, handler = self._handlers[parsed.kind]
        if parsed.record:
            # No stats of its own unless a batch is refused: the frames count on the control key.
            route = _Route(parsed, RecordColumns, handler, StreamStats())
            route.source = parsed.source
            self._routes[key] = route
            return route
        route = _Route(parsed, frame_type, handler, self.accounting.stats(key))
        route.rows_handler = self._rows_handlers.get(parsed.kind)
        p = route.prefix
        group = self.batcher.group
        if parsed.kind is KeyKind.FEEDBACK:
            # Either stream may arrive first (they come in batches from different publishers).
            self._joins.setdefault(p, _Join())
            route.groups["main"] = group(
                f"{p}/feedback",
                (f"{p}/feedback/position_m", f"{p}/feedback/current_ma", f"{p}/feedback/demand_current_ma"),
            )
            route.groups["drive"] = group(
                f"{p}/drive",
                (
                    f"{p}/drive/state",
                    f"{p}/drive/status_word",
                    f"{p}/drive/warn_word",
                    f"{p}/drive/error_code",
                ),
            )
        elif parsed.kind is KeyKind.COMMAND:
            route.groups["main"] = group(f"{p}/command", (f"{p}/command/demand_current_ma",))
            route.groups["control_word"] = group(f"{p}/control_word", (f"{p}/command/control_word",))
            route.groups["position"] = group(f"{p}/demand_position", (f"{p}/command/demand_position_m",))
        elif parsed.kind is KeyKind.SETPOINT:
            route.groups["main"] = group(
                f"{p}/setpoint", (f"{p}/setpoint/position_m", f"{p}/setpoint/velocity_m_s")
            )
            route.groups["rc_active"] = group(f"{p}/rc_active", (f"{p}/setpoint/rc_active",), cycle=True)
            self._joins.setdefault(p, _Join())
            self._tracking[p] = group(f"{p}/tracking", (f"{p}/tracking_error_m",))
        elif parsed.kind is KeyKind.TIMING:
            route.groups["main"] = group(f"{p}/timing", (f"{p}/timing/lateness_us",))
            # Only the samples whose slot was missed or that brought late commands: the events.
            route.groups["slots"] = group(f"{p}/timing_slots", (f"{p}/timing/missed", f"{p}/timing/late"))
        elif parsed.kind is KeyKind.KNOT:
            route.groups["main"] = group(
                f"{p}/knot", (f"{p}/knot/error_m", f"{p}/knot/target_m", f"{p}/knot/measured_m"), cycle=True
            )
        elif parsed.kind is KeyKind.CYCLE:
            fields_ = ("via_error_max_m", "via_error_rms_m", "intersample_error_max_m", "rc_active", "stable")
            route.groups["main"] = group(f"{p}/cycle", tuple(f"{p}/cycle/{f}" for f in fields_), cycle=True)
        self._routes[key] = route
        return route

    def _dispatch(self, key: str, route: _Route, frame: Frame, original: object) -> None:
        if type(frame) is not route.frame_type:
            self.accounting.reject(
                key,
                RejectReason.WRONG_FRAME_TYPE,
                f"{type(frame).__name__} on a {route.kind.value} key (expects {route.frame_type.__name__})",
            )
            return
        received = route.stats.received
        route.handler(key, route, frame)
        if route.stats.received != received:
            route.recent.append(original)

    # ----------------------------------------------------------------------------------------- helpers
    def _event(self, text: str, level: str = "INFO") -> None:
        self._events.append((self.latest_sample, text, level))

    def _control_point(self, route: _Route, sample: int, cycle: int, index: int, frame: KnotFrame) -> None:
        """A row of ``{prefix}/control_points/change_m``: p^r_j − p*_j of every control point j.

        One vector entity, not a series per point: its width is n (``knots_per_cycle``) or, when n is
        not known, the highest index seen so far plus one (a wider row starts a new group, after the
        rows held at the old width).
        """
        changes = route.point_change
        width = max(self.config.knots_per_cycle or 0, index + 1)
        group = route.groups.get("control_points")
        if width > len(changes) or group is None:
            if group is not None and group.held:
                self.batcher._emit(group)
            changes.extend([0.0] * (width - len(changes)))
            entity = f"{route.prefix}/control_points/change_m"
            group = self.batcher.group(f"{entity}/{width}", (entity,), cycle=True, vector=True)
            route.groups["control_points"] = group
        p_star = route.p_star.setdefault(index, frame.control_point_before_m)
        changes[index] = frame.control_point_after_m - p_star
        group.append((sample, cycle, *changes))

    def _rc_switch(self, route: _Route, sample: int, active: bool, previous: bool | None) -> None:
        """Markers where the RC flag of the set-points switched (not for a first flag that is off)."""
        if active:
            self._marker(route, "rc_on", sample)
        elif previous is not None:
            self._marker(route, "rc_off", sample)

    def _marker(self, route: _Route, name: str, sample: int) -> None:
        """A row at 0 of ``{prefix}/markers/{name}``: an event to mark on the time axis."""
        group = route.groups.get(name)
        if group is None:
            entity = f"{route.prefix}/markers/{name}"
            group = route.groups[name] = self.batcher.group(entity, (entity,))
        group.append((sample, 0.0))

    def _joined(self, prefix: str, sample: int, reference: float, measured: float) -> None:
        """Sample ``sample``'s set-point and measured position are both known: its tracking error."""
        self._tracking[prefix].append((sample, reference - measured))
        if prefix == self._trace_prefix:
            if len(self._trace_sample) < self.config.trace_max_samples:
                self._trace_sample.append(sample)
                self._trace_setpoint.append(reference)
                self._trace_position.append(measured)
            else:
                self.trace_truncated = True

    def _join_rows(self, prefix: str, side: int, samples: np.ndarray, values: np.ndarray) -> None:
        """:meth:`_joined` for a record batch's rows (``samples`` increasing, as an accepted run is)."""
        join = self._joins[prefix]
        if samples[-1] - samples[0] >= _JOIN_WINDOW:  # rows would share ring slots: one at a time
            for sample, value in zip(samples.tolist(), values.tolist(), strict=True):
                pair = join.one(side, sample, value)
                if pair is not None:
                    self._joined(prefix, sample, *pair)
            return
        joined, references, measured = join.many(side, samples, values)
        if not len(joined):
            return
        self._tracking[prefix].extend(_stack(joined, references - measured))
        if prefix == self._trace_prefix:
            room = self.config.trace_max_samples - len(self._trace_sample)
            if len(joined) > room:
                self.trace_truncated = True
                joined, references, measured = joined[:room], references[:room], measured[:room]
            self._trace_sample.frombytes(joined.astype(np.int64).tobytes())
            self._trace_setpoint.frombytes(references.astype(np.float64).tobytes())
            self._trace_position.frombytes(measured.astype(np.float64).tobytes())

    # ----------------------------------------------------------------------------------------- handlers
    def _on_feedback(self, key: str, route: _Route, frame: DriveFeedback) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        self.last_feedback_seq = seq
        if seq > self.latest_sample:
            self.latest_sample = seq
        position_m = frame.position_counts * self._scale
        groups = route.groups
        groups["main"].append((seq, position_m, frame.current_ma, frame.demand_current_ma))
        drive = (frame.state, frame.status_word, frame.warn_word, frame.error_code)
        previous = route.last
        if drive != previous:
            route.last = drive
            groups["drive"].append((seq, *drive))
            if previous is None or previous[0] != frame.state or previous[3] != frame.error_code:
                self._drive_event(route, seq, frame.state, frame.error_code)
                if frame.error_code and (previous is None or not previous[3]):
                    self._marker(route, "fault", seq)
        prefix = route.prefix
        pair = self._joins[prefix].one(_Join.POSITION, seq, position_m)
        if pair is not None:
            self._joined(prefix, seq, *pair)

    def _drive_event(self, route: _Route, seq: int, state_value: int, error_code: int) -> None:
        try:
            state = DriveState(state_value).name
        except ValueError:
            state = str(state_value)
        text = f"drive {route.axis}: {state} at sample {seq}"
        level = "INFO"
        if error_code:
            try:
                error = ErrorCode(error_code).name
            except ValueError:
                error = f"0x{error_code:04x}"
            text += f", error {error}"
            level = "WARN"
        self._event(text, level)

    def _on_command(self, key: str, route: _Route, frame: DriveCommand) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        groups = route.groups
        groups["main"].append((seq, frame.demand_current_ma))
        if frame.control_word != route.last:
            route.last = frame.control_word
            groups["control_word"].append((seq, frame.control_word))
        if frame.demand_position_counts is not None:
            groups["position"].append((seq, frame.demand_position_counts * self._scale))

    def _on_timing(self, key: str, route: _Route, frame: DriveTiming) -> None:
        seq = frame.seq
        if self.accounting.accept(key, seq) is not None:
            return
        route.groups["main"].append((seq, frame.lateness_ns / 1e3))
        if frame.missed or frame.late:
            route.groups["slots"].append((seq, float(frame.missed), frame.late))

    def _on_setpoint(self, key: str, route: _Route, frame: Setpoint) -> None:
        sample = frame.sample
        if self.accounting.accept(key, sample) is not None:
            return
        groups = route.groups
        groups["main"].append((sample, frame.position_m, frame.velocity_m_s))
        if frame.rc_active is not route.last:
            self._rc_switch(route, sample, frame.rc_active, route.last)
            route.last = frame.rc_active
            groups["rc_active"].append((sample, frame.cycle, float(frame.rc_active)))
        prefix = route.prefix
        pair = self._joins[prefix].one(_Join.SETPOINT, sample, frame.position_m)
        if pair is not None:
            self._joined(prefix, sample, *pair)

    # A record batch's rows at once: the same rows, accounting and events as the handlers above give them
    # frame by frame, from a few numpy calls. Each returns False, having changed nothing, when the run is
    # not one the accounting takes at once (FrameAccounting.accept_run); the rows are then taken one by one.
    def _feedback_rows(self, key: str, route: _Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        groups = route.groups
        position_m = columns["position_counts"] * self._scale
        groups["main"].extend(_stack(seq, position_m, columns["current_ma"], columns["demand_current_ma"]))
        drive = np.column_stack(
            (columns["state"], columns["status_word"], columns["warn_word"], columns["error_code"])
        ).astype(np.int64)
        previous = route.last
        changed = np.empty(len(seq), dtype=bool)
        changed[0] = previous is None or tuple(drive[0].tolist()) != previous
        np.any(drive[1:] != drive[:-1], axis=1, out=changed[1:])
        if changed.any():
            rows = np.flatnonzero(changed)
            groups["drive"].extend(_stack(seq[rows], *drive[rows].T))
            route.last = tuple(drive[-1].tolist())
            # An event where the state or the error code changed (or on the key's first row).
            event = np.empty(len(seq), dtype=bool)
            event[0] = previous is None or previous[0] != drive[0, 0] or previous[3] != drive[0, 3]
            event[1:] = (drive[1:, 0] != drive[:-1, 0]) | (drive[1:, 3] != drive[:-1, 3])
            for i in np.flatnonzero(event).tolist():
                sample = int(seq[i])
                if sample > self.latest_sample:  # as frame by frame: the event is stamped at its row
                    self.latest_sample = sample
                self._drive_event(route, sample, int(drive[i, 0]), int(drive[i, 3]))
                error_before = (previous[3] if previous is not None else 0) if i == 0 else drive[i - 1, 3]
                if drive[i, 3] and not error_before:
                    self._marker(route, "fault", sample)
        last = int(seq[-1])
        self.last_feedback_seq = last
        if last > self.latest_sample:
            self.latest_sample = last
        self._join_rows(route.prefix, _Join.POSITION, seq, position_m)
        return True

    def _command_rows(self, key: str, route: _Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        groups = route.groups
        groups["main"].extend(_stack(seq, columns["demand_current_ma"]))
        word = columns["control_word"]
        changed = np.empty(len(seq), dtype=bool)
        changed[0] = route.last is None or int(word[0]) != route.last
        np.not_equal(word[1:], word[:-1], out=changed[1:])
        if changed.any():
            groups["control_word"].extend(_stack(seq[changed], word[changed]))
            route.last = int(word[-1])
        present = columns["demand_position_counts_present"]
        if present.any():
            counts = columns["demand_position_counts"][present]
            groups["position"].extend(_stack(seq[present], counts * self._scale))
        return True

    def _timing_rows(self, key: str, route: _Route, columns: dict[str, np.ndarray]) -> bool:
        seq = columns["seq"].astype(np.int64)
        if not self.accounting.accept_run(key, seq):
            return False
        route.groups["main"].extend(_stack(seq, columns["lateness_ns"] / 1e3))
        missed, late = columns["missed"], columns["late"]
        events = (missed != 0) | (late != 0)
        if events.any():
            route.groups["slots"].extend(_stack(seq[events], missed[events], late[events]))
        return True

    def _setpoint_rows(self, key: str, route: _Route, columns: dict[str, np.ndarray]) -> bool:
        sample = columns["sample"].astype(np.int64)
        if not self.accounting.accept_run(key, sample):
            return False
        groups = route.groups
        position_m = columns["position_m"]
        groups["main"].extend(_stack(sample, position_m, columns["velocity_m_s"]))
        active = columns["rc_active"]
        changed = np.empty(len(sample), dtype=bool)
        changed[0] = route.last is None or bool(active[0]) != route.last
        np.not_equal(active[1:], active[:-1], out=changed[1:])
        if changed.any():
            groups["rc_active"].extend(_stack(sample[changed], columns["cycle"][changed], active[changed]))
            for i in np.flatnonzero(changed).tolist():
                previous = route.last if i == 0 else bool(active[i - 1])
                self._rc_switch(route, int(sample[i]), bool(active[i]), previous)
            route.last = bool(active[-1])
        self._join_rows(route.prefix, _Join.SETPOINT, sample, position_m)
        return True

    def _on_knot(self, key: str, route: _Route, frame: KnotFrame) -> None:
        position = (frame.cycle, frame.knot)
        if self.accounting.accept(key, position, _KNOT_MAX_JUMP, self.config.knots_per_cycle) is not None:
            return
        sample, cycle = frame.sample, frame.cycle
        route.groups["main"].append((sample, cycle, frame.error_m, frame.target_m, frame.measured_m))
        if route.prefix == self._trace_prefix:
            cycles, knots, errors = self._trace_knot
            cycles.append(cycle)
            knots.append(frame.knot)
            errors.append(frame.error_m)
        index = frame.updated_index
        if 0 <= index < _MAX_INDEXED_SERIES:
            self._control_point(route, sample, cycle, index, frame)

    def _on_cycle(self, key: str, route: _Route, frame: CycleFrame) -> None:
        if self.accounting.accept(key, frame.cycle, _CYCLE_MAX_JUMP) is not None:
            return
        self.cycles.append(frame)
        self.cycle_axes.append(str(route.axis))
        route.groups["main"].append(
            (
                self.latest_sample,
                frame.cycle,
                frame.via_error_max_m,
                frame.via_error_rms_m,
                frame.intersample_error_max_m,
                float(frame.rc_active),
                float(frame.stable),
            )
        )
        if not frame.stable:
            self._event(f"axis {route.axis} cycle {frame.cycle} unstable: {frame.reason}", "WARN")

    def _from_its_service(
        self, key: str, route: _Route, frame: HealthFrame | CommandEvent, what: str
    ) -> bool:
        """Whether ``frame`` names the service of the key it came on; a refusal is counted if not."""
        if frame.service == route.parsed.service:
            return True
        self.accounting.reject(
            key,
            RejectReason.SERVICE_MISMATCH,
            f"{what} of service {frame.service!r} on the key of {route.parsed.service!r}",
        )
        return False

    def _on_health(self, key: str, route: _Route, frame: HealthFrame) -> None:
        if not self._from_its_service(key, route, frame, "health frame"):
            return
        previous = self.health.get(frame.service)
        if previous is None and len(self.health) >= _MAX_SERVICES:
            self.accounting.reject(key, RejectReason.UNKNOWN_KEY, f"more than {_MAX_SERVICES} services")
            return
        self.accounting.accept(key)
        self.health[frame.service] = frame
        # Counters are totals since the service started: plotted as their increase per second since the
        # service's previous frame (a total of 60,000 beside a fault count of 1 shows neither), figures
        # as they are. A counter that went down (the service restarted) gives no rate for that frame.
        values: list[tuple[str, float]] = []
        if previous is not None and frame.timestamp_ns > previous.timestamp_ns:
            per_s = 1e9 / (frame.timestamp_ns - previous.timestamp_ns)
            for name, value in frame.counters.items():
                before = previous.counters.get(name)
                if before is not None and value >= before and _ENTITY_PART.fullmatch(name):
                    values.append((f"{name}_per_s", (value - before) * per_s))
        values.extend(frame.figures.items())
        groups = route.groups
        last = route.values
        for name, value in values:
            if last.get(name) == value:
                continue  # a row only where the value changed: most counters stay put
            group = groups.get(name)
            if group is None:
                if len(groups) >= _MAX_HEALTH_SERIES or not _ENTITY_PART.fullmatch(name):
                    continue
                entity = f"{route.prefix}/{name}"
                group = groups[name] = self.batcher.group(entity, (entity,), slow=True)
            last[name] = value
            group.append((self.latest_sample, value))
        if previous is None or previous.status != frame.status:
            level = "INFO" if frame.status in _OK_STATUSES else "WARN"
            self._event(f"service {frame.service} (pid {frame.pid}): {frame.status}", level)

    def _on_command_event(self, key: str, route: _Route, frame: CommandEvent) -> None:
        if not self._from_its_service(key, route, frame, "command event"):
            return
        self.accounting.accept(key)
        if len(self.commands) < _MAX_COMMANDS:
            self.commands.append(frame)
        else:
            self.commands_dropped += 1
        when = f"cycle {frame.effective_cycle}" if frame.effective_cycle >= 0 else "at once"
        if frame.effective_sample >= 0:
            when += f", sample {frame.effective_sample}"
        self._event(
            f"command {frame.service} {frame.command} {frame.args_json} from {frame.operator} ({when}): "
            f"{frame.message}"
        )

    def _self_report(self, t_ns: int) -> None:
        """The monitor's own counts as rates: frames accepted, gaps and refusals per second since the
        last report."""
        acc = self.accounting
        now = (t_ns, acc.received_total, acc.gaps_total, acc.rejected_total)
        last, self._last_report = self._last_report, now
        if last is None or now[0] <= last[0]:
            return
        per_s = 1e9 / (now[0] - last[0])
        self._monitor.append(
            (self.latest_sample, *((new - old) * per_s for new, old in zip(now[1:], last[1:], strict=True)))
        )

    # ----------------------------------------------------------------------------------------- trace
    def trace_arrays(self) -> dict[str, np.ndarray]:
        """The trace axis's signals for the run plots (``trace.npz``, fields of the launcher's RunTrace).

        Returns
        -------
        dict
            ``sample`` ``(k,)`` int64, ``setpoint_m`` and ``position_m`` ``(k,)`` float64 for every sample
            whose set-point and measured position both arrived; ``knot_cycle``, ``knot_index`` ``(j,)``
            int64 and ``knot_error_m`` ``(j,)`` float64 (q̃_i = q*_i − q_i) for every accepted knot frame.
        """
        cycles, knots, errors = self._trace_knot
        return {
            "sample": np.frombuffer(self._trace_sample, dtype=np.int64).copy(),
            "setpoint_m": np.frombuffer(self._trace_setpoint, dtype=np.float64).copy(),
            "position_m": np.frombuffer(self._trace_position, dtype=np.float64).copy(),
            "knot_cycle": np.frombuffer(cycles, dtype=np.int64).copy(),
            "knot_index": np.frombuffer(knots, dtype=np.int64).copy(),
            "knot_error_m": np.frombuffer(errors, dtype=np.float64).copy(),
        }

    # ----------------------------------------------------------------------------------------- summary
    def counters(self) -> dict[str, int]:
        """The monitor's own counters (its ``services`` entry of the summary, besides ``pid``)."""
        acc = self.accounting
        return {
            "frames_received": acc.received_total,
            "gaps": acc.gaps_total,
            "rejected_frames": acc.rejected_total,
            "rows_batched": self.batcher.rows_in,
            "rows_emitted": self.batcher.rows_out,
        }

    def summary(
        self,
        config: Mapping[str, Any],
        monitor_pid: int | None = None,
        monitor_counters: Mapping[str, int] | None = None,
        **extra: Any,
    ) -> dict[str, Any]:
        """The run summary (``summary.json``) from everything seen so far; see :func:`build_summary`.

        ``monitor_pid`` (and ``monitor_counters``, e.g. the sink's) make the monitor's own ``services``
        entry.
        """
        monitor = None
        if monitor_pid is not None:
            monitor = {"pid": monitor_pid, **self.counters(), **(monitor_counters or {})}
        return build_summary(
            config=config,
            health=self.health,
            cycles=self.cycles,
            accounting=self.accounting,
            timing_service=self.config.timing_service,
            monitor_entry=monitor,
            cycle_axes=self.cycle_axes,
            commands=[event_record(event) for event in self.commands],
            **extra,
        )


def _timing_count(counters: Mapping[str, int], total: str, per_drive: str) -> int | None:
    """``counters[total]``, else the sum of the per-drive ``{per_drive}_{axis}`` counters, else None."""
    if total in counters:
        return counters[total]
    parts = [value for name, value in counters.items() if re.fullmatch(rf"{per_drive}_[a-z]", name)]
    return sum(parts) if parts else None


def _finite_or_none(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def build_summary(
    *,
    config: Mapping[str, Any],
    health: Mapping[str, HealthFrame],
    cycles: Sequence[CycleFrame],
    accounting: FrameAccounting,
    timing_service: str = "emulator",
    monitor_entry: Mapping[str, Any] | None = None,
    cycle_axes: Sequence[str] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Assemble ``summary.json`` (whole-loop issue) from health frames, cycle frames and accounting.

    Parameters
    ----------
    config
        Every parameter of the run (copied verbatim under ``"config"``).
    health
        Latest :class:`HealthFrame` per service.
    cycles
        Every :class:`CycleFrame` accepted, in arrival order.
    accounting
        The per-key counters.
    timing_service
        Service whose health supplies ``timing``: counters ``samples``, ``late_commands`` (or the
        per-drive ``late_a``, ``late_b``, ... added up), ``missed_commands`` (or ``missed_a``, ...)
        and figures ``latency_p50_us``, ``latency_p99_us``, ``latency_max_us`` (lockstep: feedback
        published -> command received), ``jitter_max_us`` and ``jitter_max_sample`` (the longest stall
        of the drive's schedule and its sample). In real time the drive measures no latency (it never
        waits for a command): ``latency_us`` is then the worst ``answer_latency_*`` (feedback stamp ->
        command put) of the services that report one, each also under ``answer_latency_us``. ``None``
        where nobody reported a figure, e.g. a real drive without the emulator.
    monitor_entry
        The monitor's own ``services`` entry (``pid`` and counters), if any.
    cycle_axes
        Axis of each cycle frame (added to a cycle entry only when more than one axis reports cycles).
    **extra
        Further top-level keys (``recording_id``, ``recordings``, ...).

    Returns
    -------
    dict
        JSON-ready: ``config``, ``services``, ``cycles``, ``stable``, ``stability_reason``, ``timing``,
        ``streams``, ``rejected_frames``, plus ``extra``. ``rejected_frames`` is the whole rig's count of
        refused frames, the sum of every service's ``rejected_frames`` in ``services`` (each service
        counts what it refused on the keys it reads; the monitor's count is ``accounting``'s, exact at
        this moment, also where no monitor entry was given).
    """
    services: dict[str, dict[str, Any]] = {}
    for name, frame in sorted(health.items()):
        services[name] = {
            "pid": frame.pid,
            "status": frame.status,
            **frame.counters,
            "figures": dict(frame.figures),
        }
    if monitor_entry is not None:
        services["monitor"] = dict(monitor_entry)
    if accounting.rejected_total or "monitor" in services:
        services.setdefault("monitor", {})["rejected_frames"] = accounting.rejected_total

    axes = list(cycle_axes) if cycle_axes is not None else []
    several_axes = len(set(axes)) > 1
    cycle_rows = []
    for i, frame in enumerate(cycles):
        row: dict[str, Any] = {
            "index": frame.cycle,
            "rc_active": frame.rc_active,
            "via_error_max_m": frame.via_error_max_m,
            "via_error_rms_m": frame.via_error_rms_m,
            "intersample_error_max_m": frame.intersample_error_max_m,
            "stable": frame.stable,
        }
        if several_axes and i < len(axes):
            row["axis"] = axes[i]
        cycle_rows.append(row)

    stable = True
    reason = ""
    for frame in cycles:
        if not frame.stable:
            stable, reason = False, f"cycle {frame.cycle}: {frame.reason or 'reported unstable'}"
            break
    if stable:
        for name, frame in sorted(health.items()):
            if frame.status == HealthStatus.UNSTABLE:
                stable, reason = False, f"service {name} reported {frame.status}"
                break

    timing_frame = health.get(timing_service)
    counters = timing_frame.counters if timing_frame is not None else {}
    figures = timing_frame.figures if timing_frame is not None else {}
    timing: dict[str, Any] = {
        name: _timing_count(counters, name, per_drive) for name, per_drive in TIMING_COUNTERS.items()
    }
    timing["latency_us"] = {
        label: _finite_or_none(figures.get(name)) for label, name in TIMING_FIGURES.items()
    }
    timing["latency_source"] = timing_service if timing["latency_us"]["p50"] is not None else None
    # Real time: the drive measures no latency (it never waits); the answering services do.
    answers = {
        name: {
            label: _finite_or_none(frame.figures.get(f"answer_{name_}"))
            for label, name_ in TIMING_FIGURES.items()
        }
        for name, frame in sorted(health.items())
        if "answer_latency_p50_us" in frame.figures
    }
    timing["answer_latency_us"] = answers
    if timing["latency_source"] is None and answers:
        timing["latency_us"] = {
            label: max((entry[label] for entry in answers.values() if entry[label] is not None), default=None)
            for label in TIMING_FIGURES
        }
        timing["latency_source"] = "answer latency (feedback stamp -> command put), worst of " + ", ".join(
            sorted(answers)
        )
    stall = _finite_or_none(figures.get("jitter_max_us"))
    timing["longest_stall_us"] = stall
    sample = figures.get("jitter_max_sample")
    timing["longest_stall_sample"] = int(sample) if stall is not None and sample is not None else None
    timing["source"] = timing_service if timing_frame is not None else None

    return {
        "config": dict(config),
        "services": services,
        "cycles": cycle_rows,
        "stable": stable,
        "stability_reason": reason,
        "timing": timing,
        "streams": {key: stats.as_dict() for key, stats in sorted(accounting.streams.items())},
        "rejected_frames": sum(int(entry.get("rejected_frames", 0)) for entry in services.values()),
        **extra,
    }
